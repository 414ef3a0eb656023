"""QGIS-side styling of a buildings layer: graduated colours by height and, where QGIS has a 3D view, extrusion."""

from __future__ import annotations

from typing import Optional

from qgis.core import (
    QgsClassificationJenks,
    QgsGradientColorRamp,
    QgsGraduatedSymbolRenderer,
    QgsStyle,
    QgsSymbol,
    QgsVectorLayer,
)
from qgis.PyQt.QtGui import QColor

HEIGHT_FIELD = "height_m"


def _ramp() -> QgsGradientColorRamp:
    ramp = QgsStyle.defaultStyle().colorRamp("Viridis")
    if ramp is None:  # a profile without the default style database
        ramp = QgsGradientColorRamp(QColor(68, 1, 84), QColor(253, 231, 37))
    return ramp


def style_by_height(
    layer: QgsVectorLayer, classes: int = 5, field: str = HEIGHT_FIELD
) -> QgsGraduatedSymbolRenderer:
    """Colour ``layer``'s buildings by ``field`` (metres) in ``classes`` natural-breaks classes; return the renderer."""
    index = layer.fields().indexOf(field)
    if index < 0:
        raise ValueError(
            f"layer {layer.name()!r} has no field {field!r}; is it a buildings layer from mlsbrn?"
        )
    renderer = QgsGraduatedSymbolRenderer(field)
    symbol = QgsSymbol.defaultSymbol(layer.geometryType())
    symbol.setOpacity(0.85)
    renderer.setSourceSymbol(symbol)
    renderer.setClassificationMethod(QgsClassificationJenks())
    renderer.updateClasses(layer, max(1, min(classes, max(1, layer.featureCount()))))
    renderer.updateColorRamp(_ramp())
    for i, rng in enumerate(renderer.ranges()):
        renderer.updateRangeLabel(i, f"{rng.lowerValue():.1f} – {rng.upperValue():.1f} m")
    layer.setRenderer(renderer)
    _set_3d_extrusion(layer, field)
    layer.triggerRepaint()
    return renderer


def _set_3d_extrusion(layer: QgsVectorLayer, field: str) -> Optional[object]:
    """Extrude the footprints by ``field`` in QGIS's 3D map view (skipped where the 3D library is absent)."""
    try:
        from qgis._3d import QgsPolygon3DSymbol, QgsVectorLayer3DRenderer
    except ImportError:
        return None
    from qgis.core import QgsAbstract3DSymbol, QgsProperty

    extrusion = getattr(QgsAbstract3DSymbol, "PropertyExtrusionHeight", None)
    if extrusion is None:  # QGIS 4: scoped enum
        extrusion = QgsAbstract3DSymbol.Property.ExtrusionHeight
    symbol = QgsPolygon3DSymbol()
    props = symbol.dataDefinedProperties()
    props.setProperty(extrusion, QgsProperty.fromField(field))
    symbol.setDataDefinedProperties(props)
    renderer = QgsVectorLayer3DRenderer(symbol)
    layer.setRenderer3D(renderer)
    return renderer
