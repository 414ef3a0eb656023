"""``mlsbrn_geo.prepare_frontend``: a GUI's values -> ``prepare_dataset`` arguments, messages in its words."""

from __future__ import annotations

import inspect

import pytest

from mlsbrn_geo import prepare_frontend
from mlsbrn_geo.prepare import prepare_dataset


def test_kwargs_from_front_end_values():
    kwargs = prepare_frontend.prepare_kwargs(
        {
            "INPUT": "/d/scene.tif", "FOOTPRINTS": "/d/f.gpkg", "OUTPUT": "/d/ds", "HEIGHT_FIELD": "",
            "LEVELS_FIELD": " building:levels ", "STOREY_M": 3.5, "ROOFS": None, "VAL_FRACTION": 0.2,
            "USE_VIEW": False, "OFFSETS_FROM_IMAGE": True, "MODEL": "",
        }
    )  # fmt: skip
    assert kwargs == {
        "image": "/d/scene.tif", "footprints": "/d/f.gpkg", "out_dir": "/d/ds", "height_field": None,
        "levels_field": "building:levels", "storey_m": 3.5, "roofs": None, "val_fraction": 0.2,
        "use_view": False, "offsets_from_image": True, "model": None, "overwrite": True,
    }  # fmt: skip
    assert set(kwargs) <= set(inspect.signature(prepare_dataset).parameters)


def test_defaults_are_the_cores():
    params = inspect.signature(prepare_dataset).parameters
    kwargs = prepare_frontend.prepare_kwargs({"INPUT": "a.tif", "FOOTPRINTS": "b.gpkg", "OUTPUT": "c"})
    names = ("storey_m", "val_fraction", "use_view", "offsets_from_image", "height_field", "levels_field")
    for name in names + ("roofs", "model"):
        assert kwargs[name] == params[name].default, name
    assert prepare_frontend.STOREY_M_DEFAULT == params["storey_m"].default
    assert prepare_frontend.VAL_FRACTION_DEFAULT == params["val_fraction"].default


@pytest.mark.parametrize(
    "message, want",
    [
        (
            "the footprints cover 1 tile(s) of 256 px, too few for a validation strip and training tiles "
            "beside it; pass --val-fraction 0, a smaller --tile-size, or a larger area",
            "the footprints cover 1 tile(s) of 256 px, too few for a validation strip and training tiles "
            "beside it; set 'Validation fraction' to 0, or use a model with smaller tiles or a larger area",
        ),
        (
            "/d/x is not a dataset written by mlsbrn prepare (no dataset.json): it is not replaced even "
            "with --overwrite; choose another -o",
            "/d/x is not a dataset written by mlsbrn prepare (no dataset.json): it is not replaced; "
            "choose another 'Dataset folder'",
        ),
        (
            "footprint layer /d/f.gpkg has 2 layers ['a', 'b']; say which with --layer NAME",
            "footprint layer /d/f.gpkg has 2 layers ['a', 'b']; choose one of them as the layer",
        ),
        (
            "/d/x exists and is not a folder; give a new folder name with -o",
            "/d/x exists and is not a folder; choose another 'Dataset folder'",
        ),
        (
            "--offsets-from-image needs the view angles of /d/a.tif (off-nadir and sensor azimuth or "
            "offset angle) and none were found; add IMAGE.view.json",
            "'Find roof offsets in the image' needs the view angles of /d/a.tif (off-nadir and sensor "
            "azimuth or offset angle) and none were found; add IMAGE.view.json",
        ),
        (
            "the image's off-nadir angle is 0 deg: roofs are not displaced, so there is no offset to "
            "find; leave out --offsets-from-image",
            "the image's off-nadir angle is 0 deg: roofs are not displaced, so there is no offset to "
            "find; untick 'Find roof offsets in the image'",
        ),
        (
            "levels field 'name' of /d/f.gpkg holds no numbers (first values ['a']); name another field",
            "levels field 'name' of /d/f.gpkg holds no numbers (first values ['a']); name another field",
        ),
    ],
)
def test_messages_in_the_front_ends_words(message, want):
    assert prepare_frontend.for_gui(message) == want


def test_cancelled_and_summary_texts():
    assert (
        prepare_frontend.cancelled_text("/d/ds") == "Dataset preparation cancelled (/d/ds was not written)."
    )

    class Report:
        warnings = ["3 of 9 features have no usable levels"]

        def summary(self):
            return "wrote /d/ds: ..."

    assert prepare_frontend.summary_text(Report()) == (
        "wrote /d/ds: ...\nnote: 3 of 9 features have no usable levels"
    )
