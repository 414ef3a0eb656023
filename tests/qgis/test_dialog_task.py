"""Results reach the map: the Toolbox's background run with "Open output file after running algorithm" and
the toolbar button -> dialog -> background task path add the buildings (coloured by height, extruded by
height_m in the 3D view) and the roofs (outlines); a cancelled task is reported as cancelled, at info level."""

from __future__ import annotations

import pytest
from conftest import wait_for

pytest.importorskip(
    "qgis.core", reason="QGIS's Python (python3-qgis) is not importable; run scripts/test_qgis.sh"
)

pytestmark = pytest.mark.qgis


@pytest.fixture
def image_layer(scene, iface):
    from qgis.core import QgsProject, QgsRasterLayer

    layer = QgsRasterLayer(str(scene.image), "scene")
    assert layer.isValid()
    QgsProject.instance().addMapLayer(layer)
    iface.active_layer = layer
    yield layer
    QgsProject.instance().removeAllMapLayers()


def _result_layers(n_buildings):
    """The buildings and roofs layers in the project; checks their styling."""
    from qgis.core import QgsGraduatedSymbolRenderer, QgsProject, QgsSingleSymbolRenderer, QgsVectorLayer

    vectors = [lyr for lyr in QgsProject.instance().mapLayers().values() if isinstance(lyr, QgsVectorLayer)]
    by_table = {lyr.source().rsplit("layername=", 1)[-1]: lyr for lyr in vectors}
    assert sorted(by_table) == ["buildings", "roofs"], [lyr.source() for lyr in vectors]
    buildings, roofs = by_table["buildings"], by_table["roofs"]
    assert buildings.featureCount() == n_buildings and roofs.featureCount() == n_buildings

    renderer = buildings.renderer()
    assert isinstance(renderer, QgsGraduatedSymbolRenderer) and renderer.classAttribute() == "height_m"
    ranges = renderer.ranges()
    heights = [f["height_m"] for f in buildings.getFeatures()]
    assert len(ranges) >= 2
    assert ranges[0].lowerValue() <= min(heights) + 1e-6 and ranges[-1].upperValue() >= max(heights) - 1e-6
    assert len({r.symbol().color().name() for r in ranges}) == len(ranges)  # a colour ramp
    assert buildings.opacity() < 0.7  # the image and its roofs stay visible under the footprints

    roof_renderer = roofs.renderer()
    assert isinstance(roof_renderer, QgsSingleSymbolRenderer)
    fill = roof_renderer.symbol().symbolLayer(0)
    assert fill.brushStyle() == 0  # Qt.NoBrush: outlines only

    from qgis._3d import QgsPolygon3DSymbol, QgsVectorLayer3DRenderer
    from qgis.core import QgsAbstract3DSymbol

    renderer3d = buildings.renderer3D()
    assert isinstance(renderer3d, QgsVectorLayer3DRenderer)
    symbol = renderer3d.symbol()
    assert isinstance(symbol, QgsPolygon3DSymbol)
    prop = symbol.dataDefinedProperties().property(QgsAbstract3DSymbol.PropertyExtrusionHeight)
    assert prop.isActive() and "height_m" in prop.expressionString()
    # the expression gives each building its height
    from qgis.core import QgsExpressionContext, QgsExpressionContextUtils

    context = QgsExpressionContext()
    context.appendScopes(QgsExpressionContextUtils.globalProjectLayerScopes(buildings))
    for feature in buildings.getFeatures():
        context.setFeature(feature)
        value, ok = prop.valueAsDouble(context, 0.0)
        assert ok and value == pytest.approx(feature["height_m"])
    # the roofs are drawn above the footprints
    order = [lyr.id() for lyr in QgsProject.instance().layerTreeRoot().layerOrder()]
    assert order.index(roofs.id()) < order.index(buildings.id())
    return buildings, roofs


@pytest.mark.parametrize("destination", ["file", "temporary"])
def test_toolbox_background_run_with_open_output_adds_styled_buildings_and_roofs(
    plugin, scene, image_layer, tmp_path, destination
):
    """What the Toolbox does: a QgsProcessingAlgRunnerTask (a background thread), then Processing's own
    handleAlgorithmResults for the outputs marked "open output" (a destination project)."""
    from processing.gui.Postprocessing import handleAlgorithmResults
    from qgis.core import (
        QgsApplication,
        QgsProcessing,
        QgsProcessingAlgRunnerTask,
        QgsProcessingContext,
        QgsProcessingFeedback,
        QgsProcessingOutputLayerDefinition,
        QgsProject,
    )

    alg = QgsApplication.processingRegistry().createAlgorithmById("mlsbrn:reconstruct")
    target = str(tmp_path / "toolbox.gpkg") if destination == "file" else QgsProcessing.TEMPORARY_OUTPUT
    params = {
        "INPUT": image_layer.id(),
        "MODEL": str(scene.model),
        "OUTPUT": QgsProcessingOutputLayerDefinition(target, QgsProject.instance()),
    }
    context = QgsProcessingContext()
    context.setProject(QgsProject.instance())
    feedback = QgsProcessingFeedback()
    task = QgsProcessingAlgRunnerTask(alg, params, context, feedback)
    done = []
    task.executed.connect(lambda ok, results: done.append((ok, results)))
    QgsApplication.taskManager().addTask(task)
    assert wait_for(lambda: done, timeout_s=180)
    ok, results = done[0]
    assert ok and results["N_BUILDINGS"] == scene.n_buildings
    assert handleAlgorithmResults(alg, context, feedback, False)
    buildings, _ = _result_layers(scene.n_buildings)
    assert buildings.source().startswith(results["OUTPUT"])
    if destination == "file":
        assert results["OUTPUT"] == target


def test_button_opens_the_dialog_and_the_task_adds_the_styled_layers(
    plugin, iface, scene, image_layer, tmp_path
):
    from qgis.core import QgsApplication, QgsProject

    plugin.action.trigger()  # the toolbar button
    dialog = plugin.dialog
    assert dialog.isVisible() and dialog.layer_combo.currentLayer() is image_layer
    assert dialog.problem_label.isHidden() and dialog.command_row.isHidden()  # every dependency is there
    dialog.option_widgets["MODEL"].setFilePath(str(scene.model))
    dialog.option_widgets["MIN_AREA"].setValue(4.0)  # reaches the run record below
    out = tmp_path / "from_dialog.gpkg"
    dialog.output_widget.setFilePath(str(out))
    dialog.accept()  # "Run in background"
    assert len(plugin._running) == 1  # a task was queued, the call did not block until the end
    assert wait_for(lambda: not plugin._running, timeout_s=180)  # the task finished
    assert wait_for(lambda: QgsApplication.taskManager().countActiveTasks() == 0, timeout_s=30)
    assert len(plugin.added_layers) == 2, iface.bar.messages
    assert all(layer.id() in QgsProject.instance().mapLayers() for layer in plugin.added_layers)
    buildings, roofs = _result_layers(scene.n_buildings)
    assert out.is_file() and buildings.source() == f"{out}|layername=buildings"
    from mlsbrn_geo.writers.gpkg import read_run_record

    assert read_run_record(out)["parameters"]["min_area_m2"] == 4.0
    assert any(f"{scene.n_buildings} buildings added" in text for _, text, _ in iface.bar.messages)


def test_cancelling_the_task_is_reported_as_cancelled_adds_nothing_and_writes_nothing(
    plugin, iface, scene, image_layer, tmp_path
):
    from oracle import tile_repeated
    from qgis.core import Qgis, QgsApplication, QgsProject, QgsRasterLayer

    logged = []
    QgsApplication.messageLog().messageReceived.connect(
        lambda text, tag, level: logged.append((tag, level, text))
    )
    big = QgsRasterLayer(str(tile_repeated(scene.image, tmp_path / "big.tif", 8)), "big")
    QgsProject.instance().addMapLayer(big)
    out = tmp_path / "never.gpkg"
    task = plugin.run_task({"INPUT": big.id(), "MODEL": str(scene.model), "OUTPUT": str(out)})
    ends, progress = [], []
    task.taskTerminated.connect(lambda: ends.append("terminated"))
    task.taskCompleted.connect(lambda: ends.append("completed"))
    task.progressChanged.connect(progress.append)
    assert wait_for(lambda: progress and progress[-1] > 0, timeout_s=60)
    task.cancel()
    assert wait_for(lambda: QgsApplication.taskManager().countActiveTasks() == 0, timeout_s=60)
    assert wait_for(lambda: not plugin._running, timeout_s=10)
    assert ends == ["terminated"]
    assert max(progress) < 60
    assert plugin.added_layers == []
    assert sorted(p.name for p in tmp_path.iterdir() if not p.name.endswith(".aux.xml")) == ["big.tif"]
    mine = [(text, level) for _, text, level in iface.bar.messages]
    assert mine == [("Reconstruction cancelled.", Qgis.MessageLevel.Info)]
    assert not [
        entry for entry in logged if entry[1] == Qgis.MessageLevel.Critical
    ]  # no red failure anywhere
