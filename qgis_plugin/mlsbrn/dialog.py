"""The toolbar dialog: the image layer, every option of ``mlsbrn:reconstruct`` (built from the core's
option list, as the algorithm is) and the outputs; returns the algorithm's parameters.

The image is checked (a file with a CRS the core can read) before the dialog lets a run start. When a
dependency is missing the dialog shows the message and the install command (whole, with a copy button)
and keeps *Run* disabled.
"""

from __future__ import annotations

from typing import Any, Dict, Optional

from qgis.core import QgsMapLayer, QgsMapLayerProxyModel, QgsProcessing, QgsRasterLayer
from qgis.gui import QgsFileWidget, QgsMapLayerComboBox
from qgis.PyQt.QtCore import Qt
from qgis.PyQt.QtWidgets import (
    QApplication,
    QCheckBox,
    QComboBox,
    QDialog,
    QDialogButtonBox,
    QDoubleSpinBox,
    QFormLayout,
    QHBoxLayout,
    QLabel,
    QLineEdit,
    QPushButton,
    QVBoxLayout,
    QWidget,
)

from . import deps
from .algorithms import ReconstructAlgorithm, frontend

try:  # QGIS >= 3.34 / 4
    from qgis.core import Qgis

    RASTER_FILTER = Qgis.LayerFilter.RasterLayer
except AttributeError:  # QGIS 3.22
    RASTER_FILTER = QgsMapLayerProxyModel.RasterLayer


class ReconstructDialog(QDialog):
    """Image layer (the current raster layer preselected), every reconstruction option, outputs."""

    def __init__(
        self,
        parent: Optional[QWidget] = None,
        layer: Optional[QgsMapLayer] = None,
        state: Optional[deps.Status] = None,
    ) -> None:
        super().__init__(parent)
        self.setWindowTitle("Reconstruct 3D buildings")
        self.setMinimumWidth(560)
        state = state if state is not None else deps.Status([])
        form = QFormLayout()

        self.layer_combo = QgsMapLayerComboBox(self)
        self.layer_combo.setFilters(RASTER_FILTER)
        if isinstance(layer, QgsRasterLayer):
            self.layer_combo.setLayer(layer)
        form.addRow("Image layer", self.layer_combo)

        #: one widget per option of the algorithm, by parameter name
        self.option_widgets: Dict[str, QWidget] = {}
        for option in frontend.RECONSTRUCT_OPTIONS if frontend is not None else ():
            widget = self._widget(option)
            widget.setObjectName(option.name)
            self.option_widgets[option.name] = widget
            form.addRow(option.label, widget)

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
        self.problem_label = QLabel(state.text.split("\n")[0], self)
        self.problem_label.setWordWrap(True)
        self.problem_label.setTextInteractionFlags(Qt.TextInteractionFlag.TextSelectableByMouse)
        self.problem_label.setStyleSheet("color: #a40000")
        self.problem_label.setVisible(bool(state.text))
        layout.addWidget(self.problem_label)
        # the install command, whole and copyable
        self.command_edit = QLineEdit(state.command, self)
        self.command_edit.setReadOnly(True)
        self.command_edit.setCursorPosition(0)
        self.copy_button = QPushButton("Copy", self)
        self.copy_button.setToolTip("Copy the install command; run it in a terminal, then restart QGIS")
        self.copy_button.clicked.connect(self.copy_command)
        row = QHBoxLayout()
        row.addWidget(self.command_edit)
        row.addWidget(self.copy_button)
        self.command_row = QWidget(self)
        self.command_row.setLayout(row)
        self.command_row.setVisible(bool(state.command))
        layout.addWidget(self.command_row)
        layout.addLayout(form)
        self.buttons = QDialogButtonBox(
            QDialogButtonBox.StandardButton.Ok | QDialogButtonBox.StandardButton.Cancel, self
        )
        self.buttons.button(QDialogButtonBox.StandardButton.Ok).setText("Run in background")
        self.buttons.button(QDialogButtonBox.StandardButton.Ok).setEnabled(state.ok)
        self.buttons.accepted.connect(self.accept)
        self.buttons.rejected.connect(self.reject)
        layout.addWidget(self.buttons)

    # -- widgets ----------------------------------------------------------------------------------------
    def _widget(self, option: Any) -> QWidget:
        if option.kind == "enum":
            combo = QComboBox(self)
            for label, value in option.choices:
                combo.addItem(label, value)
            combo.setCurrentIndex(int(option.default or 0))
            return combo
        if option.kind == "number":
            spin = QDoubleSpinBox(self)
            low = option.minimum if option.minimum is not None else -1e9
            high = option.maximum if option.maximum is not None else 1e9
            step = 0.05 if high <= 1.0 else 1.0
            spin.setDecimals(0 if option.integer else 2)
            spin.setSingleStep(step)
            if option.optional:  # one step below the minimum means "empty"
                spin.setRange(low - step, high)
                spin.setSpecialValueText(option.empty_text or "not set")
                spin.setValue(low - step)
            else:
                spin.setRange(low, high)
                spin.setValue(float(option.default))
            if option.unit:
                spin.setSuffix(f" {option.unit}")
            return spin
        if option.kind == "file":
            widget = QgsFileWidget(self)
            widget.setFilter(f"{option.extension.upper()} file (*.{option.extension})")
            widget.lineEdit().setPlaceholderText(option.empty_text)
            return widget
        if option.kind == "raster":
            combo = QgsMapLayerComboBox(self)
            combo.setFilters(RASTER_FILTER)
            combo.setAllowEmptyLayer(True)
            combo.setLayer(None)
            return combo
        raise ValueError(f"option {option.name}: unknown kind {option.kind!r}")

    def _value(self, option: Any) -> Any:
        """The parameter value of one option's widget (None = empty)."""
        widget = self.option_widgets[option.name]
        if option.kind == "enum":
            return widget.currentIndex()
        if option.kind == "number":
            empty = option.optional and widget.value() == widget.minimum()
            return None if empty else widget.value()
        if option.kind == "file":
            return widget.filePath().strip() or None
        layer = widget.currentLayer()
        return layer.id() if layer is not None else None

    def copy_command(self) -> None:
        QApplication.clipboard().setText(self.command_edit.text())

    # -- results ----------------------------------------------------------------------------------------
    def parameters(self) -> Dict[str, Any]:
        """The parameters of :class:`~.algorithms.ReconstructAlgorithm` for the current choices."""
        alg = ReconstructAlgorithm
        layer = self.layer_combo.currentLayer()
        output = self.output_widget.filePath().strip()
        if output and not output.lower().endswith(".gpkg"):
            output += ".gpkg"
        params: Dict[str, Any] = {
            alg.INPUT: layer.id() if layer is not None else None,
            alg.OUTPUT: output or QgsProcessing.TEMPORARY_OUTPUT,
        }
        for option in frontend.RECONSTRUCT_OPTIONS if frontend is not None else ():
            value = self._value(option)
            if value is not None:
                params[option.name] = value
        cityjson = self.cityjson_widget.filePath().strip()
        if self.cityjson_check.isChecked() and cityjson:
            params[alg.CITYJSON] = cityjson
        return params

    def image_problem(self) -> str:
        """Why the chosen image cannot be reconstructed ("" if it can): checked before a run starts."""
        layer = self.layer_combo.currentLayer()
        if layer is None:
            return "Choose an image layer."
        source = layer.source().split("|")[0]
        if layer.providerType() != "gdal":
            return (
                f"The layer '{layer.name()}' is not a raster file on disk (provider {layer.providerType()}); "
                "save it as a GeoTIFF first (Export > Save As...)."
            )
        crs = layer.crs().authid() if layer.crs().isValid() else ""
        return frontend.image_problem(source, crs)

    def accept(self) -> None:
        """Start only with an image the core can read (its CRS checked now, not minutes into a run)."""
        problem = self.image_problem()
        if problem:
            self.problem_label.setText(problem)
            self.problem_label.setVisible(True)
            return
        self.problem_label.setVisible(False)
        super().accept()
