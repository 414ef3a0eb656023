"""Processing algorithms: thin wrappers that turn QGIS parameters into calls of the core (``mlsbrn_geo``).

Every option comes from the core's :data:`mlsbrn_geo.frontend.RECONSTRUCT_OPTIONS` (the quick dialog
is built from the same list). The core's compiled dependencies are imported only when an algorithm
runs, so the provider and its algorithms load and list even when they are missing; running then fails
with the message from :mod:`.deps` naming what is missing and the command that installs it.

Result layers are registered for loading in :meth:`processAlgorithm` (QGIS keeps only what the
algorithm's own context registers when it runs in a background thread), with post-processors that
style them: buildings by height with a 3D extrusion, roofs as outlines.
"""

from __future__ import annotations

import os
import uuid
from typing import Any, Dict, List, Optional, Tuple

from qgis.core import (
    Qgis,
    QgsApplication,
    QgsProcessingAlgorithm,
    QgsProcessingContext,
    QgsProcessingException,
    QgsProcessingFeedback,
    QgsProcessingLayerPostProcessorInterface,
    QgsProcessingOutputNumber,
    QgsProcessingParameterBoolean,
    QgsProcessingParameterEnum,
    QgsProcessingParameterField,
    QgsProcessingParameterFile,
    QgsProcessingParameterFileDestination,
    QgsProcessingParameterFolderDestination,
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
from .compat import FIELD_ANY, NUMBER_DOUBLE, NUMBER_INTEGER, VECTOR_ANY, VECTOR_POLYGON, WRITER_NO_ERROR

deps.use_bundled_core()
try:  # standard library only: importable wherever the core is, even without its compiled dependencies
    from mlsbrn_geo import frontend, prepare_frontend
except ImportError:  # no core at all: the algorithms list and say what to install (canExecute)
    frontend = prepare_frontend = None

#: post-processors handed to QGIS (it keeps raw pointers: the Python objects must stay alive)
_POST_PROCESSORS: List[Any] = []


def _tr(text: str) -> str:
    return text


def _in_qgis_process() -> bool:
    app = QgsApplication.instance()
    return app is not None and app.platform() == "qgis_process"


def _error(text: str) -> QgsProcessingException:
    """The exception that reports ``text``; in ``qgis_process``, said once.

    qgis_process (3.22) echoes every critical log message on stderr, and QGIS both logs a failed run's
    exception and logs what ``reportError`` prints, so each error came out three times. qgis_process runs
    one algorithm and exits: here, as the run fails, its echo of the log is detached, and the error is
    printed once (``ERROR:`` ...) by its feedback.
    """
    if _in_qgis_process():
        signal = QgsApplication.messageLog().messageReceived[str, str, Qgis.MessageLevel]
        try:
            signal.disconnect()
        except TypeError:  # nothing connected (any more)
            pass
    return QgsProcessingException(text)


def _gdal_file(layer: Optional[QgsRasterLayer], what: str) -> str:
    """The file behind a GDAL raster layer, or a clear error."""
    if layer is None:
        raise _error(f"{what}: no raster layer given")
    source = layer.source().split("|")[0]
    if layer.providerType() != "gdal" or not os.path.isfile(source):
        raise _error(
            f"{what} '{layer.name()}' is not a raster file on disk (provider {layer.providerType()}, "
            f"source {layer.source()!r}); save it as a GeoTIFF first (Export > Save As...)"
        )
    return source


def _vector_file(layer: Optional[QgsVectorLayer], what: str, context: QgsProcessingContext) -> str:
    """A vector file the core can read for ``layer``: the layer's own file when it is a plain file (or
    its ``buildings`` layer), else a copy of the layer's features in a temporary GeoPackage."""
    if layer is None:
        raise _error(f"{what}: no vector layer given")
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
        raise _error(f"{what} '{layer.name()}' could not be copied to {copy}: {error[1]}")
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
        state = deps.status()
        return state.ok, state.text

    def _require_dependencies(self) -> None:
        ok, why = self.canExecute()
        if not ok:
            raise _error(why)

    def _model_file(self, parameters: Dict[str, Any], context: QgsProcessingContext) -> Optional[str]:
        """The model file of parameter ``MODEL`` (None: empty, the embedded default), or a clear error."""
        model = self.parameterAsFile(parameters, self.MODEL, context) or None
        if model is not None and not os.path.isfile(model):
            raise _error(f"Model file {model} does not exist; choose an .onnx file or leave Model empty")
        return model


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
        for option in frontend.RECONSTRUCT_OPTIONS if frontend is not None else ():
            self.addParameter(_parameter(option))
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

    # -- layers -> files (the main thread: layers of the project are not thread-safe) -------------------
    def prepareAlgorithm(
        self, parameters: Dict[str, Any], context: QgsProcessingContext, feedback: QgsProcessingFeedback
    ) -> bool:
        self._require_dependencies()
        self._image = _gdal_file(self.parameterAsRasterLayer(parameters, self.INPUT, context), "Image")
        self._model = self._model_file(parameters, context)
        dem_layer = self.parameterAsRasterLayer(parameters, self.DEM, context)
        self._dem = _gdal_file(dem_layer, "DEM") if dem_layer is not None else None
        return True

    def _values(self, parameters: Dict[str, Any], context: QgsProcessingContext) -> Dict[str, Any]:
        """The front-end values of every option (enum indices, numbers, None = empty)."""
        values: Dict[str, Any] = {self.MODEL: self._model, self.DEM: self._dem}
        for option in frontend.RECONSTRUCT_OPTIONS:
            if option.kind == "enum":
                values[option.name] = self.parameterAsEnum(parameters, option.name, context)
            elif option.kind == "number":
                empty = parameters.get(option.name) in (None, "")
                values[option.name] = (
                    None
                    if empty and option.optional
                    else self.parameterAsDouble(parameters, option.name, context)
                )
        return values

    # -- the run (may be a background thread) ---------------------------------------------------------
    def processAlgorithm(
        self, parameters: Dict[str, Any], context: QgsProcessingContext, feedback: QgsProcessingFeedback
    ) -> Dict[str, Any]:
        from mlsbrn_geo.api import reconstruct
        from mlsbrn_geo.errors import Cancelled, MlsbrnError

        # here, not in prepareAlgorithm: a background run keeps only the layers its own context registers
        output = self.parameterAsOutputLayer(parameters, self.OUTPUT, context)
        if not output.lower().endswith(".gpkg"):
            raise _error(f"Buildings output {output} must be a GeoPackage (.gpkg)")
        cityjson = self.parameterAsFileOutput(parameters, self.CITYJSON, context) or None
        try:
            kwargs = frontend.reconstruct_kwargs(self._values(parameters, context))
        except ValueError as exc:
            raise _error(str(exc)) from None
        progress, cancel = _progress_and_cancel(feedback, share=90.0)
        feedback.pushInfo(f"Reconstructing buildings in {self._image}")
        try:
            result = reconstruct(self._image, progress=progress, cancel=cancel, **kwargs)
            cancel.check()  # nothing is written once the user cancelled
            buildings = result.buildings
            progress.say(_tr(f"Writing {len(buildings)} buildings"))
            result.to_gpkg(output, overwrite=True)
            if cityjson:
                result.to_cityjson(cityjson, overwrite=True)
        except Cancelled:
            # not an error: said once, at info level; QGIS reports the run as cancelled (not failed)
            feedback.pushInfo(frontend.cancelled_text(output))
            return {}
        except MlsbrnError as exc:
            raise _error(frontend.for_gui(str(exc))) from None
        feedback.setProgress(100.0)
        feedback.pushInfo(f"{len(buildings)} buildings written to {output}")
        _load_result_layers(context, output)
        return {self.OUTPUT: output, self.CITYJSON: cityjson, self.N_BUILDINGS: len(buildings)}


def _parameter(option: Any) -> Any:
    """The QGIS parameter for one of the core's :class:`~mlsbrn_geo.frontend.Option`."""
    if option.kind == "enum":
        return QgsProcessingParameterEnum(
            option.name, _tr(option.label), options=[_tr(label) for label, _ in option.choices],
            defaultValue=option.default,
        )  # fmt: skip
    if option.kind == "number":
        kwargs: Dict[str, Any] = {"type": NUMBER_INTEGER if option.integer else NUMBER_DOUBLE}
        kwargs["optional"] = option.optional
        if option.default is not None:
            kwargs["defaultValue"] = option.default
        if option.minimum is not None:
            kwargs["minValue"] = option.minimum
        if option.maximum is not None:
            kwargs["maxValue"] = option.maximum
        return QgsProcessingParameterNumber(option.name, _tr(option.label), **kwargs)
    if option.kind == "file":
        return QgsProcessingParameterFile(
            option.name, _tr(option.label), extension=option.extension, optional=option.optional
        )
    if option.kind == "raster":
        return QgsProcessingParameterRasterLayer(option.name, _tr(option.label), optional=option.optional)
    raise ValueError(f"option {option.name}: unknown kind {option.kind!r}")


class _StylePostProcessor(QgsProcessingLayerPostProcessorInterface):
    """Styles a result layer once QGIS has loaded it into the project (runs in the main thread)."""

    def __init__(self, role: str) -> None:
        super().__init__()
        self.role = role

    def postProcessLayer(self, layer: Any, context: QgsProcessingContext, feedback: Any) -> None:  # noqa: N802
        from .styling import style_result_layer

        style_result_layer(layer, self.role)


def _load_result_layers(context: QgsProcessingContext, output: str) -> None:
    """When QGIS is to open the output, open each layer of the GeoPackage instead, styled by its role."""
    if not context.willLoadLayerOnCompletion(output):
        return
    layers = dict(context.layersToLoadOnCompletion())
    details = layers.pop(output)
    first, default = frontend.RESULT_LAYERS[0]
    base = details.name or default
    for layer_name, display in frontend.RESULT_LAYERS:
        if layer_name == first:
            name = base
        else:  # "Roofs" next to "Buildings", "city (roofs)" next to a layer named after its file "city"
            name = display if base == default else f"{base} ({display.lower()})"
        entry = QgsProcessingContext.LayerDetails(name, details.project, details.outputName)
        post = _StylePostProcessor(layer_name)
        _POST_PROCESSORS.append(post)
        entry.setPostProcessor(post)
        layers[f"{output}|layername={layer_name}"] = entry
    context.setLayersToLoadOnCompletion(layers)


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
            raise _error(frontend.for_gui(str(exc))) from None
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
    """A core progress callback (done, total, message) that drives a QGIS feedback object (0..share %).

    The text is the core's readable progress (``tile 3 of 12: 1013 buildings so far``); in qgis_process,
    whose progress dots (``0...10...20``) end without a new line, it starts on a line of its own.
    """

    def __init__(self, feedback: QgsProcessingFeedback, share: float = 100.0) -> None:
        self._feedback = feedback
        self._share = share
        self._message = ""
        self._console = _in_qgis_process()
        self._dots = False  # progress drawn since the last text

    def __call__(self, done: int, total: int, message: str = "") -> None:
        if total > 0:
            value = self._share * min(done, total) / total
            self._dots = self._dots or value > 0
            self._feedback.setProgress(value)
        text = frontend.progress_text(done, total, message)
        if text and text != self._message:
            self.say(text)

    def say(self, text: str) -> None:
        """Show ``text`` as the progress text."""
        self._message = text
        self._feedback.setProgressText(f"\n{text}" if self._console and self._dots else text)
        self._dots = False


def _progress_and_cancel(feedback: QgsProcessingFeedback, share: float = 100.0) -> Tuple[Any, Any]:
    """The core's progress callback and cancel token for a run driven by ``feedback``."""
    from mlsbrn_geo.progress import CancelToken

    return _FeedbackProgress(feedback, share=share), CancelToken(is_cancelled=feedback.isCanceled)


class PrepareAlgorithm(_MlsbrnAlgorithm):
    """An image and its footprint layer -> a multi-level training dataset (``mlsbrn prepare``)."""

    INPUT = "INPUT"
    FOOTPRINTS = "FOOTPRINTS"
    HEIGHT_FIELD = "HEIGHT_FIELD"
    LEVELS_FIELD = "LEVELS_FIELD"
    STOREY_M = "STOREY_M"
    ROOFS = "ROOFS"
    VAL_FRACTION = "VAL_FRACTION"
    USE_VIEW = "USE_VIEW"
    OFFSETS_FROM_IMAGE = "OFFSETS_FROM_IMAGE"
    MODEL = "MODEL"
    OUTPUT = "OUTPUT"

    def name(self) -> str:
        return "prepare"

    def displayName(self) -> str:
        return _tr("Prepare training dataset")

    def shortHelpString(self) -> str:
        return _tr(
            "Cuts the image into model tiles (as reconstruction does) and writes its buildings as a "
            "training dataset for `mlsbrn-train finetune`: DATASET/images/*.tif, train.json, val.json "
            "(COCO, BONAI conventions) and dataset.json (what was done). Each building gets the "
            "supervision level its attributes support: footprint only, + height (a height field in "
            "metres, or a levels field times the storey height), + roof offset (from the roof layer, or "
            "from the height and the image's view angles).\n\n"
            "Fields hold numbers (text such as '3' counts; missing, other text or 0: no height).\n"
            "Validation fraction: the share of the tiles in a validation strip along the image's long "
            "axis (0 .. 0.5); training tiles overlapping it are left out.\n"
            "Find roof offsets in the image: for footprints without an offset, the roof is found in the "
            "image itself (the outline moved along the view onto the roof's edges; needs the image's "
            "view angles), which gives footprint-only layers full labels with estimated heights; "
            "footprints whose roof is not found are written as ignore regions.\n"
            "Model: the model whose tiling (tile size, GSD, overlap) is used; empty = the embedded "
            "default model.\n"
            "Dataset folder: a new or empty folder, or a dataset written earlier (it is replaced); "
            "nothing is written there unless the whole dataset is."
        )

    def createInstance(self) -> PrepareAlgorithm:
        return PrepareAlgorithm()

    def initAlgorithm(self, config: Optional[Dict[str, Any]] = None) -> None:
        core = prepare_frontend
        if core is None:  # no core: listed without parameters, refuses to run (canExecute)
            return

        def text(name: str) -> str:
            return _tr(core.LABELS[name])

        self.addParameter(QgsProcessingParameterRasterLayer(self.INPUT, text(self.INPUT)))
        self.addParameter(
            QgsProcessingParameterVectorLayer(self.FOOTPRINTS, text(self.FOOTPRINTS), [VECTOR_POLYGON])
        )
        for name in (self.HEIGHT_FIELD, self.LEVELS_FIELD):  # any type: text fields such as OSM's levels
            self.addParameter(
                QgsProcessingParameterField(
                    name, text(name), parentLayerParameterName=self.FOOTPRINTS, type=FIELD_ANY, optional=True
                )
            )
        self.addParameter(
            QgsProcessingParameterNumber(
                self.STOREY_M, text(self.STOREY_M), type=NUMBER_DOUBLE, defaultValue=core.STOREY_M_DEFAULT,
                minValue=0.1, maxValue=core.STOREY_M_MAX,
            )
        )  # fmt: skip
        self.addParameter(
            QgsProcessingParameterVectorLayer(self.ROOFS, text(self.ROOFS), [VECTOR_POLYGON], optional=True)
        )
        self.addParameter(
            QgsProcessingParameterNumber(
                self.VAL_FRACTION, text(self.VAL_FRACTION), type=NUMBER_DOUBLE,
                defaultValue=core.VAL_FRACTION_DEFAULT, minValue=0.0, maxValue=core.VAL_FRACTION_MAX,
            )
        )  # fmt: skip
        self.addParameter(
            QgsProcessingParameterBoolean(self.USE_VIEW, text(self.USE_VIEW), defaultValue=True)
        )
        self.addParameter(
            QgsProcessingParameterBoolean(
                self.OFFSETS_FROM_IMAGE, text(self.OFFSETS_FROM_IMAGE), defaultValue=False
            )
        )
        self.addParameter(
            QgsProcessingParameterFile(self.MODEL, text(self.MODEL), extension="onnx", optional=True)
        )
        self.addParameter(QgsProcessingParameterFolderDestination(self.OUTPUT, text(self.OUTPUT)))

    # -- layers -> files (the main thread: layers of the project are not thread-safe) -------------------
    def prepareAlgorithm(
        self, parameters: Dict[str, Any], context: QgsProcessingContext, feedback: QgsProcessingFeedback
    ) -> bool:
        self._require_dependencies()
        image = _gdal_file(self.parameterAsRasterLayer(parameters, self.INPUT, context), "Image")
        footprints = _vector_file(
            self.parameterAsVectorLayer(parameters, self.FOOTPRINTS, context), "Footprint layer", context
        )
        roofs_layer = self.parameterAsVectorLayer(parameters, self.ROOFS, context)
        values: Dict[str, Any] = {
            self.INPUT: image,
            self.FOOTPRINTS: footprints,
            self.ROOFS: _vector_file(roofs_layer, "Roof layer", context) if roofs_layer is not None else None,
            self.STOREY_M: self.parameterAsDouble(parameters, self.STOREY_M, context),
            self.VAL_FRACTION: self.parameterAsDouble(parameters, self.VAL_FRACTION, context),
            self.USE_VIEW: self.parameterAsBoolean(parameters, self.USE_VIEW, context),
            self.OFFSETS_FROM_IMAGE: self.parameterAsBoolean(parameters, self.OFFSETS_FROM_IMAGE, context),
            self.MODEL: self._model_file(parameters, context),
        }
        for name in (self.HEIGHT_FIELD, self.LEVELS_FIELD):
            fields = self.parameterAsFields(parameters, name, context)
            values[name] = fields[0] if fields else None
        self._values = values
        return True

    # -- the run (may be a background thread) ---------------------------------------------------------
    def processAlgorithm(
        self, parameters: Dict[str, Any], context: QgsProcessingContext, feedback: QgsProcessingFeedback
    ) -> Dict[str, Any]:
        from mlsbrn_geo.errors import Cancelled, MlsbrnError
        from mlsbrn_geo.prepare import prepare_dataset

        output = self.parameterAsFileOutput(parameters, self.OUTPUT, context)
        kwargs = prepare_frontend.prepare_kwargs({**self._values, self.OUTPUT: output})
        progress, cancel = _progress_and_cancel(feedback)
        feedback.pushInfo(f"Preparing a training dataset from {kwargs['image']} and {kwargs['footprints']}")
        try:
            report = prepare_dataset(progress=progress, cancel=cancel, **kwargs)
        except Cancelled:
            feedback.pushInfo(prepare_frontend.cancelled_text(output))
            return {}
        except MlsbrnError as exc:
            raise _error(prepare_frontend.for_gui(str(exc))) from None
        feedback.setProgress(100.0)
        feedback.pushInfo(prepare_frontend.summary_text(report))
        return {self.OUTPUT: output}
