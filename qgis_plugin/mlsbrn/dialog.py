"""The toolbar dialog: pick an image layer and a few options; returns the algorithm's parameters."""

from __future__ import annotations

from typing import Any, Dict, Optional

from qgis.core import QgsMapLayer, QgsMapLayerProxyModel, QgsProcessing, QgsRasterLayer
from qgis.gui import QgsFileWidget, QgsMapLayerComboBox
from qgis.PyQt.QtCore import Qt
from qgis.PyQt.QtWidgets import (
    QCheckBox,
    QComboBox,
    QDialog,
    QDialogButtonBox,
    QDoubleSpinBox,
    QFormLayout,
    QLabel,
    QVBoxLayout,
    QWidget,
)

from .algorithms import FOOTPRINT_SOURCE_OPTIONS, REGULARISE_OPTIONS, ReconstructAlgorithm

try:  # QGIS >= 3.34 / 4
    from qgis.core import Qgis

    RASTER_FILTER = Qgis.LayerFilter.RasterLayer
except AttributeError:  # QGIS 3.22
    RASTER_FILTER = QgsMapLayerProxyModel.RasterLayer


class ReconstructDialog(QDialog):
    """Image layer (the current raster layer preselected), model, threshold, regularisation, outputs."""

    def __init__(
        self, parent: Optional[QWidget] = None, layer: Optional[QgsMapLayer] = None, problem: str = ""
    ) -> None:
        super().__init__(parent)
        self.setWindowTitle("Reconstruct 3D buildings")
        self.setMinimumWidth(520)
        form = QFormLayout()

        self.layer_combo = QgsMapLayerComboBox(self)
        self.layer_combo.setFilters(RASTER_FILTER)
        if isinstance(layer, QgsRasterLayer):
            self.layer_combo.setLayer(layer)
        form.addRow("Image layer", self.layer_combo)

        self.model_widget = QgsFileWidget(self)
        self.model_widget.setFilter("ONNX model (*.onnx)")
        self.model_widget.lineEdit().setPlaceholderText("embedded default model")
        form.addRow("Model", self.model_widget)

        self.threshold_spin = QDoubleSpinBox(self)
        self.threshold_spin.setRange(0.0, 1.0)
        self.threshold_spin.setSingleStep(0.05)
        self.threshold_spin.setDecimals(2)
        self.threshold_spin.setSpecialValueText("model default")  # shown at 0.00
        self.threshold_spin.setValue(0.0)
        form.addRow("Score threshold", self.threshold_spin)

        self.regularise_combo = QComboBox(self)
        for label, value in REGULARISE_OPTIONS:
            self.regularise_combo.addItem(label, value)
        form.addRow("Regularisation", self.regularise_combo)

        self.tolerance_spin = QDoubleSpinBox(self)
        self.tolerance_spin.setRange(0.0, 20.0)
        self.tolerance_spin.setValue(1.0)
        self.tolerance_spin.setSuffix(" m")
        form.addRow("Tolerance", self.tolerance_spin)

        self.footprint_combo = QComboBox(self)
        for label, value in FOOTPRINT_SOURCE_OPTIONS:
            self.footprint_combo.addItem(label, value)
        form.addRow("Footprints from", self.footprint_combo)

        self.output_widget = QgsFileWidget(self)
        self.output_widget.setStorageMode(QgsFileWidget.StorageMode.SaveFile)
        self.output_widget.setFilter("GeoPackage (*.gpkg)")
        self.output_widget.lineEdit().setPlaceholderText("temporary GeoPackage")
        form.addRow("Buildings (GeoPackage)", self.output_widget)

        self.cityjson_check = QCheckBox("Also write CityJSON (LoD1.2)", self)
        self.cityjson_widget = QgsFileWidget(self)
        self.cityjson_widget.setStorageMode(QgsFileWidget.StorageMode.SaveFile)
        self.cityjson_widget.setFilter("CityJSON (*.city.json *.json)")
        self.cityjson_widget.setEnabled(False)
        self.cityjson_check.toggled.connect(self.cityjson_widget.setEnabled)
        form.addRow(self.cityjson_check, self.cityjson_widget)

        layout = QVBoxLayout(self)
        self.problem_label = QLabel(problem, self)
        self.problem_label.setWordWrap(True)
        self.problem_label.setTextInteractionFlags(Qt.TextInteractionFlag.TextSelectableByMouse)
        self.problem_label.setStyleSheet("color: #a40000")
        self.problem_label.setVisible(bool(problem))
        layout.addWidget(self.problem_label)
        layout.addLayout(form)
        self.buttons = QDialogButtonBox(
            QDialogButtonBox.StandardButton.Ok | QDialogButtonBox.StandardButton.Cancel, self
        )
        self.buttons.button(QDialogButtonBox.StandardButton.Ok).setText("Run in background")
        self.buttons.button(QDialogButtonBox.StandardButton.Ok).setEnabled(not problem)
        self.buttons.accepted.connect(self.accept)
        self.buttons.rejected.connect(self.reject)
        layout.addWidget(self.buttons)

    def parameters(self) -> Dict[str, Any]:
        """The parameters of :class:`~.algorithms.ReconstructAlgorithm` for the current choices."""
        alg = ReconstructAlgorithm
        layer = self.layer_combo.currentLayer()
        output = self.output_widget.filePath().strip()
        if output and not output.lower().endswith(".gpkg"):
            output += ".gpkg"
        params: Dict[str, Any] = {
            alg.INPUT: layer.id() if layer is not None else None,
            alg.MODEL: self.model_widget.filePath().strip() or None,
            alg.REGULARISE: self.regularise_combo.currentIndex(),
            alg.TOLERANCE: self.tolerance_spin.value(),
            alg.FOOTPRINT_SOURCE: self.footprint_combo.currentIndex(),
            alg.OUTPUT: output or QgsProcessing.TEMPORARY_OUTPUT,
        }
        if self.threshold_spin.value() > 0.0:
            params[alg.SCORE_THRESHOLD] = self.threshold_spin.value()
        cityjson = self.cityjson_widget.filePath().strip()
        if self.cityjson_check.isChecked() and cityjson:
            params[alg.CITYJSON] = cityjson
        return params
