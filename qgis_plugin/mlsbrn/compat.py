"""Small shims so the plugin runs on QGIS 3.22+ (Qt5) and QGIS 4 (Qt6), where enum names moved."""

from __future__ import annotations

from typing import Any

from qgis.core import (
    Qgis,
    QgsProcessing,
    QgsProcessingParameterField,
    QgsProcessingParameterNumber,
    QgsVectorFileWriter,
)


def _enum(new_path: str, old: Any, old_name: str) -> Any:
    """``Qgis.<new_path>`` where it exists (QGIS >= 3.36 / 4), else ``old.<old_name>`` (QGIS 3.22)."""
    value: Any = Qgis
    try:
        for part in new_path.split("."):
            value = getattr(value, part)
        return value
    except AttributeError:
        return getattr(old, old_name)


NUMBER_DOUBLE = _enum("ProcessingNumberParameterType.Double", QgsProcessingParameterNumber, "Double")
NUMBER_INTEGER = _enum("ProcessingNumberParameterType.Integer", QgsProcessingParameterNumber, "Integer")
VECTOR_POLYGON = _enum("ProcessingSourceType.VectorPolygon", QgsProcessing, "TypeVectorPolygon")
FIELD_ANY = _enum("ProcessingFieldParameterDataType.Any", QgsProcessingParameterField, "Any")
VECTOR_ANY = _enum("ProcessingSourceType.VectorAnyGeometry", QgsProcessing, "TypeVectorAnyGeometry")
WRITER_NO_ERROR = getattr(QgsVectorFileWriter, "NoError", None)
if WRITER_NO_ERROR is None:  # QGIS 4: scoped enum
    WRITER_NO_ERROR = QgsVectorFileWriter.WriterError.NoError
