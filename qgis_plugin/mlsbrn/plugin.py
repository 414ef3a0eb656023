"""The plugin object: registers the Processing provider, adds the toolbar button and menu entry, and runs
the dialog's choices as a background task (the same algorithm as the Toolbox), then adds the result
to the project styled by height."""

from __future__ import annotations

import os
from typing import Any, Dict, List, Optional

from qgis.core import (
    Qgis,
    QgsApplication,
    QgsMessageLog,
    QgsProcessingAlgRunnerTask,
    QgsProcessingContext,
    QgsProcessingFeedback,
    QgsProject,
    QgsVectorLayer,
)
from qgis.PyQt.QtGui import QIcon

try:  # Qt6 (QGIS 4)
    from qgis.PyQt.QtGui import QAction
except ImportError:  # Qt5
    from qgis.PyQt.QtWidgets import QAction

from . import deps
from .provider import ICON_PATH, MlsbrnProvider

MENU = "&MLS-BRN 3D Buildings"
ALGORITHM_ID = "mlsbrn:reconstruct"
LOG_TAG = "MLS-BRN"
BUILDINGS_LAYER = "buildings"


class MlsbrnPlugin:
    """Created by QGIS through :func:`classFactory` with the QGIS interface ``iface``."""

    def __init__(self, iface: Any) -> None:
        self.iface = iface
        self.provider: Optional[MlsbrnProvider] = None
        self.action: Optional[QAction] = None
        self.dialog = None
        self.missing: List[deps.Missing] = []
        self._running: List[Any] = []  # (task, context, feedback): kept alive while a task runs
        self.added_layers: List[QgsVectorLayer] = []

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
        self.missing = deps.check()
        if self.missing:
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
    def report_missing(self) -> str:
        """Tell the user (message bar + log) what is missing and the command that installs it."""
        text = deps.message(self.missing)
        QgsMessageLog.logMessage(text, LOG_TAG, Qgis.MessageLevel.Warning)
        bar = self.iface.messageBar()
        if bar is not None:
            bar.pushMessage("MLS-BRN", text, Qgis.MessageLevel.Warning, 0)
        return text

    # -- dialog and background task ---------------------------------------------------------------------
    def show_dialog(self) -> None:
        from .dialog import ReconstructDialog

        self.missing = deps.check(import_modules=True)
        problem = deps.message(self.missing)
        self.dialog = ReconstructDialog(self.iface.mainWindow(), self.iface.activeLayer(), problem)
        self.dialog.accepted.connect(lambda: self.run_task(self.dialog.parameters()))
        self.dialog.show()

    def run_task(self, parameters: Dict[str, Any]) -> QgsProcessingAlgRunnerTask:
        """Run ``mlsbrn:reconstruct`` with ``parameters`` as a QgsTask; on success add the styled layer."""
        algorithm = QgsApplication.processingRegistry().createAlgorithmById(ALGORITHM_ID)
        context = QgsProcessingContext()
        context.setProject(QgsProject.instance())
        feedback = QgsProcessingFeedback()
        task = QgsProcessingAlgRunnerTask(algorithm, parameters, context, feedback)
        entry = (task, context, feedback)
        self._running.append(entry)

        def on_executed(ok: bool, results: Dict[str, Any]) -> None:
            self._running.remove(entry)
            if ok:
                self._add_result(results)
            else:
                self._report_failure(feedback)

        task.executed.connect(on_executed)
        QgsApplication.taskManager().addTask(task)
        return task

    def _add_result(self, results: Dict[str, Any]) -> Optional[QgsVectorLayer]:
        from .styling import style_by_height

        path = results["OUTPUT"]
        name = f"Buildings ({os.path.splitext(os.path.basename(path))[0]})"
        layer = QgsVectorLayer(f"{path}|layername={BUILDINGS_LAYER}", name, "ogr")
        if not layer.isValid():
            self._push(f"could not open the result {path}", Qgis.MessageLevel.Critical)
            return None
        style_by_height(layer)
        QgsProject.instance().addMapLayer(layer)
        self.added_layers.append(layer)
        self._push(
            f"{results.get('N_BUILDINGS', layer.featureCount())} buildings added from {path}",
            Qgis.MessageLevel.Success,
        )
        return layer

    def _report_failure(self, feedback: QgsProcessingFeedback) -> None:
        log = ""
        if hasattr(feedback, "textLog"):
            log = feedback.textLog().strip().splitlines()[-1:] or [""]
            log = log[0]
        self._push(f"Reconstruction failed or was cancelled. {log}".strip(), Qgis.MessageLevel.Critical)

    def _push(self, text: str, level: Any) -> None:
        QgsMessageLog.logMessage(text, LOG_TAG, level)
        bar = self.iface.messageBar()
        if bar is not None:
            bar.pushMessage("MLS-BRN", text, level, 10)
