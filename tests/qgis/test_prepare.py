"""``mlsbrn:prepare`` "Prepare training dataset" through Processing in a real QGIS (issue 18).

The scene: a generated 512 x 512 px city written by the core (``write_scene``: GeoTIFF with view tags,
truth GeoPackage with ``buildings`` and ``roofs``); the tiling is the oracle model's (256 px at 0.5 m).
"""

from __future__ import annotations

import json

import pytest

pytest.importorskip(
    "qgis.core", reason="QGIS's Python (python3-qgis) is not importable; run scripts/test_qgis.sh"
)

from test_processing import RecordingFeedback, _error_text, _run  # noqa: E402

pytestmark = pytest.mark.qgis


@pytest.fixture(scope="module")
def city(qgis_app, tmp_path_factory):
    from mlsbrn_geo.synthetic import SceneSpec, render_scene
    from mlsbrn_geo.synthetic.io import write_geotiff, write_truth_gpkg

    scene = render_scene(SceneSpec(size=512, seed=5, style="suburb", gsd_m=0.5, off_nadir_deg=20.0))
    folder = tmp_path_factory.mktemp("city")
    return {  # what write_scene writes for these two, in QGIS's Python (geopandas 0.12 + fiona)
        "image": write_geotiff(scene, folder / "image.tif"),
        "truth": write_truth_gpkg(scene.buildings, scene.transform, scene.crs, folder / "truth.gpkg"),
    }


def _levels_of(k, height_m):
    """The storeys given to truth footprint ``k``: none for every fourth, else its height / 3 m."""
    return None if k % 4 == 0 else max(1, round(height_m / 3.0))


@pytest.fixture
def footprints(city):
    """(layer, levels): the truth footprints as a memory layer (no file behind it) with ``levels`` (int,
    some NULL) and ``name`` (text) fields, in the project while the test runs; per feature the storeys
    given (None: NULL), or ``"outside"`` for a footprint outside the image (the truth has a few, whose
    roofs lie inside)."""
    from qgis.core import (
        QgsFeature,
        QgsField,
        QgsGeometry,
        QgsProject,
        QgsRasterLayer,
        QgsVectorLayer,
        QgsWkbTypes,
    )
    from qgis.PyQt.QtCore import QVariant

    truth = QgsVectorLayer(f"{city['truth']}|layername=buildings", "truth", "ogr")
    assert truth.isValid()
    kind = QgsWkbTypes.displayString(truth.wkbType())
    layer = QgsVectorLayer(f"{kind}?crs={truth.crs().authid()}", "footprints", "memory")
    layer.dataProvider().addAttributes([QgsField("levels", QVariant.Int), QgsField("name", QVariant.String)])
    layer.updateFields()
    frame = QgsGeometry.fromRect(QgsRasterLayer(str(city["image"]), "image").extent())
    features, levels = [], []
    for k, f in enumerate(truth.getFeatures()):
        g = QgsFeature(layer.fields())
        g.setGeometry(f.geometry())
        g["levels"] = _levels_of(k, f["height_m"])
        levels.append(_levels_of(k, f["height_m"]) if f.geometry().intersects(frame) else "outside")
        g["name"] = f"house {k}"
        features.append(g)
    assert layer.dataProvider().addFeatures(features)[0] and layer.featureCount() == truth.featureCount()
    QgsProject.instance().addMapLayer(layer)
    yield layer, levels
    QgsProject.instance().removeMapLayer(layer.id())


def _params(city, footprints, out, **extra):
    return {"INPUT": str(city["image"]), "FOOTPRINTS": footprints, "OUTPUT": str(out), **extra}


def _left(folder):
    """What is in ``folder`` besides GDAL's notes."""
    return sorted(p.name for p in folder.iterdir() if not p.name.endswith(".aux.xml"))


def test_prepare_parameters(plugin):
    from qgis.core import QgsApplication

    alg = QgsApplication.processingRegistry().algorithmById("mlsbrn:prepare")
    assert alg.displayName() == "Prepare training dataset"
    names = {p.name(): p for p in alg.parameterDefinitions()}
    assert list(names) == [
        "INPUT", "FOOTPRINTS", "HEIGHT_FIELD", "LEVELS_FIELD", "STOREY_M", "ROOFS", "VAL_FRACTION",
        "USE_VIEW", "OFFSETS_FROM_IMAGE", "MODEL", "OUTPUT",
    ]  # fmt: skip
    assert names["INPUT"].type() == "raster" and names["FOOTPRINTS"].type() == "vector"
    for name in ("HEIGHT_FIELD", "LEVELS_FIELD"):
        assert names[name].type() == "field" and names[name].parentLayerParameterName() == "FOOTPRINTS"
    for name in ("HEIGHT_FIELD", "LEVELS_FIELD", "ROOFS", "MODEL"):
        assert names[name].flags() & names[name].FlagOptional, name
    assert names["STOREY_M"].defaultValue() == 3.0 and names["VAL_FRACTION"].defaultValue() == 0.1
    assert names["USE_VIEW"].defaultValue() is True
    assert names["OFFSETS_FROM_IMAGE"].defaultValue() is False
    assert names["OUTPUT"].type() == "folderDestination"
    assert alg.flags() & alg.FlagCanCancel


def test_prepare_writes_a_dataset_with_the_levels_of_a_levels_field(
    plugin, scene, city, footprints, tmp_path
):
    out = tmp_path / "dataset"
    feedback = RecordingFeedback()
    results = _run(
        "mlsbrn:prepare",
        _params(city, footprints[0].id(), out, LEVELS_FIELD="levels", MODEL=str(scene.model)),
        feedback,
    )
    assert results == {"OUTPUT": str(out)}
    assert {"train.json", "val.json", "dataset.json", "images"} <= set(_left(out))
    meta = json.loads((out / "dataset.json").read_text())
    layer, levels = footprints
    outside = levels.count("outside")
    assert meta["tile_size"] == 256 and meta["height_source"] == "field levels x 3 m"
    assert meta["outside_image"] == outside and meta["buildings"] == len(levels) - outside
    # the image carries its view angles: storeys x 3 m and the view give offsets (X^OH); no storeys: X^N
    storeys = [v for v in levels if v != "outside"]
    assert meta["building_levels"] == {
        "OH": sum(v is not None for v in storeys),
        "H": 0,
        "N": sum(v is None for v in storeys),
    }
    assert meta["train_tiles"] > 0 and meta["val_tiles"] > 0  # the default validation fraction 0.1
    for split in ("train", "val"):
        coco = json.loads((out / f"{split}.json").read_text())
        for a in coco["annotations"]:
            want = levels[a["source_fid"]]
            if want is None:
                assert a["supervision_level"] == "N"
            if "building_height" in a:
                assert a["building_height"] == pytest.approx(want * 3.0)
    # progress through the feedback, the summary line in the log
    assert feedback.progress and max(feedback.progress) == pytest.approx(100.0)
    assert any(t.startswith("tile ") and "annotations" in t for t in feedback.texts), feedback.texts
    assert any(i.startswith(f"wrote {out}: ") and "building levels: OH" in i for i in feedback.infos)
    assert not feedback.errors


def test_prepare_with_a_height_field_of_a_file_layer_and_no_view_offsets(plugin, scene, city, tmp_path):
    out = tmp_path / "heights"
    params = {
        "INPUT": str(city["image"]), "FOOTPRINTS": f"{city['truth']}|layername=buildings",
        "HEIGHT_FIELD": "height_m", "USE_VIEW": False, "VAL_FRACTION": 0.0, "STOREY_M": 4.0,
        "MODEL": str(scene.model), "OUTPUT": str(out),
    }  # fmt: skip
    _run("mlsbrn:prepare", params)
    meta = json.loads((out / "dataset.json").read_text())
    assert meta["height_source"] == "field height_m (m)" and meta["val_tiles"] == 0
    assert meta["building_levels"] == {"OH": 0, "H": meta["buildings"], "N": 0}
    # run again onto the same folder: the earlier dataset is replaced
    (out / "images" / "stale.tif").write_text("x")
    _run("mlsbrn:prepare", params)
    assert not (out / "images" / "stale.tif").exists() and (out / "train.json").is_file()


@pytest.mark.parametrize(
    "case, want",
    [
        ("text_field", "levels field 'name' of"),
        ("both_fields", "give either a height field or a levels field, not both"),
        ("elsewhere", "no footprint of"),
        ("one_tile", "set 'Validation fraction' to 0"),
    ],
)
def test_bad_input_is_one_clear_error_and_leaves_no_folder(
    plugin, scene, city, footprints, tmp_path, case, want
):
    from qgis.core import QgsProcessingException, QgsProject

    out = tmp_path / "dataset"
    params = _params(city, footprints[0].id(), out, LEVELS_FIELD="levels", MODEL=str(scene.model))
    moved = None
    if case == "text_field":
        params["LEVELS_FIELD"] = "name"  # "house 3": no number at all
    elif case == "both_fields":
        params["HEIGHT_FIELD"] = "levels"
    elif case == "one_tile":  # a 256 px image is one tile: no room for a validation strip
        params["INPUT"] = str(scene.image)
        params["FOOTPRINTS"] = str(scene.truth)
        params.pop("LEVELS_FIELD")
    if case == "elsewhere":  # the same footprints, 10 km away
        import processing

        moved = processing.run(
            "native:translategeometry", {"INPUT": footprints[0], "DELTA_X": 10000.0, "OUTPUT": "memory:"}
        )["OUTPUT"]
        QgsProject.instance().addMapLayer(moved)
        params["FOOTPRINTS"] = moved.id()
    feedback = RecordingFeedback()
    try:
        with pytest.raises(QgsProcessingException) as raised:
            _run("mlsbrn:prepare", params, feedback)
    finally:
        if moved is not None:
            QgsProject.instance().removeMapLayer(moved.id())
    text = str(raised.value)
    assert want in text and "\n" not in text, text
    assert "--" not in text and " -o" not in text, text  # said in QGIS's words
    assert want in _error_text(raised, feedback)
    assert _left(tmp_path) == [], _left(tmp_path)  # no folder, no temporary folder


def test_cancel_leaves_nothing(plugin, scene, city, footprints, tmp_path):
    out = tmp_path / "dataset"
    feedback = RecordingFeedback(cancel_after_progress=0.0)  # cancel once the first tile is written
    results = _run(
        "mlsbrn:prepare",
        _params(city, footprints[0].id(), out, LEVELS_FIELD="levels", MODEL=str(scene.model)),
        feedback,
    )
    assert feedback.isCanceled() and results == {}
    assert 0 < max(feedback.progress) < 100.0, feedback.progress
    assert not feedback.errors
    assert [i for i in feedback.infos if "cancelled" in i] == [
        f"Dataset preparation cancelled ({out} was not written)."
    ]
    assert _left(tmp_path) == []
