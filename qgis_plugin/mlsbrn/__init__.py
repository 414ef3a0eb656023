"""MLS-BRN 3D Buildings: a QGIS plugin over the ``mlsbrn_geo`` core.

Importing this package needs only QGIS; the core and onnxruntime are imported when an algorithm runs,
so the plugin loads (and says what is missing) in a QGIS whose Python lacks them.
"""


def classFactory(iface):  # noqa: N802 (name fixed by QGIS)
    from .plugin import MlsbrnPlugin

    return MlsbrnPlugin(iface)
