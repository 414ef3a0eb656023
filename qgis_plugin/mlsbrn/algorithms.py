"""Processing algorithms: thin wrappers that turn QGIS parameters into calls of the core (``mlsbrn_geo``).

The core is imported only inside :meth:`processAlgorithm` (and the dependency check), so the provider
and its algorithms load and list even when the core is missing; running then fails with the message
from :mod:`.deps` naming what is missing and the command that installs it.
"""

from __future__ import annotations

import os
import uuid
from typing import Any, Dict, List, Optional, Tuple

from qgis.core import (
    QgsProcessingAlgorithm,
    QgsProcessingContext,
    QgsProcessingException,
    QgsProcessingFeedback,
    QgsProcessingOutputNumber,
    QgsProcessingParameterEnum,
    QgsProcessingParameterFile,
    QgsProcessingParameterFileDestination,
    QgsProcessingParameterNumber,
    QgsProcessingParameterRasterLayer,
    QgsProcessingParameterVectorDestination,
    QgsProcessingParameterVectorLayer,
    QgsProcessingUtils,
    QgsProviderRegistry,
    QgsRasterLayer,
    QgsVectorFileWriter,
    QgsVectorLayer,
)

from . import deps
from .compat import NUMBER_DOUBLE, VECTOR_ANY, VECTOR_POLYGON, WRITER_NO_ERROR

#: (label shown in QGIS, value passed to ``mlsbrn_geo.api.reconstruct``); the first is the default.
REGULARISE_OPTIONS: List[Tuple[str, str]] = [
    ("Right angles", "right_angles"),
    ("Right angles and diagonals", "right_angles_diagonals"),
    ("Any angle", "any_angle"),
    ("None (mask outline, simplified)", "none"),
]
FOOTPRINT_SOURCE_OPTIONS: List[Tuple[str, Optional[str]]] = [
    ("The model's choice", None),
    ("Footprint head (ROFE)", "rofe"),
    ("Roof shifted back by its offset", "roof_offset"),
    ("Roof shifted back by the offset its height implies (needs view angles)", "roof_height"),
]
ANGLE_MODE_OPTIONS: List[Tuple[str, str]] = [
    ("Auto (image metadata if present, else predicted)", "auto"),
    ("Predicted from the image", "predicted"),
    ("Image metadata / overrides", "metadata"),
]
TTA_OPTIONS: List[Tuple[str, Optional[int]]] = [
    ("The model's choice", None),
    ("Off: 1 run per tile (fastest)", 1),
    ("2 copies: the tile and its half turn", 2),
    ("4 copies: + both mirrors", 4),
    ("8 copies: every mirror and quarter turn", 8),
]


def _tr(text: str) -> str:
    return text


def _gdal_file(layer: Optional[QgsRasterLayer], what: str) -> str:
    """The file behind a GDAL raster layer, or a clear error."""
    if layer is None:
        raise QgsProcessingException(f"{what}: no raster layer given")
    source = layer.source().split("|")[0]
    if layer.providerType() != "gdal" or not os.path.isfile(source):
        raise QgsProcessingException(
            f"{what} '{layer.name()}' is not a raster file on disk (provider {layer.providerType()}, "
            f"source {layer.source()!r}); save it as a GeoTIFF first (Export > Save As...)"
        )
    return source


def _vector_file(layer: Optional[QgsVectorLayer], what: str, context: QgsProcessingContext) -> str:
    """A vector file the core can read for ``layer``: the layer's own file when it is a plain file (or
    its ``buildings`` layer), else a copy of the layer's features in a temporary GeoPackage."""
    if layer is None:
        raise QgsProcessingException(f"{what}: no vector layer given")
    parts = QgsProviderRegistry.instance().decodeUri(layer.providerType(), layer.source())
    path = parts.get("path") or ""
    sublayer = parts.get("layerName") or ""
    plain = (
        layer.providerType() == "ogr"
        and os.path.isfile(path)
        and sublayer in ("", "buildings")
        and not parts.get("subset")
        and not layer.subsetString()
    )
    if plain:
        return path
    copy = os.path.join(QgsProcessingUtils.tempFolder(), f"{what.split()[0].lower()}_{uuid.uuid4().hex}.gpkg")
    options = QgsVectorFileWriter.SaveVectorOptions()
    options.driverName = "GPKG"
    options.layerName = "buildings"
    error = QgsVectorFileWriter.writeAsVectorFormatV3(layer, copy, context.transformContext(), options)
    if error[0] != WRITER_NO_ERROR:
        raise QgsProcessingException(f"{what} '{layer.name()}' could not be copied to {copy}: {error[1]}")
    return copy


class _MlsbrnAlgorithm(QgsProcessingAlgorithm):
    """Shared parts: group, help, the dependency check."""

    def group(self) -> str:
        return _tr("3D buildings")

    def groupId(self) -> str:
        return "buildings3d"

    def tr(self, text: str) -> str:
        return _tr(text)

    def canExecute(self) -> Tuple[bool, str]:
        missing = deps.check(import_modules=True)
        if missing:
            return False, deps.message(missing)
        return True, ""

    def _require_dependencies(self) -> None:
        ok, why = self.canExecute()
        if not ok:
            raise QgsProcessingException(why)


class ReconstructAlgorithm(_MlsbrnAlgorithm):
    """Reconstruct 3D buildings (footprint polygons + heights) from one off-nadir image."""

    INPUT = "INPUT"
    MODEL = "MODEL"
    SCORE_THRESHOLD = "SCORE_THRESHOLD"
    REGULARISE = "REGULARISE"
    TOLERANCE = "TOLERANCE"
    MIN_AREA = "MIN_AREA"
    FOOTPRINT_SOURCE = "FOOTPRINT_SOURCE"
    ANGLE_MODE = "ANGLE_MODE"
    TTA = "TTA"
    OFF_NADIR = "OFF_NADIR"
    SENSOR_AZIMUTH = "SENSOR_AZIMUTH"
    DEM = "DEM"
    OUTPUT = "OUTPUT"
    CITYJSON = "CITYJSON"
    N_BUILDINGS = "N_BUILDINGS"

    def name(self) -> str:
        return "reconstruct"

    def displayName(self) -> str:
        return _tr("Reconstruct 3D buildings")

    def shortHelpString(self) -> str:
        return _tr(
            "Detects buildings in one georeferenced off-nadir image (GeoTIFF) and estimates for each its "
            "footprint polygon, roof polygon, roof-to-footprint offset (pixels) and height (metres). "
            "Writes a GeoPackage (layers 'buildings' and 'roofs', in the image's CRS) and optionally a "
            "CityJSON 2.0 file with LoD1.2 solids.\n\n"
            "Model: an ONNX file following the mlsbrn-geo contract; empty = the embedded default model.\n"
            "Score threshold: empty = the model's own threshold.\n"
            "Regularisation tolerance and minimum area are in metres / square metres.\n"
            "Test-time augmentation: the model runs on mirrored/turned copies of each tile and their "
            "answers are averaged (steadier, that many times slower).\n"
            "Angle mode: where the off-nadir angle and the offset direction come from. Off-nadir angle "
            "(degrees from vertical) and sensor azimuth (degrees clockwise from north) override the "
            "image metadata.\n"
            "DEM: an optional terrain model; heights are then reported above it."
        )

    def createInstance(self) -> ReconstructAlgorithm:
        return ReconstructAlgorithm()

    def initAlgorithm(self, config: Optional[Dict[str, Any]] = None) -> None:
        self.addParameter(QgsProcessingParameterRasterLayer(self.INPUT, _tr("Image (GeoTIFF, RGB)")))
        self.addParameter(
            QgsProcessingParameterFile(
                self.MODEL,
                _tr("Model (ONNX; empty = embedded default model)"),
                extension="onnx",
                optional=True,
            )
        )
        self.addParameter(
            QgsProcessingParameterNumber(
                self.SCORE_THRESHOLD,
                _tr("Score threshold (empty = the model's)"),
                type=NUMBER_DOUBLE,
                optional=True,
                minValue=0.0,
                maxValue=1.0,
            )
        )
        self.addParameter(
            QgsProcessingParameterEnum(
                self.REGULARISE,
                _tr("Footprint regularisation"),
                options=[label for label, _ in REGULARISE_OPTIONS],
                defaultValue=0,
            )
        )
        self.addParameter(
            QgsProcessingParameterNumber(
                self.TOLERANCE,
                _tr("Regularisation tolerance (m)"),
                type=NUMBER_DOUBLE,
                defaultValue=1.0,
                minValue=0.0,
            )
        )
        self.addParameter(
            QgsProcessingParameterNumber(
                self.MIN_AREA,
                _tr("Minimum footprint area (m²)"),
                type=NUMBER_DOUBLE,
                defaultValue=10.0,
                minValue=0.0,
            )
        )
        self.addParameter(
            QgsProcessingParameterEnum(
                self.FOOTPRINT_SOURCE,
                _tr("Footprint source"),
                options=[label for label, _ in FOOTPRINT_SOURCE_OPTIONS],
                defaultValue=0,
            )
        )
        self.addParameter(
            QgsProcessingParameterEnum(
                self.ANGLE_MODE,
                _tr("View angles"),
                options=[label for label, _ in ANGLE_MODE_OPTIONS],
                defaultValue=0,
            )
        )
        self.addParameter(
            QgsProcessingParameterEnum(
                self.TTA,
                _tr("Test-time augmentation"),
                options=[label for label, _ in TTA_OPTIONS],
                defaultValue=0,
            )
        )
        self.addParameter(
            QgsProcessingParameterNumber(
                self.OFF_NADIR,
                _tr("Off-nadir angle override (degrees from vertical)"),
                type=NUMBER_DOUBLE,
                optional=True,
                minValue=0.0,
                maxValue=89.0,
            )
        )
        self.addParameter(
            QgsProcessingParameterNumber(
                self.SENSOR_AZIMUTH,
                _tr("Sensor azimuth override (degrees clockwise from north)"),
                type=NUMBER_DOUBLE,
                optional=True,
                minValue=0.0,
                maxValue=360.0,
            )
        )
        self.addParameter(
            QgsProcessingParameterRasterLayer(self.DEM, _tr("Terrain model (DEM)"), optional=True)
        )
        output = QgsProcessingParameterVectorDestination(self.OUTPUT, _tr("Buildings"), type=VECTOR_POLYGON)
        output.setSupportsNonFileBasedOutput(False)
        self.addParameter(output)
        self.addParameter(
            QgsProcessingParameterFileDestination(
                self.CITYJSON,
                _tr("CityJSON (LoD1.2)"),
                fileFilter="CityJSON (*.city.json *.json)",
                optional=True,
                createByDefault=False,
            )
        )
        self.addOutput(QgsProcessingOutputNumber(self.N_BUILDINGS, _tr("Number of buildings")))

    # -- parameters -> core keyword arguments (runs in the main thread) ---------------------------------
    def prepareAlgorithm(
        self, parameters: Dict[str, Any], context: QgsProcessingContext, feedback: QgsProcessingFeedback
    ) -> bool:
        self._require_dependencies()
        image = _gdal_file(self.parameterAsRasterLayer(parameters, self.INPUT, context), "Image")
        model = self.parameterAsFile(parameters, self.MODEL, context) or None
        if model is not None and not os.path.isfile(model):
            raise QgsProcessingException(
                f"Model file {model} does not exist; choose an .onnx file or leave it empty"
            )
        dem_layer = self.parameterAsRasterLayer(parameters, self.DEM, context)
        output = self.parameterAsOutputLayer(parameters, self.OUTPUT, context)
        if not output.lower().endswith(".gpkg"):
            raise QgsProcessingException(f"Buildings output {output} must be a GeoPackage (.gpkg)")
        cityjson = self.parameterAsFileOutput(parameters, self.CITYJSON, context) or None
        self._run = {
            "image": image,
            "output": output,
            "cityjson": cityjson,
            "kwargs": {
                "model": model,
                "score_threshold": self._optional_number(parameters, self.SCORE_THRESHOLD, context),
                "regularise": REGULARISE_OPTIONS[self.parameterAsEnum(parameters, self.REGULARISE, context)][
                    1
                ],
                "tolerance_m": self.parameterAsDouble(parameters, self.TOLERANCE, context),
                "min_area_m2": self.parameterAsDouble(parameters, self.MIN_AREA, context),
                "footprint_source": FOOTPRINT_SOURCE_OPTIONS[
                    self.parameterAsEnum(parameters, self.FOOTPRINT_SOURCE, context)
                ][1],
                "angle_mode": ANGLE_MODE_OPTIONS[self.parameterAsEnum(parameters, self.ANGLE_MODE, context)][
                    1
                ],
                "tta": TTA_OPTIONS[self.parameterAsEnum(parameters, self.TTA, context)][1],
                "off_nadir_deg": self._optional_number(parameters, self.OFF_NADIR, context),
                "sensor_azimuth_deg": self._optional_number(parameters, self.SENSOR_AZIMUTH, context),
                "dem": _gdal_file(dem_layer, "DEM") if dem_layer is not None else None,
            },
        }
        return True

    def _optional_number(
        self, parameters: Dict[str, Any], name: str, context: QgsProcessingContext
    ) -> Optional[float]:
        value = parameters.get(name)
        if value is None or value == "":
            return None
        return self.parameterAsDouble(parameters, name, context)

    # -- the run (may be a background thread) ---------------------------------------------------------
    def processAlgorithm(
        self, parameters: Dict[str, Any], context: QgsProcessingContext, feedback: QgsProcessingFeedback
    ) -> Dict[str, Any]:
        from mlsbrn_geo.api import reconstruct
        from mlsbrn_geo.errors import Cancelled, MlsbrnError
        from mlsbrn_geo.progress import CancelToken

        run = self._run
        progress = _FeedbackProgress(feedback, share=90.0)
        cancel = CancelToken(is_cancelled=feedback.isCanceled)
        feedback.pushInfo(f"Reconstructing buildings in {run['image']}")
        try:
            result = reconstruct(run["image"], progress=progress, cancel=cancel, **run["kwargs"])
            cancel.check()  # nothing is written once the user cancelled
            buildings = result.buildings
            feedback.setProgressText(_tr(f"Writing {len(buildings)} buildings"))
            result.to_gpkg(run["output"], overwrite=True)
            if run["cityjson"]:
                result.to_cityjson(run["cityjson"], overwrite=True)
        except Cancelled as exc:
            raise QgsProcessingException(_tr(f"Cancelled: {exc}")) from None
        except MlsbrnError as exc:
            raise QgsProcessingException(str(exc)) from None
        feedback.setProgress(100.0)
        feedback.pushInfo(f"{len(buildings)} buildings written to {run['output']}")
        return {self.OUTPUT: run["output"], self.CITYJSON: run["cityjson"], self.N_BUILDINGS: len(buildings)}


class EvaluateAlgorithm(_MlsbrnAlgorithm):
    """Compare predicted building footprints with reference footprints (F1 at IoU 0.5, offset/height errors)."""

    PREDICTION = "PREDICTION"
    REFERENCE = "REFERENCE"
    IOU_THRESHOLD = "IOU_THRESHOLD"
    REPORT = "REPORT"
    METRICS = (
        ("F1", "F1 (strict one-to-one)", ("strict", "f1")),
        ("PRECISION", "Precision (strict)", ("strict", "precision")),
        ("RECALL", "Recall (strict)", ("strict", "recall")),
        ("F1_REFERENCE", "F1 (reference protocol)", ("reference", "f1")),
        ("OFFSET_EPE_PX", "Offset end-point error (px)", ("offset_epe_px",)),
        ("HEIGHT_MAE_M", "Height MAE (m)", ("height_mae_m",)),
        ("HEIGHT_RMSE_M", "Height RMSE (m)", ("height_rmse_m",)),
    )

    def name(self) -> str:
        return "evaluate"

    def displayName(self) -> str:
        return _tr("Evaluate buildings against reference footprints")

    def shortHelpString(self) -> str:
        return _tr(
            "Matches predicted footprints to reference footprints at an IoU threshold and reports F1, "
            "precision and recall (strict one-to-one greedy-by-score matching and the reference "
            "protocol), and, where both layers have them, offset end-point error (pixels) and height "
            "MAE/RMSE (metres). Both layers must be vector files (e.g. the GeoPackage written by "
            "'Reconstruct 3D buildings' and a reference GeoPackage)."
        )

    def createInstance(self) -> EvaluateAlgorithm:
        return EvaluateAlgorithm()

    def initAlgorithm(self, config: Optional[Dict[str, Any]] = None) -> None:
        self.addParameter(
            QgsProcessingParameterVectorLayer(self.PREDICTION, _tr("Predicted buildings"), [VECTOR_ANY])
        )
        self.addParameter(
            QgsProcessingParameterVectorLayer(self.REFERENCE, _tr("Reference footprints"), [VECTOR_ANY])
        )
        self.addParameter(
            QgsProcessingParameterNumber(
                self.IOU_THRESHOLD,
                _tr("IoU threshold"),
                type=NUMBER_DOUBLE,
                defaultValue=0.5,
                minValue=0.01,
                maxValue=1.0,
            )
        )
        self.addParameter(
            QgsProcessingParameterFileDestination(
                self.REPORT,
                _tr("Metrics (JSON)"),
                fileFilter="JSON (*.json)",
                optional=True,
                createByDefault=False,
            )
        )
        for key, label, _ in self.METRICS:
            self.addOutput(QgsProcessingOutputNumber(key, _tr(label)))

    def prepareAlgorithm(
        self, parameters: Dict[str, Any], context: QgsProcessingContext, feedback: QgsProcessingFeedback
    ) -> bool:
        self._require_dependencies()
        self._pred = _vector_file(
            self.parameterAsVectorLayer(parameters, self.PREDICTION, context), "Predicted layer", context
        )
        self._truth = _vector_file(
            self.parameterAsVectorLayer(parameters, self.REFERENCE, context), "Reference layer", context
        )
        self._iou = self.parameterAsDouble(parameters, self.IOU_THRESHOLD, context)
        self._report = self.parameterAsFileOutput(parameters, self.REPORT, context) or None
        return True

    def processAlgorithm(
        self, parameters: Dict[str, Any], context: QgsProcessingContext, feedback: QgsProcessingFeedback
    ) -> Dict[str, Any]:
        import json

        from mlsbrn_geo.errors import MlsbrnError
        from mlsbrn_geo.evaluate import evaluate_files
        from mlsbrn_geo.io_atomic import atomic_path

        try:
            summary = evaluate_files(self._pred, self._truth, iou_threshold=self._iou)
            if self._report:
                with atomic_path(self._report, overwrite=True) as tmp:
                    tmp.write_text(json.dumps(summary, indent=2, default=float), encoding="utf-8")
        except MlsbrnError as exc:
            raise QgsProcessingException(str(exc)) from None
        results: Dict[str, Any] = {self.REPORT: self._report}
        for key, label, path in self.METRICS:
            value: Any = summary
            for part in path:
                value = value.get(part) if isinstance(value, dict) else None
            results[key] = value
            if value is not None:
                feedback.pushInfo(f"{label}: {value:.4g}")
        return results


class _FeedbackProgress:
    """A core progress callback (done, total, message) that drives a QGIS feedback object (0..share %)."""

    def __init__(self, feedback: QgsProcessingFeedback, share: float = 100.0) -> None:
        self._feedback = feedback
        self._share = share
        self._message = ""

    def __call__(self, done: int, total: int, message: str = "") -> None:
        if total > 0:
            self._feedback.setProgress(self._share * min(done, total) / total)
        if message and message != self._message:
            self._message = message
            self._feedback.setProgressText(message)
