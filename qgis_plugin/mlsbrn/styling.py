"""QGIS styling of the result layers: buildings coloured by height (see-through, over the image) and extruded
by height in the 3D map view; roofs as outlines. Field names and the extrusion expression are the core's
(:mod:`mlsbrn_geo.frontend`)."""

from __future__ import annotations

from typing import Any, Optional

from qgis.core import (
    QgsClassificationJenks,
    QgsFillSymbol,
    QgsGradientColorRamp,
    QgsGraduatedSymbolRenderer,
    QgsSingleSymbolRenderer,
    QgsStyle,
    QgsSymbol,
    QgsVectorLayer,
)
from qgis.PyQt.QtGui import QColor

from . import deps

deps.use_bundled_core()
from mlsbrn_geo.frontend import EXTRUSION_EXPRESSION, HEIGHT_FIELD  # noqa: E402 (after the path is set)

#: fill opacity of the footprints: the image (and its roofs) stays visible under them
BUILDINGS_OPACITY = 0.55
ROOF_OUTLINE = "255,255,255"
ROOF_OUTLINE_WIDTH_MM = "0.5"


def _ramp() -> QgsGradientColorRamp:
    ramp = QgsStyle.defaultStyle().colorRamp("Viridis")
    if ramp is None:  # a profile without the default style database
        ramp = QgsGradientColorRamp(QColor(68, 1, 84), QColor(253, 231, 37))
    return ramp


def style_result_layer(layer: QgsVectorLayer, role: str) -> None:
    """Style a layer of a result GeoPackage by its role: ``buildings`` or ``roofs``."""
    if role == "roofs":
        style_roofs(layer)
    else:
        style_by_height(layer)


def style_by_height(
    layer: QgsVectorLayer, classes: int = 5, field: str = HEIGHT_FIELD
) -> QgsGraduatedSymbolRenderer:
    """Colour ``layer``'s buildings by ``field`` (metres) in ``classes`` natural-breaks classes, and extrude
    them by it in the 3D view; return the 2D renderer."""
    index = layer.fields().indexOf(field)
    if index < 0:
        raise ValueError(
            f"layer {layer.name()!r} has no field {field!r}; is it a buildings layer from mlsbrn?"
        )
    renderer = QgsGraduatedSymbolRenderer(field)
    symbol = QgsSymbol.defaultSymbol(layer.geometryType())
    renderer.setSourceSymbol(symbol)
    renderer.setClassificationMethod(QgsClassificationJenks())
    renderer.updateClasses(layer, max(1, min(classes, max(1, layer.featureCount()))))
    renderer.updateColorRamp(_ramp())
    for i, rng in enumerate(renderer.ranges()):
        renderer.updateRangeLabel(i, f"{rng.lowerValue():.1f} – {rng.upperValue():.1f} m")
    layer.setRenderer(renderer)
    layer.setOpacity(BUILDINGS_OPACITY)
    set_3d_extrusion(layer)
    layer.triggerRepaint()
    return renderer


def style_roofs(layer: QgsVectorLayer) -> QgsSingleSymbolRenderer:
    """Draw the roofs as outlines only (no fill), so that the image and the footprints show through."""
    symbol = QgsFillSymbol.createSimple(
        {"style": "no", "outline_color": ROOF_OUTLINE, "outline_width": ROOF_OUTLINE_WIDTH_MM}
    )
    renderer = QgsSingleSymbolRenderer(symbol)
    layer.setRenderer(renderer)
    layer.triggerRepaint()
    return renderer


def set_3d_extrusion(layer: QgsVectorLayer, expression: str = EXTRUSION_EXPRESSION) -> Optional[Any]:
    """Extrude the footprints by ``expression`` (metres) in QGIS's 3D map view, standing on the terrain
    (the project's DEM, if one is set as the 3D terrain). None where QGIS lacks its 3D library."""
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
    props.setProperty(extrusion, QgsProperty.fromExpression(expression))
    symbol.setDataDefinedProperties(props)
    try:
        from qgis.core import Qgis

        symbol.setAltitudeClamping(Qgis.AltitudeClamping.Terrain)  # QGIS >= 3.26
    except AttributeError:
        from qgis._3d import Qgs3DTypes

        symbol.setAltitudeClamping(Qgs3DTypes.AltClampTerrain)
    renderer = QgsVectorLayer3DRenderer(symbol)
    layer.setRenderer3D(renderer)
    return renderer
