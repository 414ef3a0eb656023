"""The algorithms through Processing in a real QGIS, on a generated scene with an oracle model."""

from __future__ import annotations

import json

import pytest

pytest.importorskip(
    "qgis.core", reason="QGIS's Python (python3-qgis) is not importable; run scripts/test_qgis.sh"
)

pytestmark = pytest.mark.qgis


def _run(alg_id, params, feedback=None):
    import processing
    from qgis.core import QgsProcessingContext, QgsProject

    context = QgsProcessingContext()
    context.setProject(QgsProject.instance())
    return processing.run(alg_id, params, context=context, feedback=feedback)


class RecordingFeedback:
    """A QgsProcessingFeedback that records progress and errors (and can cancel itself)."""

    def __new__(cls, cancel_after_progress=None):
        from qgis.core import QgsProcessingFeedback

        class _Feedback(QgsProcessingFeedback):
            def __init__(self):
                super().__init__()
                self.progress = []
                self.errors = []
                self.texts = []
                self.infos = []
                self.progressChanged.connect(self._on_progress)

            def _on_progress(self, value):
                self.progress.append(value)
                if cancel_after_progress is not None and value > cancel_after_progress:
                    self.cancel()

            def reportError(self, error, fatalError=False):  # noqa: N802
                self.errors.append(error)

            def setProgressText(self, text):  # noqa: N802
                self.texts.append(text)
                super().setProgressText(text)

            def pushInfo(self, info):  # noqa: N802
                self.infos.append(info)
                super().pushInfo(info)

        return _Feedback()


def _error_text(raised, feedback):
    """What the user sees of a failed run: the exception and the errors reported to the feedback."""
    return " ".join([str(raised.value), *feedback.errors])


def _buildings_layer(path):
    from qgis.core import QgsVectorLayer

    layer = QgsVectorLayer(f"{path}|layername=buildings", "buildings", "ogr")
    assert layer.isValid(), path
    return layer


def test_reconstruct_gives_buildings_with_crs_fields_and_plausible_count(plugin, scene, tmp_path):
    out = tmp_path / "buildings.gpkg"
    cityjson = tmp_path / "buildings.city.json"
    feedback = RecordingFeedback()
    results = _run(
        "mlsbrn:reconstruct",
        {"INPUT": str(scene.image), "MODEL": str(scene.model), "OUTPUT": str(out), "CITYJSON": str(cityjson)},
        feedback,
    )
    assert results["OUTPUT"] == str(out) and out.is_file()
    assert results["N_BUILDINGS"] == scene.n_buildings  # the oracle gives back every whole building
    layer = _buildings_layer(out)
    assert layer.crs().authid() == scene.crs
    names = layer.fields().names()
    for field in ("id", "height_m", "score", "offset_dx_px", "offset_dy_px"):
        assert field in names, names
    assert layer.featureCount() == scene.n_buildings
    heights = [f["height_m"] for f in layer.getFeatures()]
    assert all(2.0 < h < 200.0 for h in heights), heights
    doc = json.loads(cityjson.read_text())
    assert doc["type"] == "CityJSON" and len(doc["CityObjects"]) == scene.n_buildings
    assert feedback.progress and max(feedback.progress) == pytest.approx(100.0)
    assert not feedback.errors


def test_the_default_output_is_a_loadable_geopackage_layer(plugin, scene):
    from qgis.core import QgsVectorLayer

    results = _run(
        "mlsbrn:reconstruct",
        {"INPUT": str(scene.image), "MODEL": str(scene.model), "OUTPUT": "TEMPORARY_OUTPUT"},
    )
    assert results["OUTPUT"].endswith(".gpkg")
    # what Processing loads after a run: the file itself, which must open as the buildings layer
    layer = QgsVectorLayer(results["OUTPUT"], "out", "ogr")
    assert layer.isValid() and layer.featureCount() == scene.n_buildings
    assert "height_m" in layer.fields().names()


def test_parameters_reach_the_core(plugin, scene, tmp_path):
    from qgis.core import QgsProcessingException

    out = tmp_path / "b.gpkg"
    results = _run(
        "mlsbrn:reconstruct",
        {
            "INPUT": str(scene.image), "MODEL": str(scene.model), "OUTPUT": str(out),
            "SCORE_THRESHOLD": 0.9,  # the oracle scores run 0.95 .. 0.85: only some pass
            "REGULARISE": 3, "FOOTPRINT_SOURCE": 2, "ANGLE_MODE": 1,
        },
    )  # fmt: skip
    assert 0 < results["N_BUILDINGS"] < scene.n_buildings
    from mlsbrn_geo.writers.gpkg import read_run_record

    params = read_run_record(out)["parameters"]
    assert params["score_threshold"] == pytest.approx(0.9)
    assert (params["regularise"], params["footprint_source"], params["angle_mode"]) == (
        "none",
        "roof_offset",
        "predicted",
    )
    assert (params["tolerance_m"], params["min_area_m2"]) == (1.0, 10.0)  # the defaults
    assert params["tta"] == 1  # the oracle model names none: off

    out2 = tmp_path / "view.gpkg"
    _run(
        "mlsbrn:reconstruct",
        {
            "INPUT": str(scene.image), "MODEL": str(scene.model), "OUTPUT": str(out2),
            "ANGLE_MODE": 2, "OFF_NADIR": 25.0, "SENSOR_AZIMUTH": 135.0, "TOLERANCE": 2.5, "MIN_AREA": 4.0,
            "FOOTPRINT_SOURCE": 3, "TTA": 2,
        },
    )  # fmt: skip
    record = read_run_record(out2)
    assert record["parameters"]["tta"] == 2
    assert record["parameters"]["footprint_source"] == "roof_height"
    assert record["angle_source"] == "metadata"
    assert record["view_used"]["off_nadir_deg"] == pytest.approx(25.0)
    assert record["view_used"]["sensor_azimuth_deg"] == pytest.approx(135.0, abs=1e-6)
    assert (record["parameters"]["tolerance_m"], record["parameters"]["min_area_m2"]) == (2.5, 4.0)
    feedback = RecordingFeedback()
    with pytest.raises(QgsProcessingException) as raised:
        _run(
            "mlsbrn:reconstruct",
            {
                "INPUT": str(scene.image),
                "MODEL": str(scene.model),
                "OUTPUT": str(tmp_path / "c.gpkg"),
                "ANGLE_MODE": 2,
            },
            feedback,
        )
    text = _error_text(raised, feedback)  # the core's message reaches the user, in QGIS's words
    assert "'View angles' = 'Image metadata / overrides'" in text and "set 'Off-nadir angle override" in text
    assert "angle_mode" not in text and "--off-nadir" not in text
    assert not (tmp_path / "c.gpkg").exists()


def test_cancel_mid_run_stops_early_and_leaves_no_output(plugin, scene, tmp_path):
    from oracle import tile_repeated

    big = tile_repeated(scene.image, tmp_path / "big.tif", 6)  # many tiles
    out = tmp_path / "cancelled.gpkg"
    cityjson = tmp_path / "cancelled.city.json"
    feedback = RecordingFeedback(cancel_after_progress=0.0)  # cancel once the first tile is done
    results = _run(
        "mlsbrn:reconstruct",
        {"INPUT": str(big), "MODEL": str(scene.model), "OUTPUT": str(out), "CITYJSON": str(cityjson)},
        feedback,
    )
    assert feedback.isCanceled()
    assert 0 < max(feedback.progress) < 50.0, feedback.progress  # stopped after a tile or two
    assert results == {}  # no outputs ...
    assert not feedback.errors  # ... and not an error: said once, as information
    assert [i for i in feedback.infos if "cancelled" in i] == [
        f"Reconstruction cancelled ({out} was not written)."
    ]
    left = sorted(p.name for p in tmp_path.iterdir() if not p.name.endswith(".aux.xml"))  # GDAL notes
    assert left == ["big.tif"]  # no output, no temporary file


def test_progress_text_names_tiles_and_buildings(plugin, scene, tmp_path):
    from oracle import tile_repeated

    big = tile_repeated(scene.image, tmp_path / "big.tif", 2)
    feedback = RecordingFeedback()
    _run(
        "mlsbrn:reconstruct",
        {"INPUT": str(big), "MODEL": str(scene.model), "OUTPUT": str(tmp_path / "o.gpkg")},
        feedback,
    )
    tiles = [t for t in feedback.texts if t.startswith("tile ")]
    assert tiles and all(" of " in t and t.endswith("buildings so far") for t in tiles), feedback.texts
    assert feedback.texts[0].endswith("tiles to run")


def test_bad_model_file_is_a_clear_error(plugin, scene, tmp_path):
    from qgis.core import QgsProcessingException

    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not an onnx file")
    feedback = RecordingFeedback()
    with pytest.raises(QgsProcessingException) as raised:
        _run(
            "mlsbrn:reconstruct",
            {"INPUT": str(scene.image), "MODEL": str(bad), "OUTPUT": str(tmp_path / "o.gpkg")},
            feedback,
        )
    assert "not a valid ONNX file" in _error_text(raised, feedback)


def test_evaluate_against_reference_footprints(plugin, scene, tmp_path):
    out = tmp_path / "pred.gpkg"
    _run("mlsbrn:reconstruct", {"INPUT": str(scene.image), "MODEL": str(scene.model), "OUTPUT": str(out)})
    report = tmp_path / "metrics.json"
    results = _run(
        "mlsbrn:evaluate",
        {"PREDICTION": f"{out}|layername=buildings", "REFERENCE": str(scene.truth), "REPORT": str(report)},
    )
    assert results["F1"] > 0.8 and results["PRECISION"] > 0.8 and results["RECALL"] > 0.8
    assert results["HEIGHT_MAE_M"] is None or results["HEIGHT_MAE_M"] < 1.0
    # the truth and the reconstruct output both carry offset_dx_px / offset_dy_px: the error is measured
    assert isinstance(results["OFFSET_EPE_PX"], float) and 0.0 <= results["OFFSET_EPE_PX"] < 2.0
    saved = json.loads(report.read_text())
    assert saved["strict"]["f1"] == pytest.approx(results["F1"])


def test_evaluate_accepts_layers_that_are_not_plain_files(plugin, scene, tmp_path):
    from qgis.core import QgsFeatureRequest, QgsProject, QgsVectorLayer

    out = tmp_path / "pred.gpkg"
    _run("mlsbrn:reconstruct", {"INPUT": str(scene.image), "MODEL": str(scene.model), "OUTPUT": str(out)})
    truth = QgsVectorLayer(f"{scene.truth}|layername=buildings", "truth", "ogr")
    memory = truth.materialize(QgsFeatureRequest())  # a memory layer: no file behind it
    half = QgsVectorLayer(f"{out}|layername=buildings", "pred", "ogr")
    keep = sorted(f["id"] for f in half.getFeatures())[: scene.n_buildings // 2]
    half.setSubsetString(f"id IN ({', '.join(str(i) for i in keep)})")  # a filtered layer
    QgsProject.instance().addMapLayers([memory, half])
    try:
        results = _run("mlsbrn:evaluate", {"PREDICTION": half.id(), "REFERENCE": memory.id()})
    finally:
        QgsProject.instance().removeMapLayers([memory.id(), half.id()])
    assert results["PRECISION"] > 0.8  # what is there is right ...
    assert results["RECALL"] == pytest.approx(len(keep) / scene.n_buildings, abs=0.1)  # ... half is missing


def test_empty_model_means_the_embedded_default_model(plugin, scene, tmp_path):
    from qgis.core import QgsProcessingException

    from mlsbrn_geo.api import DEFAULT_MODEL

    out = tmp_path / "default.gpkg"
    params = {"INPUT": str(scene.image), "OUTPUT": str(out)}  # no MODEL
    if not DEFAULT_MODEL.is_file():  # no trained model embedded in this checkout: the core says so
        feedback = RecordingFeedback()
        with pytest.raises(QgsProcessingException) as raised:
            _run("mlsbrn:reconstruct", params, feedback)
        assert "no default model is embedded" in _error_text(raised, feedback)
        assert not out.exists()
    else:
        results = _run("mlsbrn:reconstruct", params)
        assert out.is_file() and results["N_BUILDINGS"] >= 0


def test_runs_inside_a_graphical_model_and_supports_batch(plugin, scene, tmp_path):
    from qgis.core import (
        QgsApplication,
        QgsProcessingAlgorithm,
        QgsProcessingModelAlgorithm,
        QgsProcessingModelChildAlgorithm,
        QgsProcessingModelChildParameterSource,
        QgsProcessingModelOutput,
        QgsProcessingModelParameter,
        QgsProcessingParameterRasterLayer,
    )

    alg = QgsApplication.processingRegistry().algorithmById("mlsbrn:reconstruct")
    assert alg.flags() & QgsProcessingAlgorithm.FlagSupportsBatch
    assert alg.flags() & QgsProcessingAlgorithm.FlagCanCancel

    model = QgsProcessingModelAlgorithm("buildings model", "tests")
    model.addModelParameter(
        QgsProcessingParameterRasterLayer("image", "Image"), QgsProcessingModelParameter("image")
    )
    child = QgsProcessingModelChildAlgorithm("mlsbrn:reconstruct")
    child.setChildId("reconstruct")
    child.addParameterSources("INPUT", [QgsProcessingModelChildParameterSource.fromModelParameter("image")])
    child.addParameterSources(
        "MODEL", [QgsProcessingModelChildParameterSource.fromStaticValue(str(scene.model))]
    )
    output = QgsProcessingModelOutput("buildings")
    output.setChildOutputName("OUTPUT")
    output.setChildId("reconstruct")
    child.setModelOutputs({"buildings": output})
    model.addChildAlgorithm(child)
    out = tmp_path / "model.gpkg"
    results = _run(model, {"image": str(scene.image), "reconstruct:buildings": str(out)})
    assert out.is_file()
    assert results["reconstruct:buildings"] == str(out)
    assert _buildings_layer(out).featureCount() == scene.n_buildings
