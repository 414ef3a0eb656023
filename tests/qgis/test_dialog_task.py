"""The toolbar button -> dialog -> background task path: the result is added to the project, styled by height."""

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


def test_button_opens_the_dialog_and_the_task_adds_a_layer_styled_by_height(
    plugin, iface, scene, image_layer, tmp_path
):
    from qgis.core import QgsApplication, QgsGraduatedSymbolRenderer, QgsProject

    plugin.action.trigger()  # the toolbar button
    dialog = plugin.dialog
    assert dialog.isVisible() and dialog.layer_combo.currentLayer() is image_layer
    assert not dialog.problem_label.isVisible()  # every dependency is there
    dialog.model_widget.setFilePath(str(scene.model))
    out = tmp_path / "from_dialog.gpkg"
    dialog.output_widget.setFilePath(str(out))
    dialog.accept()  # "Run in background"
    assert len(plugin._running) == 1  # a task was queued, the call did not block until the end
    assert wait_for(lambda: not plugin._running, timeout_s=120)  # the task finished
    assert plugin.added_layers, iface.bar.messages
    assert wait_for(lambda: QgsApplication.taskManager().countActiveTasks() == 0, timeout_s=30)

    (layer,) = plugin.added_layers
    assert layer.id() in QgsProject.instance().mapLayers()
    assert layer.featureCount() == scene.n_buildings and out.is_file()
    renderer = layer.renderer()
    assert isinstance(renderer, QgsGraduatedSymbolRenderer)
    assert renderer.classAttribute() == "height_m"
    ranges = renderer.ranges()
    assert len(ranges) >= 2
    heights = [f["height_m"] for f in layer.getFeatures()]
    assert ranges[0].lowerValue() <= min(heights) + 1e-6 and ranges[-1].upperValue() >= max(heights) - 1e-6
    colours = {r.symbol().color().name() for r in ranges}
    assert len(colours) == len(ranges)  # a colour ramp, not one colour
    try:
        import qgis._3d  # noqa: F401
    except ImportError:
        pass
    else:
        assert layer.renderer3D() is not None  # extruded by height in the 3D view
    assert any("buildings added" in text for _, text, _ in iface.bar.messages)


def test_cancelling_the_task_adds_nothing_and_writes_nothing(plugin, iface, scene, image_layer, tmp_path):
    from oracle import tile_repeated
    from qgis.core import QgsApplication, QgsProject, QgsRasterLayer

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
    assert sorted(p.name for p in tmp_path.iterdir()) == ["big.tif"]
    assert any("failed or was cancelled" in text for _, text, _ in iface.bar.messages)
