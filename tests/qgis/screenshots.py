"""Take the documentation screenshots headless from a real QGIS run (docs/img/qgis-*.png).

    QT_QPA_PLATFORM=offscreen .venv-qgis/bin/python tests/qgis/screenshots.py [--model M.onnx]

Renders the plugin's dialog (``QWidget.grab``) and the map of a reconstruction result as the plugin
styles it (buildings by height, roofs as outlines) over the image (QgsMapRendererParallelJob). No 3D
view: QGIS 3.22's Python has no offscreen 3D scene, and a print layout's 3D map item never finished
rendering headless (Xvfb, Mesa) here. Without ``--model`` (and without an embedded default model) it
runs the oracle model of the tests on a generated scene, and says so in the picture's title.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path[:0] = [str(HERE), str(ROOT / "qgis_plugin")]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", help="ONNX model (default: the embedded one, else the tests' oracle)")
    parser.add_argument("--out", default=str(ROOT / "docs" / "img"), help="folder for the PNG files")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    from qgis.core import (
        QgsApplication,
        QgsMapRendererParallelJob,
        QgsMapSettings,
        QgsProject,
        QgsRasterLayer,
    )
    from qgis.PyQt.QtCore import QSize
    from qgis.PyQt.QtGui import QColor

    app = QgsApplication([], True, tempfile.mkdtemp(prefix="qgis-profile-"))
    app.initQgis()
    sys.path.append("/usr/share/qgis/python/plugins")
    from processing.core.Processing import Processing

    Processing.initialize()
    import mlsbrn
    from conftest import FakeIface, wait_for
    from oracle import make_scene

    work = Path(tempfile.mkdtemp(prefix="mlsbrn-shots-"))
    scene = make_scene(work / "scene", size=512, seed=11, style="suburb")
    model = args.model
    label = "model " + Path(model).name if model else ""
    if not model:
        try:
            from mlsbrn_geo.api import default_model_path

            model = str(default_model_path())
            label = "embedded default model"
        except Exception:
            model = str(scene.model)
            label = "oracle model (test fixture)"

    iface = FakeIface()
    plugin = mlsbrn.classFactory(iface)
    plugin.initGui()
    image = QgsRasterLayer(str(scene.image), "generated off-nadir scene")
    QgsProject.instance().addMapLayer(image)
    iface.active_layer = image

    plugin.show_dialog()
    dialog = plugin.dialog
    dialog.option_widgets["MODEL"].setFilePath(model)
    dialog.output_widget.setFilePath(str(work / "buildings.gpkg"))
    dialog.cityjson_check.setChecked(True)
    dialog.cityjson_widget.setFilePath(str(work / "buildings.city.json"))
    dialog.resize(max(760, dialog.sizeHint().width()), dialog.sizeHint().height())
    dialog.grab().save(str(out / "qgis-dialog.png"))
    dialog.accept()
    if not wait_for(lambda: len(plugin.added_layers) == 2, timeout_s=600):
        print("reconstruction failed:", iface.bar.messages, file=sys.stderr)
        return 1
    buildings, roofs = sorted(plugin.added_layers, key=lambda lyr: "roofs" in lyr.source())

    settings = QgsMapSettings()
    settings.setLayers([roofs, buildings, image])
    settings.setDestinationCrs(image.crs())
    settings.setExtent(image.extent())
    settings.setOutputSize(QSize(800, 800))
    settings.setBackgroundColor(QColor(255, 255, 255))
    job = QgsMapRendererParallelJob(settings)
    job.start()
    job.waitForFinished()
    picture = job.renderedImage()
    _legend(picture, buildings, f"{buildings.featureCount()} buildings (roofs: white outlines), {label}")
    picture.save(str(out / "qgis-result.png"))
    written = [out / "qgis-dialog.png", out / "qgis-result.png"]
    print(*written)
    sys.stdout.flush()
    os._exit(0)


def _legend(picture, layer, title: str) -> None:
    """Draw the height classes of the plugin's graduated renderer and a title onto the map picture."""
    from qgis.PyQt.QtCore import QRectF, Qt
    from qgis.PyQt.QtGui import QColor, QFont, QPainter

    painter = QPainter(picture)
    painter.setFont(QFont("Sans", 10))
    ranges = layer.renderer().ranges()
    from qgis.PyQt.QtGui import QFontMetrics

    width = QFontMetrics(painter.font()).horizontalAdvance(title) + 24
    box = QRectF(10, 10, max(200, width), 28 + 20 * len(ranges))
    painter.fillRect(box, QColor(255, 255, 255, 220))
    painter.setPen(QColor(0, 0, 0))
    painter.drawText(QRectF(18, 14, box.width(), 20), Qt.AlignmentFlag.AlignLeft, title)
    for i, rng in enumerate(ranges):
        y = 38 + 20 * i
        painter.fillRect(QRectF(18, y, 24, 14), rng.symbol().color())
        painter.drawText(QRectF(50, y - 2, 200, 18), Qt.AlignmentFlag.AlignLeft, f"height {rng.label()}")
    painter.end()


if __name__ == "__main__":
    sys.exit(main())
