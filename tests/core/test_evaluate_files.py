"""evaluate_files: the offset error from the truth's and the prediction's offset fields."""

from __future__ import annotations

import math

import geopandas as gpd
import numpy as np
import pytest

from mlsbrn_geo.errors import InputError
from mlsbrn_geo.evaluate import OFFSET_FIELDS, evaluate_files
from mlsbrn_geo.synthetic import SceneSpec, render_scene
from mlsbrn_geo.synthetic.io import write_truth_gpkg

#: The attribute columns `mlsbrn reconstruct` writes on its buildings layer (mlsbrn_geo.buildings).
RECONSTRUCT_FIELDS = ("id", "height_m", "score", "offset_dx_px", "offset_dy_px", "offset_dx_m", "offset_dy_m")


@pytest.fixture(scope="module")
def truth(tmp_path_factory):
    """A generated scene's truth GeoPackage (the generator's writer) and its buildings layer."""
    scene = render_scene(SceneSpec(size=384, seed=3, clean=True))
    whole = [b for b in scene.buildings if not b.truncated]
    assert len(whole) >= 4, "the scene needs a few whole buildings"
    path = write_truth_gpkg(whole, scene.transform, scene.crs, tmp_path_factory.mktemp("ev") / "truth.gpkg")
    return path, gpd.read_file(path, layer="buildings")


def _prediction(truth_gdf: gpd.GeoDataFrame, shift_px=(3.0, 4.0)) -> gpd.GeoDataFrame:
    """The true footprints with the fields of a reconstruct output and offsets moved by ``shift_px``."""
    p = truth_gdf[["id", "height_m", "offset_dx_px", "offset_dy_px", "geometry"]].copy()
    p["score"] = 0.9
    p["offset_dx_px"] = p["offset_dx_px"] + shift_px[0]
    p["offset_dy_px"] = p["offset_dy_px"] + shift_px[1]
    p["offset_dx_m"] = p["offset_dx_px"] * 0.5
    p["offset_dy_m"] = -p["offset_dy_px"] * 0.5
    return p[[*RECONSTRUCT_FIELDS, "geometry"]]


def test_the_generator_truth_has_the_offset_fields_read(truth):
    _, t = truth
    assert set(OFFSET_FIELDS) <= set(t.columns)
    assert np.hypot(t["offset_dx_px"], t["offset_dy_px"]).max() > 1.0  # real offsets, not zeros


def test_offset_error_is_the_mean_end_point_error_over_matches(truth, tmp_path):
    path, t = truth
    _prediction(t).to_file(tmp_path / "pred.gpkg", layer="buildings", driver="GPKG")
    m = evaluate_files(tmp_path / "pred.gpkg", path)
    assert m["strict"]["f1"] == pytest.approx(1.0)
    assert m["offset_epe_px"] == pytest.approx(5.0, abs=1e-6)  # hypot(3, 4) on every building
    _prediction(t, (0.0, 0.0)).to_file(tmp_path / "same.gpkg", layer="buildings", driver="GPKG")
    assert evaluate_files(tmp_path / "same.gpkg", path)["offset_epe_px"] == pytest.approx(0.0, abs=1e-9)


def test_offset_error_of_the_reconstruct_output(tmp_path):
    """A real reconstruct output (fixture model: offset (2, -3) px) against truth offsets of zero."""
    pytest.importorskip("onnx")
    from _scenes import fixture_onnx, write_scene

    from mlsbrn_geo.api import reconstruct

    scene = write_scene(tmp_path / "scene.tif", size=300, n=3)
    # predicted angles: the model's offsets as they are (metadata angles would project them onto the view)
    result = reconstruct(scene.path, fixture_onnx(tmp_path / "m.onnx"), threads=1, angle_mode="predicted")
    pred = tmp_path / "pred.gpkg"
    result.buildings.to_file(pred, layer="buildings", driver="GPKG")
    b = result.buildings
    assert len(b) > 0
    t = gpd.GeoDataFrame(
        {"height_m": b["height_m"], "offset_dx_px": 0.0, "offset_dy_px": 0.0}, geometry=b.geometry, crs=b.crs
    )
    t.to_file(tmp_path / "truth.gpkg", layer="buildings", driver="GPKG")
    m = evaluate_files(pred, tmp_path / "truth.gpkg")
    assert m["n_matched"] == len(b)
    assert m["offset_epe_px"] == pytest.approx(math.hypot(2.0, -3.0), abs=1e-3)


def test_no_offset_error_without_offset_fields_on_both_sides(truth, tmp_path):
    path, t = truth
    _prediction(t).drop(columns=["offset_dy_px"]).to_file(
        tmp_path / "p.gpkg", layer="buildings", driver="GPKG"
    )
    m = evaluate_files(tmp_path / "p.gpkg", path)
    assert m["strict"]["f1"] == pytest.approx(1.0) and m["offset_epe_px"] is None


def test_empty_offsets_are_not_counted(truth, tmp_path):
    path, t = truth
    p = _prediction(t)
    p["offset_dx_px"] = p["offset_dx_px"].astype(object)
    p.loc[p.index[0], "offset_dx_px"] = None  # a building whose offset was cleared in a GIS
    p.loc[p.index[1:], "offset_dx_px"] = t["offset_dx_px"].iloc[1:] + 6.0  # the others off by (6, 4)
    p["offset_dx_px"] = p["offset_dx_px"].astype(float)
    p.to_file(tmp_path / "p.gpkg", layer="buildings", driver="GPKG")
    m = evaluate_files(tmp_path / "p.gpkg", path)
    assert m["offset_epe_px"] == pytest.approx(math.hypot(6.0, 4.0), abs=1e-6)


def test_offset_field_that_is_not_a_number_is_one_clear_error(truth, tmp_path):
    path, t = truth
    p = _prediction(t)
    p["offset_dy_px"] = "north"
    p.to_file(tmp_path / "p.gpkg", layer="buildings", driver="GPKG")
    with pytest.raises(InputError, match="field 'offset_dy_px' holds values that are not numbers"):
        evaluate_files(tmp_path / "p.gpkg", path)
