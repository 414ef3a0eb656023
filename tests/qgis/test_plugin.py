"""The plugin in a real QGIS: provider and algorithms, toolbar/menu, dialog (no reconstruction needed)."""

from __future__ import annotations

import pytest

pytest.importorskip(
    "qgis.core", reason="QGIS's Python (python3-qgis) is not importable; run scripts/test_qgis.sh"
)

pytestmark = pytest.mark.qgis


def test_provider_registers_and_lists_its_algorithms(plugin):
    from qgis.core import QgsApplication

    provider = QgsApplication.processingRegistry().providerById("mlsbrn")
    assert provider is not None
    ids = sorted(alg.id() for alg in provider.algorithms())
    assert ids == ["mlsbrn:evaluate", "mlsbrn:reconstruct"]
    assert QgsApplication.processingRegistry().algorithmById("mlsbrn:reconstruct").displayName() == (
        "Reconstruct 3D buildings"
    )
    assert provider.defaultVectorFileExtension() == "gpkg"


def test_reconstruct_parameters_cover_the_issue(plugin):
    from qgis.core import QgsApplication

    alg = QgsApplication.processingRegistry().algorithmById("mlsbrn:reconstruct")
    names = {p.name(): p for p in alg.parameterDefinitions()}
    for name in (
        "INPUT", "MODEL", "SCORE_THRESHOLD", "REGULARISE", "TOLERANCE", "MIN_AREA", "FOOTPRINT_SOURCE",
        "ANGLE_MODE", "TTA", "OFF_NADIR", "SENSOR_AZIMUTH", "DEM", "OUTPUT", "CITYJSON",
    ):  # fmt: skip
        assert name in names, name
    assert names["INPUT"].type() == "raster"
    assert names["DEM"].type() == "raster" and names["DEM"].flags() & names["DEM"].FlagOptional
    assert names["MODEL"].flags() & names["MODEL"].FlagOptional
    assert names["OUTPUT"].type() == "vectorDestination"
    assert len(names["REGULARISE"].options()) == 4
    assert len(names["TTA"].options()) == 5 and names["TTA"].defaultValue() == 0  # the model's choice
    assert {o.name() for o in alg.outputDefinitions()} >= {"OUTPUT", "CITYJSON", "N_BUILDINGS"}

    evaluate = QgsApplication.processingRegistry().algorithmById("mlsbrn:evaluate")
    assert {p.name() for p in evaluate.parameterDefinitions()} == {
        "PREDICTION",
        "REFERENCE",
        "IOU_THRESHOLD",
        "REPORT",
    }
    assert {"F1", "PRECISION", "RECALL"} <= {o.name() for o in evaluate.outputDefinitions()}


def test_toolbar_button_and_menu_entry_are_added_and_removed(iface):
    import mlsbrn
    from mlsbrn.plugin import MENU
    from qgis.core import QgsApplication

    instance = mlsbrn.classFactory(iface)
    instance.initGui()
    assert instance.action in iface.toolbar.actions()
    assert iface.raster_menus[MENU] == [instance.action]
    assert not instance.action.icon().isNull()
    instance.unload()
    assert iface.toolbar.actions() == []
    assert MENU not in iface.raster_menus
    assert QgsApplication.processingRegistry().providerById("mlsbrn") is None


def test_dialog_preselects_the_current_raster_layer_and_builds_parameters(plugin, iface, tmp_path):
    import numpy as np
    from osgeo import gdal, osr
    from qgis.core import QgsProject, QgsRasterLayer

    path = str(tmp_path / "tile.tif")
    ds = gdal.GetDriverByName("GTiff").Create(path, 32, 32, 3, gdal.GDT_Byte)
    ds.SetGeoTransform((500000.0, 0.5, 0.0, 4000000.0, 0.0, -0.5))
    srs = osr.SpatialReference()
    srs.ImportFromEPSG(32650)
    ds.SetProjection(srs.ExportToWkt())
    for band in range(3):
        ds.GetRasterBand(band + 1).WriteArray(np.full((32, 32), 100 + band, dtype=np.uint8))
    ds = None
    other = QgsRasterLayer(path, "other")
    layer = QgsRasterLayer(path, "tile")
    assert layer.isValid()
    QgsProject.instance().addMapLayers([other, layer])
    try:
        iface.active_layer = layer
        plugin.show_dialog()
        dialog = plugin.dialog
        assert dialog.layer_combo.currentLayer() is layer
        params = dialog.parameters()
        assert params["INPUT"] == layer.id()
        assert params["OUTPUT"] == "TEMPORARY_OUTPUT"
        assert "SCORE_THRESHOLD" not in params  # "model default"
        assert params["REGULARISE"] == 0 and params["TOLERANCE"] == 1.0
        dialog.threshold_spin.setValue(0.4)
        dialog.regularise_combo.setCurrentIndex(2)
        dialog.output_widget.setFilePath(str(tmp_path / "out"))
        params = dialog.parameters()
        assert params["SCORE_THRESHOLD"] == pytest.approx(0.4)
        assert params["REGULARISE"] == 2
        assert params["OUTPUT"] == str(tmp_path / "out.gpkg")
        dialog.close()
    finally:
        QgsProject.instance().removeMapLayers([other.id(), layer.id()])
