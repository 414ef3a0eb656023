"""The Processing provider "MLS-BRN 3D buildings" (id ``mlsbrn``)."""

from __future__ import annotations

import os
from typing import List

from qgis.core import QgsProcessingProvider
from qgis.PyQt.QtGui import QIcon

from .algorithms import EvaluateAlgorithm, PrepareAlgorithm, ReconstructAlgorithm

ICON_PATH = os.path.join(os.path.dirname(__file__), "icon.svg")


class MlsbrnProvider(QgsProcessingProvider):
    """Lists the plugin's algorithms in the Toolbox, models, batch mode and ``qgis_process``."""

    def id(self) -> str:
        return "mlsbrn"

    def name(self) -> str:
        return "MLS-BRN 3D buildings"

    def longName(self) -> str:
        return "MLS-BRN 3D buildings from off-nadir images"

    def icon(self) -> QIcon:
        return QIcon(ICON_PATH)

    def svgIconPath(self) -> str:
        return ICON_PATH

    def loadAlgorithms(self) -> None:
        for algorithm in (ReconstructAlgorithm(), EvaluateAlgorithm(), PrepareAlgorithm()):
            self.addAlgorithm(algorithm)

    def supportedOutputVectorLayerExtensions(self) -> List[str]:
        return ["gpkg"]

    def defaultVectorFileExtension(self, hasGeometry: bool = True) -> str:
        return "gpkg"
