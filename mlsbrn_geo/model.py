"""The ONNX model: an onnxruntime session whose metadata is validated against the contract on load.

Anything with a ``metadata`` (:class:`~mlsbrn_geo.contract.ModelMetadata`) and a
``predict(image, job) -> TileDetections`` method can drive the pipeline: :class:`OnnxModel` here, and
test oracles that produce the same record from ground truth (so they exercise the same post-processing).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Protocol, Sequence, Union

import numpy as np

from .contract import INPUT_NAME, OUTPUT_NAMES, ModelContractError, ModelMetadata
from .errors import InputError

PathLike = Union[str, "os.PathLike[str]"]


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


class Predictor(Protocol):
    metadata: ModelMetadata

    def predict(self, image: np.ndarray, job: Any = None) -> TileDetections:
        """``image``: float32 ``[3, H, W]`` RGB 0..255 with H = W = tile_size."""


def available_providers() -> List[str]:
    import onnxruntime as ort

    return list(ort.get_available_providers())


def _pick_providers(providers: Optional[Sequence[str]]) -> List[str]:
    avail = available_providers()
    if providers is None:
        return ["CPUExecutionProvider"]
    wanted = []
    for p in providers:
        name = (
            p
            if p.endswith("ExecutionProvider")
            else {"cpu": "CPU", "cuda": "CUDA", "tensorrt": "Tensorrt"}.get(p.lower(), p)
            + "ExecutionProvider"
        )
        if name not in avail:
            raise InputError(
                f"execution provider {p!r} is not available here (available: {', '.join(avail)})"
            )
        wanted.append(name)
    if "CPUExecutionProvider" not in wanted:
        wanted.append("CPUExecutionProvider")
    return wanted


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
        if threads is not None:
            if int(threads) < 1:
                raise InputError(f"threads={threads}: give a positive number")
            opts.intra_op_num_threads = int(threads)
            opts.inter_op_num_threads = 1
        self.providers = _pick_providers(providers)
        try:
            self.session = ort.InferenceSession(str(self.path), sess_options=opts, providers=self.providers)
        except Exception as exc:  # onnxruntime raises its own Fail/InvalidProtobuf types
            msg = str(exc).splitlines()[0][:200]
            raise InputError(
                f"model {self.path} is not a valid ONNX file ({msg}); re-export it with `mlsbrn-train export`"
            ) from None
        props = self.session.get_modelmeta().custom_metadata_map
        try:
            self.metadata = ModelMetadata.from_props(props, source=f"model {self.path.name}")
        except ModelContractError as exc:
            raise InputError(str(exc)) from None
        self._check_graph()

    def _check_graph(self) -> None:
        ins = [i.name for i in self.session.get_inputs()]
        outs = [o.name for o in self.session.get_outputs()]
        if INPUT_NAME not in ins:
            raise InputError(f"model {self.path.name}: graph has no input '{INPUT_NAME}' (has {ins})")
        missing = [o for o in OUTPUT_NAMES if o not in outs]
        if missing:
            raise InputError(f"model {self.path.name}: graph lacks outputs {missing}; re-export it")

    def predict(self, image: np.ndarray, job: Any = None) -> TileDetections:
        x = np.ascontiguousarray(image, dtype=np.float32)[None]
        res = self.session.run(OUTPUT_NAMES, {INPUT_NAME: x})
        out: Dict[str, np.ndarray] = dict(zip(OUTPUT_NAMES, res))
        m = int(self.metadata.mask_size)

        def masks(a: np.ndarray) -> np.ndarray:
            a = np.asarray(a, dtype=np.float32)
            return (
                a.reshape(a.shape[0], a.shape[-2], a.shape[-1]) if a.size else np.zeros((0, m, m), np.float32)
            )

        sincos = np.asarray(out["offset_angle_sincos"], dtype=np.float64).reshape(-1)
        return TileDetections(
            boxes=np.asarray(out["boxes"], np.float32).reshape(-1, 4),
            scores=np.asarray(out["scores"], np.float32).reshape(-1),
            roof_masks=masks(out["roof_masks"]),
            footprint_masks=masks(out["footprint_masks"]),
            offsets=np.asarray(out["offsets"], np.float32).reshape(-1, 2),
            heights=np.asarray(out["heights"], np.float32).reshape(-1),
            off_nadir_tan=float(np.asarray(out["off_nadir_tan"]).reshape(-1)[0]),
            offset_angle_sincos=(float(sincos[0]), float(sincos[1])),
        )

    def info(self) -> Dict[str, Any]:
        from dataclasses import asdict

        d = asdict(self.metadata)
        d["path"] = str(self.path)
        d["providers"] = self.providers
        return d
