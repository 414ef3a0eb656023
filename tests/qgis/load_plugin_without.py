"""Start the plugin the way QGIS does (qgis.utils.loadPlugin/startPlugin) with some modules hidden.

    python load_plugin_without.py PLUGINS_DIR MODULE [MODULE...]

Hidden modules behave as not installed (a meta-path finder raises ModuleNotFoundError for them).
``sys.executable`` is set to a pyenv-like shim of another Python first (what QGIS can have), so the
message must name the interpreter from ``sys.exec_prefix``. Prints one JSON object: whether the plugin
started, what it pushed to the message bar (texts and buttons) and the log, what the dialog shows, what
the copy button puts on the clipboard, and what running its algorithm said. Used by
test_missing_dependencies.py.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile

HIDDEN = set(sys.argv[2:])


class _Hide:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in HIDDEN:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None


sys.meta_path.insert(0, _Hide())
SHIM = os.path.join(tempfile.gettempdir(), ".pyenv", "shims", "python3")
sys.executable = SHIM
os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # conftest.FakeIface
sys.path.insert(0, sys.argv[1])

from qgis.core import QgsApplication, QgsProcessingException, QgsProcessingFeedback  # noqa: E402

app = QgsApplication([], True, tempfile.mkdtemp(prefix="qgis-profile-"))
app.initQgis()
sys.path.append("/usr/share/qgis/python/plugins")
from processing.core.Processing import Processing  # noqa: E402

Processing.initialize()
import processing  # noqa: E402
import qgis.utils  # noqa: E402
from conftest import FakeIface  # noqa: E402
from qgis.PyQt.QtWidgets import QApplication, QDialogButtonBox, QPushButton  # noqa: E402

logged = []
QgsApplication.messageLog().messageReceived.connect(lambda text, tag, level: logged.append([tag, text]))
qgis.utils.iface = FakeIface()
loaded = qgis.utils.loadPlugin("mlsbrn")
started = qgis.utils.startPlugin("mlsbrn")
QgsApplication.processEvents()
plugin = qgis.utils.plugins["mlsbrn"]
bar_items = qgis.utils.iface.bar.items
buttons = [b.text() for item in bar_items for b in item.findChildren(QPushButton)]
clipboard = {}
for item in bar_items:
    for button in item.findChildren(QPushButton):
        if button.text() == "Copy install command":
            QApplication.clipboard().clear()
            button.click()
            clipboard["bar"] = QApplication.clipboard().text()
plugin.show_dialog()  # what the toolbar button does
QApplication.clipboard().clear()
plugin.dialog.copy_button.click()
clipboard["dialog"] = QApplication.clipboard().text()
dialog = {
    "problem": plugin.dialog.problem_label.text() if not plugin.dialog.problem_label.isHidden() else "",
    "command": plugin.dialog.command_edit.text() if not plugin.dialog.command_row.isHidden() else "",
    "run_enabled": plugin.dialog.buttons.button(QDialogButtonBox.StandardButton.Ok).isEnabled(),
}
alg = QgsApplication.processingRegistry().algorithmById("mlsbrn:reconstruct")
can_execute = list(alg.canExecute()) if alg is not None else None
run_error = None
from osgeo import gdal  # noqa: E402

image = os.path.join(tempfile.mkdtemp(prefix="mlsbrn-"), "tile.tif")
ds = gdal.GetDriverByName("GTiff").Create(image, 16, 16, 3, gdal.GDT_Byte)
ds.SetGeoTransform((500000.0, 0.5, 0.0, 4000000.0, 0.0, -0.5))
ds = None


class _Feedback(QgsProcessingFeedback):
    errors: list = []

    def reportError(self, error, fatalError=False):  # noqa: N802
        self.errors.append(error)


feedback = _Feedback()
try:
    processing.run("mlsbrn:reconstruct", {"INPUT": image, "OUTPUT": "TEMPORARY_OUTPUT"}, feedback=feedback)
except QgsProcessingException as exc:
    run_error = [str(exc), *feedback.errors]
print(
    json.dumps(
        {
            "loaded": loaded,
            "started": started,
            "hidden_importable": [m for m in HIDDEN if m in sys.modules],
            "message_bar": [text for _, text, _ in qgis.utils.iface.bar.messages],
            "bar_buttons": buttons,
            "clipboard": clipboard,
            "state": [plugin.state.missing, plugin.state.command],
            "exec_prefix": sys.exec_prefix,
            "shim": SHIM,
            "log": [text for tag, text in logged if tag == "MLS-BRN"],
            "can_execute": can_execute,
            "dialog": dialog,
            "run_error": run_error,
        }
    )
)
sys.stdout.flush()
os._exit(0)  # skip QGIS teardown
