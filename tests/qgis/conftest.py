"""Fixtures for the plugin tests in a real, headless QGIS (run them with ``scripts/test_qgis.sh``).

Outside QGIS's Python the QGIS test modules skip with a reason; with ``MLSBRN_REQUIRE_QGIS=1`` (set by
``scripts/test_qgis.sh`` when ``CI=true``) a QGIS that does not import fails the run instead.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any, List, Optional, Tuple

import pytest

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")

ROOT = Path(__file__).resolve().parents[2]
PLUGIN_ROOT = ROOT / "qgis_plugin"
if str(PLUGIN_ROOT) not in sys.path:
    sys.path.insert(0, str(PLUGIN_ROOT))
SKIP_REASON = "QGIS's Python (python3-qgis) is not importable here; run scripts/test_qgis.sh"

try:
    import qgis.core  # noqa: F401

    HAVE_QGIS = True
except Exception as exc:  # ImportError, or a broken install (e.g. numpy ABI)
    HAVE_QGIS = False
    if os.environ.get("MLSBRN_REQUIRE_QGIS") == "1":
        raise RuntimeError(f"MLSBRN_REQUIRE_QGIS=1 but QGIS does not import: {exc}") from exc


@pytest.fixture(scope="session")
def qgis_app(tmp_path_factory: pytest.TempPathFactory) -> Any:
    """One QgsApplication (GUI enabled, offscreen, a throw-away profile folder) with Processing initialised."""
    from qgis.core import QgsApplication

    profile = tmp_path_factory.mktemp("qgis-profile")
    app = QgsApplication([], True, str(profile))
    QgsApplication.setPrefixPath("/usr", True)
    app.initQgis()
    processing_dir = "/usr/share/qgis/python/plugins"
    if processing_dir not in sys.path:
        sys.path.append(processing_dir)
    from processing.core.Processing import Processing

    Processing.initialize()
    yield app
    # no exitQgis(): tearing QGIS down at interpreter exit is not what is tested and can crash


class FakeMessageBar:
    """Records what the plugin pushes to QGIS's message bar (texts, and the message widgets themselves)."""

    def __init__(self) -> None:
        self.messages: List[Tuple[str, str, Any]] = []
        self.items: List[Any] = []

    def pushMessage(self, title: str, text: str, level: Any = 0, duration: int = -1) -> None:  # noqa: N802
        self.messages.append((title, text, level))

    def pushWidget(self, item: Any, level: Any = 0, duration: int = 0) -> None:  # noqa: N802
        self.items.append(item)
        self.messages.append((item.title(), item.text(), level))


class FakeIface:
    """The part of QgisInterface the plugin uses, backed by real Qt widgets."""

    def __init__(self) -> None:
        from qgis.PyQt.QtWidgets import QMainWindow, QToolBar

        self.main_window = QMainWindow()
        self.toolbar = QToolBar("Plugins", self.main_window)
        self.main_window.addToolBar(self.toolbar)
        self.raster_menus: dict = {}
        self.bar = FakeMessageBar()
        self.active_layer: Optional[Any] = None

    def mainWindow(self) -> Any:  # noqa: N802
        return self.main_window

    def messageBar(self) -> FakeMessageBar:  # noqa: N802
        return self.bar

    def activeLayer(self) -> Any:  # noqa: N802
        return self.active_layer

    def addToolBarIcon(self, action: Any) -> None:  # noqa: N802
        self.toolbar.addAction(action)

    def removeToolBarIcon(self, action: Any) -> None:  # noqa: N802
        self.toolbar.removeAction(action)

    def addPluginToRasterMenu(self, name: str, action: Any) -> None:  # noqa: N802
        self.raster_menus.setdefault(name, []).append(action)

    def removePluginRasterMenu(self, name: str, action: Any) -> None:  # noqa: N802
        self.raster_menus.get(name, []).remove(action)
        if not self.raster_menus.get(name):
            self.raster_menus.pop(name, None)


@pytest.fixture
def iface(qgis_app: Any) -> FakeIface:
    return FakeIface()


@pytest.fixture
def plugin(iface: FakeIface) -> Any:
    """The plugin created through classFactory, with initGui() done; unloaded afterwards."""
    import mlsbrn

    instance = mlsbrn.classFactory(iface)
    instance.initGui()
    yield instance
    instance.unload()


@pytest.fixture(scope="session")
def scene(qgis_app: Any, tmp_path_factory: pytest.TempPathFactory) -> Any:
    """A generated 256 px off-nadir tile on disk (GeoTIFF, truth GeoPackage) and its oracle ONNX model."""
    from oracle import make_scene

    return make_scene(tmp_path_factory.mktemp("scene"))


def wait_for(condition: Any, timeout_s: float = 120.0) -> bool:
    """Process Qt events until ``condition()`` is true or ``timeout_s`` passed; return the last value."""
    import time

    from qgis.core import QgsApplication

    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        QgsApplication.processEvents()
        if condition():
            return True
        time.sleep(0.02)
    QgsApplication.processEvents()
    return bool(condition())
