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
    assert ids == ["mlsbrn:evaluate", "mlsbrn:prepare", "mlsbrn:reconstruct"]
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
        "ANGLE_MODE", "MIN_HEIGHT", "TTA", "OFF_NADIR", "SENSOR_AZIMUTH", "DEM", "OUTPUT", "CITYJSON",
    ):  # fmt: skip
        assert name in names, name
    assert names["INPUT"].type() == "raster"
    assert names["DEM"].type() == "raster" and names["DEM"].flags() & names["DEM"].FlagOptional
    assert names["MODEL"].flags() & names["MODEL"].FlagOptional
    assert names["OUTPUT"].type() == "vectorDestination"
    assert len(names["REGULARISE"].options()) == 4
    assert len(names["TTA"].options()) == 5 and names["TTA"].defaultValue() == 0  # the model's choice
    assert {o.name() for o in alg.outputDefinitions()} >= {"OUTPUT", "CITYJSON", "N_BUILDINGS"}
    assert names["TOLERANCE"].defaultValue() == 1.0 and names["MIN_AREA"].defaultValue() == 10.0
    assert names["MIN_HEIGHT"].defaultValue() == 4.0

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


def _tile(path, crs=True):
    import numpy as np
    from osgeo import gdal, osr

    ds = gdal.GetDriverByName("GTiff").Create(str(path), 32, 32, 3, gdal.GDT_Byte)
    if crs:
        ds.SetGeoTransform((500000.0, 0.5, 0.0, 4000000.0, 0.0, -0.5))
        srs = osr.SpatialReference()
        srs.ImportFromEPSG(32650)
        ds.SetProjection(srs.ExportToWkt())
    for band in range(3):
        ds.GetRasterBand(band + 1).WriteArray(np.full((32, 32), 100 + band, dtype=np.uint8))
    ds = None
    return str(path)


def test_dialog_preselects_the_current_raster_layer_and_builds_parameters(plugin, iface, tmp_path):
    from qgis.core import QgsProject, QgsRasterLayer

    path = _tile(tmp_path / "tile.tif")
    other = QgsRasterLayer(path, "other")
    layer = QgsRasterLayer(path, "tile")
    assert layer.isValid()
    QgsProject.instance().addMapLayers([other, layer])
    try:
        iface.active_layer = layer
        plugin.show_dialog()
        dialog = plugin.dialog
        widgets = dialog.option_widgets
        assert dialog.layer_combo.currentLayer() is layer
        params = dialog.parameters()
        assert params["INPUT"] == layer.id()
        assert params["OUTPUT"] == "TEMPORARY_OUTPUT"
        assert "SCORE_THRESHOLD" not in params and "MODEL" not in params and "DEM" not in params  # empty
        assert params["REGULARISE"] == 0 and params["TOLERANCE"] == 1.0 and params["TTA"] == 0
        widgets["SCORE_THRESHOLD"].setValue(0.4)
        widgets["REGULARISE"].setCurrentIndex(2)
        widgets["TTA"].setCurrentIndex(1)  # off: one run per tile
        widgets["OFF_NADIR"].setValue(0.0)  # nadir is a value, not "empty"
        widgets["DEM"].setLayer(other)
        dialog.output_widget.setFilePath(str(tmp_path / "out"))
        params = dialog.parameters()
        assert params["SCORE_THRESHOLD"] == pytest.approx(0.4)
        assert params["REGULARISE"] == 2 and params["TTA"] == 1 and params["OFF_NADIR"] == 0.0
        assert params["DEM"] == other.id()
        assert params["OUTPUT"] == str(tmp_path / "out.gpkg")
        dialog.close()
    finally:
        QgsProject.instance().removeMapLayers([other.id(), layer.id()])


def test_dialog_offers_every_option_of_the_algorithm(plugin, iface, tmp_path):
    """The quick dialog and the Toolbox algorithm offer the same options, with the same choices and defaults."""
    from qgis.core import QgsApplication, QgsProcessingContext, QgsProject, QgsRasterLayer
    from qgis.PyQt.QtWidgets import QComboBox, QDoubleSpinBox

    alg = QgsApplication.processingRegistry().algorithmById("mlsbrn:reconstruct")
    layer = QgsRasterLayer(_tile(tmp_path / "tile.tif"), "tile")
    QgsProject.instance().addMapLayer(layer)
    try:
        iface.active_layer = layer
        plugin.show_dialog()
        dialog = plugin.dialog
        alg_names = {p.name() for p in alg.parameterDefinitions()}
        dialog_names = set(dialog.option_widgets) | {"INPUT", "OUTPUT", "CITYJSON"}
        assert dialog_names == alg_names
        for name, widget in dialog.option_widgets.items():
            definition = alg.parameterDefinition(name)
            assert widget.parent() is dialog and not widget.isHidden(), name
            if definition.type() == "enum":
                assert isinstance(widget, QComboBox)
                assert [widget.itemText(i) for i in range(widget.count())] == definition.options(), name
                assert widget.currentIndex() == definition.defaultValue(), name
            elif definition.type() == "number":
                assert isinstance(widget, QDoubleSpinBox)
                if definition.defaultValue() is not None:
                    assert widget.value() == definition.defaultValue(), name
                assert widget.maximum() == definition.maximum(), name
        # every widget set to a non-default value: all of them become valid algorithm parameters
        dialog.cityjson_check.setChecked(True)
        dialog.cityjson_widget.setFilePath(str(tmp_path / "b.city.json"))
        dialog.option_widgets["MODEL"].setFilePath(str(tmp_path / "m.onnx"))
        for name, widget in dialog.option_widgets.items():
            if isinstance(widget, QComboBox) and name != "DEM":
                widget.setCurrentIndex(widget.count() - 1)
            elif isinstance(widget, QDoubleSpinBox):
                widget.setValue(widget.maximum() / 2)
        dialog.option_widgets["DEM"].setLayer(layer)
        params = dialog.parameters()
        assert set(params) == alg_names
        context = QgsProcessingContext()
        context.setProject(QgsProject.instance())
        (tmp_path / "m.onnx").write_bytes(b"")
        ok, why = alg.checkParameterValues(params, context)
        assert ok, why
        dialog.close()
    finally:
        QgsProject.instance().removeMapLayer(layer.id())


def test_dialog_checks_the_image_crs_before_it_starts(plugin, iface, tmp_path):
    from qgis.core import QgsCoordinateReferenceSystem, QgsProject, QgsRasterLayer

    layer = QgsRasterLayer(_tile(tmp_path / "nocrs.tif", crs=False), "nocrs")
    layer.setCrs(QgsCoordinateReferenceSystem("EPSG:32650"))  # set in QGIS only, not in the file
    QgsProject.instance().addMapLayer(layer)
    try:
        iface.active_layer = layer
        plugin.show_dialog()
        dialog = plugin.dialog
        started = []
        dialog.accepted.disconnect()
        dialog.accepted.connect(lambda: started.append(True))
        dialog.accept()  # "Run in background"
        assert started == [] and dialog.isVisible()  # no task for an image the core cannot read
        text = dialog.problem_label.text()
        assert not dialog.problem_label.isHidden()
        assert "no CRS" in text and "EPSG:32650" in text and "pixel_coords" not in text
        dialog.close()
    finally:
        QgsProject.instance().removeMapLayer(layer.id())
