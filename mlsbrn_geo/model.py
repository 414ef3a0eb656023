"""The ONNX model: an onnxruntime session whose metadata is validated against the contract on load.

Anything with a ``metadata`` (:class:`~mlsbrn_geo.contract.ModelMetadata`) and a
``predict(image, job) -> TileDetections`` method can drive the pipeline: :class:`OnnxModel` here, and
test oracles that produce the same record from ground truth (so they exercise the same post-processing).
"""

from __future__ import annotations

import copy
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Protocol, Sequence, Union

import numpy as np

from .contract import INPUT_NAME, MIN_SCORE_NAME, OUTPUT_NAMES, ModelContractError, ModelMetadata
from .errors import InputError
from .options import PROVIDER_NAMES

PathLike = Union[str, "os.PathLike[str]"]

#: onnxruntime graph optimisers left out. ``QDQPropagationTransformer`` moves a quantised graph's
#: Quantize / Dequantize pairs across MaxPool, which then runs on uint8 in a slow kernel (a ResNet stem's
#: pool took 18-20 ms of a 512 px tile on one thread, against 2.5 ms in float32); the outputs are the
#: same bit for bit (max is monotonic), measured in docs/model-card.md. Unknown names are ignored.
DISABLED_OPTIMIZERS = ["QDQPropagationTransformer"]


@dataclass
class TileDetections:
    """Instances predicted on one tile, in tile pixels at the model GSD (see :mod:`mlsbrn_geo.contract`).

    Attributes:
        boxes: ``[K, 4]`` building boxes x1, y1, x2, y2.
        scores: ``[K]``.
        roof_masks, footprint_masks: ``[K, M, M]`` probabilities in the building-box frame.
        offsets: ``[K, 2]`` roof - footprint (dx, dy), tile pixels.
        heights: ``[K]`` metres.
        off_nadir_tan: PBC image-level tan(off-nadir).
        offset_angle_sincos: PBC image-level (sin, cos) of the offset angle, tile axes.
    """

    boxes: np.ndarray
    scores: np.ndarray
    roof_masks: np.ndarray
    footprint_masks: np.ndarray
    offsets: np.ndarray
    heights: np.ndarray
    off_nadir_tan: float = float("nan")
    offset_angle_sincos: tuple = (float("nan"), float("nan"))

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    @classmethod
    def empty(cls, mask_size: int) -> TileDetections:
        z = np.zeros
        return cls(
            z((0, 4), np.float32),
            z(0, np.float32),
            z((0, mask_size, mask_size), np.float32),
            z((0, mask_size, mask_size), np.float32),
            z((0, 2), np.float32),
            z(0, np.float32),
        )

    def select(self, keep: np.ndarray) -> TileDetections:
        return TileDetections(
            self.boxes[keep],
            self.scores[keep],
            self.roof_masks[keep],
            self.footprint_masks[keep],
            self.offsets[keep],
            self.heights[keep],
            self.off_nadir_tan,
            self.offset_angle_sincos,
        )


class ModelOutputError(InputError):
    """A model's outputs break the contract (shapes, non-finite values): the model is at fault."""


def model_label(model: Any) -> str:
    """How errors name a predictor: its file name, else its metadata's name."""
    inner = getattr(model, "predictor", model)  # through a test-time augmentation wrapper
    path = getattr(inner, "path", None)
    if path is not None:
        return Path(str(path)).name
    meta = getattr(inner, "metadata", None)
    return str(getattr(meta, "model_name", type(inner).__name__))


def _bad_output(model: str, tile: Any, what: str) -> ModelOutputError:
    where = f" on tile {tile}" if tile is not None else ""
    return ModelOutputError(
        f"model {model} returned {what}{where}: the model, not the image, is at fault; re-export it with "
        "`mlsbrn-train export` or use another model"
    )


def check_detections(
    det: TileDetections, tile_size: int, model: str = "model", tile: Any = None
) -> TileDetections:
    """Check a tile's detections against the contract; boxes clipped to the tile, scores and masks to 0..1.

    Raises :class:`ModelOutputError` (naming ``model`` and ``tile``) for inconsistent shapes, non-finite
    per-building values or offsets longer than the tile. Non-finite image-level angles become NaN
    ("not predicted").
    """
    try:
        boxes = np.asarray(det.boxes, dtype=np.float32)
        scores = np.asarray(det.scores, dtype=np.float32)
        roofs = np.asarray(det.roof_masks, dtype=np.float32)
        feet = np.asarray(det.footprint_masks, dtype=np.float32)
        offsets = np.asarray(det.offsets, dtype=np.float32)
        heights = np.asarray(det.heights, dtype=np.float32)
        tan = float(np.asarray(det.off_nadir_tan, dtype=np.float64).reshape(-1)[0])
        sc = np.asarray(det.offset_angle_sincos, dtype=np.float64).reshape(-1)[:2]
    except (TypeError, ValueError, IndexError, OverflowError):
        raise _bad_output(model, tile, "outputs that are not arrays of numbers") from None
    if boxes.ndim != 2 or boxes.shape[1] != 4:
        raise _bad_output(model, tile, f"boxes of shape {boxes.shape} (expected [K, 4])")
    k = boxes.shape[0]
    for name, a, nd in (("scores", scores, 1), ("offsets", offsets, 2), ("heights", heights, 1)):
        if a.ndim != nd or a.shape[0] != k or (nd == 2 and a.shape[1] != 2):
            want = "[K, 2]" if nd == 2 else "[K]"
            raise _bad_output(model, tile, f"{name} of shape {a.shape} for {k} boxes (expected {want})")
    for name, a in (("roof_masks", roofs), ("footprint_masks", feet)):
        if a.ndim != 3 or a.shape[0] != k or (k and min(a.shape[1:]) < 1):
            raise _bad_output(model, tile, f"{name} of shape {a.shape} for {k} boxes (expected [K, M, M])")
    for name, a in (
        ("boxes", boxes),
        ("scores", scores),
        ("offsets", offsets),
        ("heights", heights),
        ("roof_masks", roofs),
        ("footprint_masks", feet),
    ):
        if not np.isfinite(a).all():
            raise _bad_output(model, tile, f"non-finite {name} (NaN or infinity)")
    if k and np.abs(offsets).max() > tile_size:
        raise _bad_output(
            model, tile, f"offsets of {np.abs(offsets).max():.3g} px, longer than the {tile_size} px tile"
        )
    ts = float(tile_size)
    return TileDetections(
        boxes=np.clip(boxes, 0.0, ts),
        scores=np.clip(scores, 0.0, 1.0),
        roof_masks=np.clip(roofs, 0.0, 1.0),
        footprint_masks=np.clip(feet, 0.0, 1.0),
        offsets=offsets,
        heights=heights,
        off_nadir_tan=tan if math.isfinite(tan) else float("nan"),
        offset_angle_sincos=(
            (float(sc[0]), float(sc[1])) if sc.size == 2 and np.isfinite(sc).all() else (math.nan, math.nan)
        ),
    )


class Predictor(Protocol):
    metadata: ModelMetadata

    def predict(self, image: np.ndarray, job: Any = None) -> TileDetections:
        """``image``: float32 ``[3, H, W]`` RGB 0..255 with H = W = tile_size."""


def detections_from_outputs(
    out: Dict[str, Any], mask_size: int, model: str = "model", tile: Any = None
) -> TileDetections:
    """The graph's outputs (:data:`~mlsbrn_geo.contract.OUTPUT_NAMES` -> arrays) as a
    :class:`TileDetections`; :class:`ModelOutputError` when their shapes cannot be read as the contract's."""
    try:
        a = {k: np.asarray(out[k], dtype=np.float32) for k in OUTPUT_NAMES}
    except (KeyError, TypeError, ValueError):
        raise _bad_output(model, tile, "outputs that are not arrays of numbers") from None
    boxes = a["boxes"]
    if boxes.ndim != 2 or boxes.shape[-1] != 4:
        raise _bad_output(model, tile, f"boxes of shape {boxes.shape} (expected [K, 4])")
    k = boxes.shape[0]

    def masks(name: str) -> np.ndarray:
        m = a[name]
        if m.size == 0 and k == 0:
            return np.zeros((0, mask_size, mask_size), np.float32)
        if m.ndim != 4 or m.shape[:2] != (k, 1):
            raise _bad_output(model, tile, f"{name} of shape {m.shape} for {k} boxes (expected [K, 1, M, M])")
        return m.reshape(k, m.shape[-2], m.shape[-1])

    for name in ("off_nadir_tan", "offset_angle_sincos"):
        if a[name].size < (1 if name == "off_nadir_tan" else 2):
            raise _bad_output(model, tile, f"{name} of shape {a[name].shape}")
    sincos = a["offset_angle_sincos"].astype(np.float64).reshape(-1)
    return TileDetections(
        boxes=boxes,
        scores=a["scores"].reshape(-1) if a["scores"].ndim <= 1 else a["scores"],
        roof_masks=masks("roof_masks"),
        footprint_masks=masks("footprint_masks"),
        offsets=a["offsets"],
        heights=a["heights"].reshape(-1) if a["heights"].ndim <= 1 else a["heights"],
        off_nadir_tan=float(a["off_nadir_tan"].reshape(-1)[0]),
        offset_angle_sincos=(float(sincos[0]), float(sincos[1])),
    )


def available_providers() -> List[str]:
    import onnxruntime as ort

    return list(ort.get_available_providers())


def _provider_name(p: str) -> str:
    """``cuda`` -> ``CUDAExecutionProvider``; full names pass through."""
    if p.endswith("ExecutionProvider"):
        return p
    return PROVIDER_NAMES.get(p.lower(), p) + "ExecutionProvider"


def _pick_providers(providers: Optional[Sequence[str]]) -> List[str]:
    """The onnxruntime providers to ask for, in order, CPU last; :class:`InputError` for one this
    onnxruntime lacks (CUDA: it is the ``onnxruntime`` package, not ``onnxruntime-gpu``)."""
    avail = available_providers()
    if providers is None:
        return ["CPUExecutionProvider"]
    wanted = []
    for p in providers:
        name = _provider_name(p)
        if name not in avail:
            hint = ""
            if name in ("CUDAExecutionProvider", "TensorrtExecutionProvider"):
                hint = (
                    "; GPU inference needs onnxruntime-gpu (pip uninstall onnxruntime && pip install "
                    "onnxruntime-gpu) with an NVIDIA driver and CUDA; leave --providers out to run on the CPU"
                )
            raise InputError(
                f"execution provider {p!r} is not available here (available: {', '.join(avail)}){hint}"
            )
        wanted.append(name)
    if "CPUExecutionProvider" not in wanted:
        wanted.append("CPUExecutionProvider")
    return wanted


def _check_started(asked: Optional[Sequence[str]], wanted: List[str], started: List[str]) -> None:
    """onnxruntime falls back to the CPU, with a warning only, when a GPU provider cannot start: a run
    that asked for one stops instead, naming it."""
    if asked is not None and started and started[0] != wanted[0]:
        raise InputError(
            f"onnxruntime could not start {wanted[0]} (it runs on {started[0]}): check the NVIDIA driver, "
            "CUDA and cuDNN versions onnxruntime-gpu needs, or leave --providers out to run on the CPU"
        )


class OnnxModel:
    """An mlsbrn ONNX model ready to run.

    Args:
        path: the ``.onnx`` file.
        providers: onnxruntime execution providers (``"cpu"``, ``"cuda"`` or full names); CPU by default.
        threads: intra-op threads (``None``: onnxruntime's default).
    """

    def __init__(
        self, path: PathLike, providers: Optional[Sequence[str]] = None, threads: Optional[int] = None
    ):
        import onnxruntime as ort

        self.path = Path(path)
        if not self.path.is_file():
            raise InputError(f"model {self.path}: no such file; pass --model PATH.onnx")
        opts = ort.SessionOptions()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        # errors only: onnxruntime warns about every input with a default (the contract's min_score),
        # and what can fail here is reported by this class with its fix
        opts.log_severity_level = 3
        if threads is not None:
            if int(threads) < 1:
                raise InputError(f"threads={threads}: give a positive number")
            opts.intra_op_num_threads = int(threads)
            opts.inter_op_num_threads = 1
        self.providers = _pick_providers(providers)
        try:
            self.session = ort.InferenceSession(
                str(self.path),
                sess_options=opts,
                providers=self.providers,
                disabled_optimizers=DISABLED_OPTIMIZERS,
            )
        except Exception as exc:  # onnxruntime raises its own Fail/InvalidProtobuf types
            msg = str(exc).splitlines()[0][:200]
            raise InputError(
                f"model {self.path} is not a valid ONNX file ({msg}); re-export it with `mlsbrn-train export`"
            ) from None
        _check_started(providers, self.providers, list(self.session.get_providers()))
        props = self.session.get_modelmeta().custom_metadata_map
        try:
            self.metadata = ModelMetadata.from_props(props, source=f"model {self.path.name}")
        except ModelContractError as exc:
            raise InputError(str(exc)) from None
        self._check_graph()
        #: the score floor fed to the graph's optional ``min_score`` input (None: the graph's default)
        self.min_score: Optional[float] = None
        self._has_min_score = any(
            i.name == MIN_SCORE_NAME for i in self.session.get_overridable_initializers()
        )

    def with_min_score(self, min_score: float) -> OnnxModel:
        """This model (sharing its session) with detections scoring below ``min_score`` (0..1) dropped
        inside the graph, before its building heads run: the same detections above it, faster. Graphs
        without the contract's ``min_score`` input return every detection, as before."""
        if not 0.0 <= float(min_score) <= 1.0:
            raise InputError(f"min_score={min_score}: give a score between 0 and 1")
        floored = copy.copy(self)
        floored.min_score = float(min_score)
        return floored

    def _check_graph(self) -> None:
        ins = [i.name for i in self.session.get_inputs()]
        outs = [o.name for o in self.session.get_outputs()]
        if INPUT_NAME not in ins:
            raise InputError(f"model {self.path.name}: graph has no input '{INPUT_NAME}' (has {ins})")
        missing = [o for o in OUTPUT_NAMES if o not in outs]
        if missing:
            raise InputError(f"model {self.path.name}: graph lacks outputs {missing}; re-export it")

    @property
    def provider(self) -> str:
        """The execution provider that runs the model (``CPUExecutionProvider``, ``CUDAExecutionProvider``)."""
        return str(self.session.get_providers()[0])

    def predict(self, image: np.ndarray, job: Any = None) -> TileDetections:
        feeds = {INPUT_NAME: np.ascontiguousarray(image, dtype=np.float32)[None]}
        if self._has_min_score and self.min_score is not None:
            feeds[MIN_SCORE_NAME] = np.asarray(self.min_score, dtype=np.float32)
        try:
            res = self.session.run(OUTPUT_NAMES, feeds)
        except Exception as exc:  # onnxruntime's own error types (a graph that fails at run time)
            raise _bad_output(
                self.path.name, getattr(job, "index", None), f"an error ({str(exc).splitlines()[0][:120]})"
            ) from None
        return detections_from_outputs(
            dict(zip(OUTPUT_NAMES, res)),
            int(self.metadata.mask_size),
            self.path.name,
            getattr(job, "index", None),
        )

    def info(self) -> Dict[str, Any]:
        from dataclasses import asdict

        d = asdict(self.metadata)
        d["path"] = str(self.path)
        d["providers"] = self.providers
        d["provider"] = self.provider
        return d
