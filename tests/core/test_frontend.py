"""mlsbrn_geo.frontend: the option list front ends are built from, texts for GUI users, checks before a run."""

from __future__ import annotations

import inspect

import numpy as np
import pytest
import rasterio
from rasterio.transform import from_origin

from mlsbrn_geo import frontend
from mlsbrn_geo.api import reconstruct
from mlsbrn_geo.errors import InputError
from mlsbrn_geo.options import OPTION_NAMES, ReconstructOptions
from mlsbrn_geo.raster import RasterSource
from mlsbrn_geo.regularise import METHODS
from mlsbrn_geo.tiling import FOOTPRINT_SOURCES
from mlsbrn_geo.tta import TTA_CHOICES
from mlsbrn_geo.view import ANGLE_MODES


def test_every_option_is_a_reconstruct_option_with_its_default():
    assert "model" in inspect.signature(reconstruct).parameters
    record = ReconstructOptions()
    defaults = frontend.reconstruct_kwargs({})
    assert defaults.pop("model") is None
    assert set(defaults) <= set(OPTION_NAMES)
    for kwarg, value in defaults.items():
        assert getattr(record, kwarg) == value, kwarg


def test_choices_are_exactly_the_core_values():
    by_name = frontend.OPTIONS_BY_NAME
    assert [v for _, v in by_name["REGULARISE"].choices] == list(METHODS)
    assert [v for _, v in by_name["FOOTPRINT_SOURCE"].choices] == [None, *FOOTPRINT_SOURCES]
    assert sorted(v for _, v in by_name["ANGLE_MODE"].choices) == sorted(ANGLE_MODES)
    assert [v for _, v in by_name["TTA"].choices] == [None, *TTA_CHOICES]


def test_reconstruct_kwargs_maps_indices_numbers_and_empty_values():
    kwargs = frontend.reconstruct_kwargs(
        {"REGULARISE": 3, "TTA": 1, "ANGLE_MODE": 2, "OFF_NADIR": 25, "SCORE_THRESHOLD": None, "DEM": "d.tif"}
    )
    assert kwargs["regularise"] == "none" and kwargs["tta"] == 1 and kwargs["angle_mode"] == "metadata"
    assert kwargs["off_nadir_deg"] == 25.0 and kwargs["score_threshold"] is None and kwargs["dem"] == "d.tif"
    assert kwargs["tolerance_m"] == 1.0 and kwargs["min_area_m2"] == 10.0  # defaults
    assert frontend.reconstruct_kwargs({"MAX_TILES": 12.0})["max_tiles"] == 12  # whole numbers
    with pytest.raises(ValueError, match="unknown reconstruction options: TYPO"):
        frontend.reconstruct_kwargs({"TYPO": 1})
    with pytest.raises(ValueError, match="choice 9"):
        frontend.reconstruct_kwargs({"TTA": 9})
    with pytest.raises(ValueError, match="outside"):
        frontend.reconstruct_kwargs({"OFF_NADIR": 95})


def _tif(path, crs="EPSG:32633", bands=3):
    with rasterio.open(
        path, "w", driver="GTiff", width=32, height=32, count=bands, dtype="uint8", crs=crs,
        transform=from_origin(500000, 4000000, 0.5, 0.5) if crs else rasterio.Affine.identity(),
    ) as ds:  # fmt: skip
        ds.write(np.full((bands, 32, 32), 100, np.uint8))
    return str(path)


def _core_message(path) -> str:
    with pytest.raises(InputError) as raised:
        RasterSource(path)
    return str(raised.value)


def test_for_gui_drops_cli_spellings_from_real_core_errors(tmp_path):
    no_crs = _core_message(_tif(tmp_path / "a.tif", crs=None))
    assert "pixel_coords" in no_crs and "--pixel-coords" in no_crs  # what the core says to CLI users
    text = frontend.for_gui(no_crs)
    assert "pixel" not in text and "--" not in text and "CLI" not in text
    assert "no CRS" in text and "Assign Projection" in text
    five = _core_message(_tif(tmp_path / "b.tif", bands=5))
    text = frontend.for_gui(five)
    assert "bands=" not in text and "--bands" not in text and "RGB copy" in text


def test_for_gui_names_options_by_their_labels():
    core = (
        "angle_mode='metadata' but the image has no usable view metadata (IMD, DIMAP, tags or "
        "IMAGE.view.json sidecar); pass off_nadir_deg and sensor_azimuth_deg (CLI: --off-nadir, --azimuth)"
    )
    text = frontend.for_gui(core)
    assert "'View angles' = 'Image metadata / overrides'" in text
    assert "set 'Off-nadir angle override (degrees from vertical)' and 'Sensor azimuth override" in text
    assert "angle_mode" not in text and "off_nadir_deg" not in text and "--" not in text
    assert "(IMD, DIMAP, tags or IMAGE.view.json sidecar)" in text  # other parentheses stay
    assert frontend.for_gui("a plain message (with a note)") == "a plain message (with a note)"


def test_for_gui_on_the_core_limits_and_checks():
    from mlsbrn_geo.api import check_parameters

    with pytest.raises(InputError) as raised:
        check_parameters(max_tiles=0)
    text = frontend.for_gui(str(raised.value))
    assert text.startswith("'Most tiles a run may plan (a safety limit)' = 0") and "max_tiles" not in text
    core = "this run plans 12 tiles, more than the limit of 5 tiles; pass --max-tiles 12 (API: max_tiles=12) to run it anyway"
    text = frontend.for_gui(core)
    assert text.endswith("set 'Most tiles a run may plan (a safety limit)' to 12 to run it anyway")
    assert "--" not in text and "API" not in text
    assert (
        frontend.for_gui("model m.onnx is not a valid ONNX file") == "model m.onnx is not a valid ONNX file"
    )


def test_progress_text_is_readable():
    assert frontend.progress_text(0, 12, "tiles") == "12 tiles to run"
    assert frontend.progress_text(3, 12, "1013 buildings") == "tile 3 of 12: 1013 buildings so far"
    assert frontend.progress_text(12, 12, "") == "tile 12 of 12"
    assert frontend.progress_text(0, 0, "writing") == "writing"


def test_image_problem_before_a_run(tmp_path):
    assert frontend.image_problem(_tif(tmp_path / "ok.tif")) == ""
    text = frontend.image_problem(_tif(tmp_path / "nocrs.tif", crs=None), layer_crs="EPSG:32633")
    assert "no CRS" in text and "EPSG:32633" in text and "set in QGIS only" in text
    assert "pixel_coords" not in text
    assert "no such file" in frontend.image_problem(str(tmp_path / "missing.tif"))
