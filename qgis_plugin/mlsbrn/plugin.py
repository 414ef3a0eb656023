"""The plugin object: registers the Processing provider, adds the toolbar button and menu entry, and runs
the dialog's choices as a background task (the same algorithm as the Toolbox), then adds the result
to the project styled by height."""

from __future__ import annotations

from typing import Any, Dict, List, Optional

from qgis.core import (
    Qgis,
    QgsApplication,
    QgsMapLayer,
    QgsMessageLog,
    QgsProcessing,
    QgsProcessingAlgRunnerTask,
    QgsProcessingContext,
    QgsProcessingFeedback,
    QgsProcessingOutputLayerDefinition,
    QgsProject,
)
from qgis.gui import QgsMessageBar
from qgis.PyQt.QtGui import QIcon
from qgis.PyQt.QtWidgets import QApplication, QPushButton

try:  # Qt6 (QGIS 4)
    from qgis.PyQt.QtGui import QAction
except ImportError:  # Qt5
    from qgis.PyQt.QtWidgets import QAction

from . import deps
from .algorithms import frontend
from .provider import ICON_PATH, MlsbrnProvider

MENU = "&MLS-BRN 3D Buildings"
ALGORITHM_ID = "mlsbrn:reconstruct"
LOG_TAG = "MLS-BRN"


class MlsbrnPlugin:
    """Created by QGIS through :func:`classFactory` with the QGIS interface ``iface``."""

    def __init__(self, iface: Any) -> None:
        self.iface = iface
        self.provider: Optional[MlsbrnProvider] = None
        self.action: Optional[QAction] = None
        self.dialog = None
        self.state = deps.Status([])
        self._running: List[Any] = []  # (task, context, feedback): kept alive while a task runs
        self.added_layers: List[QgsMapLayer] = []

    # -- QGIS hooks -------------------------------------------------------------------------------------
    def initProcessing(self) -> None:
        if self.provider is None:
            self.provider = MlsbrnProvider()
            QgsApplication.processingRegistry().addProvider(self.provider)

    def initGui(self) -> None:
        self.initProcessing()
        self.action = QAction(QIcon(ICON_PATH), "Reconstruct 3D buildings…", self.iface.mainWindow())
        self.action.setObjectName("mlsbrnReconstruct")
        self.action.setToolTip("3D buildings (footprints and heights) from the current off-nadir image layer")
        self.action.triggered.connect(self.show_dialog)
        self.iface.addToolBarIcon(self.action)
        self.iface.addPluginToRasterMenu(MENU, self.action)
        if not self.check_dependencies().ok:
            self.report_missing()

    def unload(self) -> None:
        if self.action is not None:
            self.iface.removePluginRasterMenu(MENU, self.action)
            self.iface.removeToolBarIcon(self.action)
            self.action.deleteLater()
            self.action = None
        if self.provider is not None:
            QgsApplication.processingRegistry().removeProvider(self.provider)
            self.provider = None

    # -- missing dependencies ---------------------------------------------------------------------------
    def check_dependencies(self) -> deps.Status:
        """Import-check the core's dependencies: one answer for the message bar, the dialog and the algorithms."""
        self.state = deps.status()
        return self.state

    def report_missing(self) -> str:
        """Tell the user (message bar + log) what is missing; the bar has the command whole, with a copy button."""
        text = self.state.text
        QgsMessageLog.logMessage(text, LOG_TAG, Qgis.MessageLevel.Warning)
        bar = self.iface.messageBar()
        if bar is not None:
            item = QgsMessageBar.createMessage("MLS-BRN", text.split("\n")[0])
            if self.state.command:
                copy = QPushButton("Copy install command", item)
                copy.setToolTip(self.state.command)
                copy.clicked.connect(lambda: QApplication.clipboard().setText(self.state.command))
                item.layout().addWidget(copy)
            details = QPushButton("Details…", item)
            details.clicked.connect(self.show_dialog)
            item.layout().addWidget(details)
            bar.pushWidget(item, Qgis.MessageLevel.Warning, 0)
        return text

    # -- dialog and background task ---------------------------------------------------------------------
    def show_dialog(self) -> None:
        from .dialog import ReconstructDialog

        state = self.check_dependencies()
        self.dialog = ReconstructDialog(self.iface.mainWindow(), self.iface.activeLayer(), state)
        self.dialog.accepted.connect(lambda: self.run_task(self.dialog.parameters()))
        self.dialog.show()

    def run_task(self, parameters: Dict[str, Any]) -> QgsProcessingAlgRunnerTask:
        """Run ``mlsbrn:reconstruct`` with ``parameters`` as a QgsTask, opening its output as the Toolbox's
        "Open output file after running algorithm" does (the same loading and styling)."""
        algorithm = QgsApplication.processingRegistry().createAlgorithmById(ALGORITHM_ID)
        parameters = dict(parameters)
        output = parameters.get("OUTPUT") or QgsProcessing.TEMPORARY_OUTPUT
        if not isinstance(output, QgsProcessingOutputLayerDefinition):
            parameters["OUTPUT"] = QgsProcessingOutputLayerDefinition(output, QgsProject.instance())
        context = QgsProcessingContext()
        context.setProject(QgsProject.instance())
        feedback = _Feedback()
        task = QgsProcessingAlgRunnerTask(algorithm, parameters, context, feedback)
        entry = (task, context, feedback)
        self._running.append(entry)

        def on_executed(ok: bool, results: Dict[str, Any]) -> None:
            self._running.remove(entry)
            if ok:
                self._add_results(algorithm, context, feedback, results)
            elif feedback.isCanceled():
                self._push(frontend.cancelled_text(), Qgis.MessageLevel.Info)
            else:
                error = feedback.errors[-1] if feedback.errors else "see the Processing log"
                self._push(f"Reconstruction failed: {error}", Qgis.MessageLevel.Critical)

        task.executed.connect(on_executed)
        QgsApplication.taskManager().addTask(task)
        return task

    def _add_results(
        self, algorithm: Any, context: QgsProcessingContext, feedback: Any, results: Dict[str, Any]
    ) -> List[QgsMapLayer]:
        from processing.gui.Postprocessing import handleAlgorithmResults

        added: List[QgsMapLayer] = []
        project = QgsProject.instance()
        project.layersAdded.connect(added.extend)
        try:
            handleAlgorithmResults(algorithm, context, feedback, False)
        finally:
            project.layersAdded.disconnect(added.extend)
        self.added_layers.extend(added)
        path = results.get("OUTPUT", "")
        if not added:
            self._push(f"could not open the result {path}", Qgis.MessageLevel.Critical)
            return added
        self._push(f"{results.get('N_BUILDINGS', 0)} buildings added from {path}", Qgis.MessageLevel.Success)
        return added

    def _push(self, text: str, level: Any) -> None:
        QgsMessageLog.logMessage(text, LOG_TAG, level)
        bar = self.iface.messageBar()
        if bar is not None:
            bar.pushMessage("MLS-BRN", text, level, 10)


class _Feedback(QgsProcessingFeedback):
    """A feedback that keeps the errors reported to it (the last one is shown in the message bar)."""

    def __init__(self) -> None:
        super().__init__()
        self.errors: List[str] = []

    def reportError(self, error: str, fatalError: bool = False) -> None:  # noqa: N802, N803 (QGIS names)
        self.errors.append(error)
        super().reportError(error, fatalError)
