"""Take the documentation screenshots (docs/img/qgis-*.png) in the real QGIS desktop application.

    bash scripts/qgis_screenshots.sh [--model M.onnx] [--out DIR]

The shell script starts QGIS (``qgis --code`` this file, a fresh profile) on a virtual X display
(Xvfb, Mesa's software OpenGL) and passes its settings in ``MLSBRN_SHOTS_*`` variables. Inside QGIS
this script loads the plugin with the application's own ``iface``, adds the embedded sample scene,
fills the plugin's dialog (model: the embedded default) and grabs it (``qgis-dialog.png``), runs it
(the plugin's background task, its loading and styling of the result layers), renders the styled
map (buildings by height, roofs as outlines, over the image: ``qgis-result.png``), then opens
*View > New 3D Map View*, tilts its camera, waits until the 3D scene has loaded and grabs the 3D
view from the screen (``qgis-3d.png``).

QGIS 3.22's Python cannot reach the 3D canvas or its camera (``Qgs3DMapCanvas`` has no binding; the
offscreen 3D engine is C++ only), so the camera is set the way QGIS itself restores it: the project
is written, the ``<camera>`` of its saved 3D view is edited (pitch, yaw, distance) and the project
is opened again. The scene has loaded when the 3D view's "pending jobs" indicator stays hidden.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
import traceback
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any, Callable, List

#: camera of the 3D picture: pitch from straight down (deg), heading (deg, clockwise), distance (m)
CAMERA_PITCH_DEG = 45.0
CAMERA_YAW_DEG = 25.0
CAMERA_DIST_M = 540.0
#: size of the 3D view window on the virtual screen (px)
VIEW_3D_SIZE = (1200, 800)


def log(*parts: object) -> None:
    print("screenshots:", *parts, flush=True)


def wait_for(condition: Callable[[], bool], timeout_s: float) -> bool:
    """Process Qt events until ``condition()`` is true or ``timeout_s`` passed (the tests' helper)."""
    from conftest import wait_for as process_events_until

    return process_events_until(condition, timeout_s)


def settle(seconds: float) -> None:
    wait_for(lambda: False, seconds)


def save_png(image: Any, path: Path, max_kb: int = 390) -> Path:
    """Save a QImage as PNG under ``max_kb``: over it, 256 colours (Pillow's octree keeps the few strong
    colours of legends and renderers), then scaled down in 10 % steps (smooth) while still over it."""
    from qgis.PyQt.QtCore import Qt

    try:
        from PIL import Image
    except ImportError:
        Image = None  # noqa: N806
    scale, small = 1.0, image
    while True:
        small.save(str(path))
        if Image is not None and path.stat().st_size > max_kb * 1024:
            with Image.open(path) as im:
                rgb = im.convert("RGB")
            rgb.quantize(256, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE).save(
                path, optimize=True
            )
        if path.stat().st_size <= max_kb * 1024 or scale < 0.55:
            break
        scale -= 0.1
        small = image.scaledToWidth(round(image.width() * scale), Qt.TransformationMode.SmoothTransformation)
    log(f"wrote {path} ({small.width()} x {small.height()} px, {path.stat().st_size // 1024} kB)")
    return path


def shoot_dialog(plugin: Any, model: str, work: Path, out: Path) -> Path:
    """Open the plugin's dialog, fill model and outputs, grab it; then start the run (accept)."""
    plugin.show_dialog()
    dialog = plugin.dialog
    if model:  # empty: the embedded default model
        dialog.option_widgets["MODEL"].setFilePath(model)
    dialog.output_widget.setFilePath(str(work / "buildings.gpkg"))
    dialog.cityjson_check.setChecked(True)
    dialog.cityjson_widget.setFilePath(str(work / "buildings.city.json"))
    dialog.resize(max(760, dialog.sizeHint().width()), dialog.sizeHint().height())
    settle(1.0)
    path = save_png(dialog.grab().toImage(), out / "qgis-dialog.png")
    dialog.accept()
    return path


def shoot_map(layers: List[Any], image: Any, title: str, out: Path) -> Path:
    """The styled result over the image, rendered as the map canvas would (800 x 800 px), with a legend."""
    from qgis.core import QgsMapRendererParallelJob, QgsMapSettings
    from qgis.PyQt.QtCore import QSize
    from qgis.PyQt.QtGui import QColor

    buildings = next(lyr for lyr in layers if "roofs" not in lyr.source())
    settings = QgsMapSettings()
    settings.setLayers([*sorted(layers, key=lambda lyr: "roofs" not in lyr.source()), image])
    settings.setDestinationCrs(image.crs())
    settings.setExtent(image.extent())
    settings.setOutputSize(QSize(800, 800))
    settings.setBackgroundColor(QColor(255, 255, 255))
    job = QgsMapRendererParallelJob(settings)
    job.start()
    job.waitForFinished()
    picture = job.renderedImage()
    _legend(picture, buildings, title)
    return save_png(picture, out / "qgis-result.png")


def _legend(picture: Any, layer: Any, title: str) -> None:
    """Draw the height classes of the plugin's graduated renderer and a title onto the map picture."""
    from qgis.PyQt.QtCore import QRectF, Qt
    from qgis.PyQt.QtGui import QColor, QFont, QFontMetrics, QPainter

    painter = QPainter(picture)
    painter.setFont(QFont("Sans", 10))
    ranges = layer.renderer().ranges()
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


def _widgets(class_name: str) -> List[Any]:
    from qgis.PyQt.QtWidgets import QWidget
    from qgis.utils import iface

    return [w for w in iface.mainWindow().findChildren(QWidget) if w.metaObject().className() == class_name]


def tilt_saved_3d_view(project_file: Path) -> None:
    """Edit the first saved 3D view of a project file: camera pitch / yaw / distance, window size."""
    tree = ET.parse(project_file)
    view = tree.getroot().find("mapViewDocks3D/view")
    if view is None:
        raise RuntimeError(f"{project_file} has no saved 3D map view; did 'New 3D Map View' open one?")
    width, height = VIEW_3D_SIZE
    view.set("floating", "1")
    view.set("x", "0")
    view.set("y", "0")
    view.set("width", str(width))
    view.set("height", str(height + 40))  # + the 3D view's toolbar
    camera = view.find("camera")
    if camera is None:
        raise RuntimeError(f"{project_file}: the saved 3D view has no <camera>")
    camera.set("pitch", str(CAMERA_PITCH_DEG))
    camera.set("yaw", str(CAMERA_YAW_DEG))
    camera.set("dist", str(CAMERA_DIST_M))
    camera.set("x", "0")
    camera.set("y", "0")
    tree.write(project_file, encoding="utf-8", xml_declaration=False)


def scene_loaded() -> bool:
    """True when a 3D view is shown and its pending-jobs indicator (a progress bar) is hidden."""
    from qgis.PyQt.QtWidgets import QProgressBar

    docks = _widgets("Qgs3DMapCanvasDockWidget")
    if not docks:
        return False
    bars = docks[0].findChildren(QProgressBar)
    return not any(bar.isVisible() for bar in bars)


def shoot_3d(image: Any, work: Path, out: Path) -> Path:
    """Open a 3D map view of the project, tilt its camera, wait for the scene, grab it from the screen."""
    from qgis.core import QgsProject
    from qgis.PyQt.QtWidgets import QAction, QApplication
    from qgis.utils import iface

    canvas = iface.mapCanvas()
    canvas.setExtent(image.extent())
    canvas.refresh()
    settle(2.0)
    action = iface.mainWindow().findChild(QAction, "mActionNew3DMapCanvas")
    if action is None:
        raise RuntimeError("QGIS has no 'New 3D Map View' action (mActionNew3DMapCanvas): built without 3D?")
    action.trigger()
    if not wait_for(lambda: bool(_widgets("Qgs3DMapCanvas")), 30):
        raise RuntimeError("'New 3D Map View' opened no 3D canvas")
    settle(2.0)
    project_file = work / "shots.qgs"
    if not QgsProject.instance().write(str(project_file)):
        raise RuntimeError(f"could not write {project_file}")
    tilt_saved_3d_view(project_file)
    QgsProject.instance().setDirty(False)
    iface.addProject(str(project_file))  # closes the old 3D view, restores the saved one with its camera
    if not wait_for(lambda: bool(_widgets("Qgs3DMapCanvas")), 60):
        raise RuntimeError("the reopened project restored no 3D view")
    for nav in _widgets("Qgs3DNavigationWidget"):
        nav.hide()  # the on-screen camera buttons
    # loaded: the pending-jobs indicator hidden for 8 s in a row (tiles load in waves), at most 5 minutes
    start = time.monotonic()
    calm_since = None
    while time.monotonic() - start < 300:
        settle(0.5)
        if scene_loaded():
            calm_since = calm_since or time.monotonic()
            if time.monotonic() - calm_since >= 8 and time.monotonic() - start >= 15:
                break
        else:
            calm_since = None
    else:
        log("the 3D scene still had pending jobs after 5 minutes; grabbing what is drawn")
    log(f"3D scene loaded after {time.monotonic() - start:.0f} s")
    view = _widgets("Qgs3DMapCanvas")[0]
    top_left = view.mapToGlobal(view.rect().topLeft())
    shot = (
        QApplication.primaryScreen()
        .grabWindow(0, top_left.x(), top_left.y(), view.width(), view.height())
        .toImage()
    )
    colours = {shot.pixel(x, y) for x in range(0, shot.width(), 23) for y in range(0, shot.height(), 23)}
    if len(colours) < 50:
        raise RuntimeError(f"the grabbed 3D view is nearly blank ({len(colours)} colours sampled)")
    return save_png(_trim(shot), out / "qgis-3d.png")


def _trim(image: Any, margin: int = 12) -> Any:
    """``image`` cut to what differs from its top-left (sky) colour, plus ``margin`` px."""
    from qgis.PyQt.QtCore import QRect

    sky = image.pixel(0, 0)
    w, h = image.width(), image.height()
    rows = [y for y in range(0, h, 2) if any(image.pixel(x, y) != sky for x in range(0, w, 4))]
    cols = [x for x in range(0, w, 2) if any(image.pixel(x, y) != sky for y in range(0, h, 4))]
    if not rows or not cols:
        return image
    x0, y0 = max(0, cols[0] - margin), max(0, rows[0] - margin)
    x1, y1 = min(w, cols[-1] + margin), min(h, rows[-1] + margin)
    return image.copy(QRect(x0, y0, x1 - x0, y1 - y0))


def run() -> int:
    root = Path(os.environ["MLSBRN_ROOT"])
    out = Path(os.environ.get("MLSBRN_SHOTS_OUT") or root / "docs" / "img")
    out.mkdir(parents=True, exist_ok=True)
    sys.path[:0] = [str(root / "qgis_plugin"), str(root / "tests" / "qgis")]
    from processing.core.Processing import Processing
    from qgis.core import QgsProject, QgsRasterLayer
    from qgis.utils import iface

    Processing.initialize()
    import mlsbrn

    from mlsbrn_geo.api import SAMPLE_DIR, default_model_path
    from mlsbrn_geo.writers.gpkg import read_run_record

    model = os.environ.get("MLSBRN_SHOTS_MODEL", "")
    default_model_path()  # the embedded model is there (else one clear error)
    work = Path(tempfile.mkdtemp(prefix="mlsbrn-shots-"))
    plugin = mlsbrn.classFactory(iface)
    plugin.initGui()
    image = QgsRasterLayer(str(SAMPLE_DIR / "image.tif"), "sample scene (generated, off-nadir)")
    QgsProject.instance().addMapLayer(image)
    iface.setActiveLayer(image)
    written = [shoot_dialog(plugin, model, work, out)]
    t0 = time.monotonic()
    if not wait_for(lambda: len(plugin.added_layers) == 2, timeout_s=900):
        raise RuntimeError(f"the reconstruction added {len(plugin.added_layers)} layers, not 2 (see the log)")
    log(f"reconstruction done in {time.monotonic() - t0:.0f} s")
    buildings = next(lyr for lyr in plugin.added_layers if "roofs" not in lyr.source())
    run_record = read_run_record(buildings.source().split("|")[0])
    model_name = f"{run_record.get('model_name', '?')} {run_record.get('model_version', '')}".strip()
    title = f"{buildings.featureCount()} buildings (roofs: white outlines), model {model_name}"
    written.append(shoot_map(plugin.added_layers, image, title, out))
    written.append(shoot_3d(image, work, out))
    log("done:", *written)
    return 0


def _main() -> None:
    code = 1
    try:
        code = run()
    except Exception:
        traceback.print_exc()
        sys.stderr.flush()
    os._exit(code)  # leave QGIS at once: no "save the project?" question, no teardown


if __name__ in ("__main__", "__console__") or os.environ.get("MLSBRN_SHOTS_RUN") == "1":
    from qgis.PyQt.QtCore import QTimer

    QTimer.singleShot(2000, _main)  # once the main window is up
