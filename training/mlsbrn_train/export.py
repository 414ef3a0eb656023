"""Export a checkpoint to the mlsbrn ONNX contract (:mod:`mlsbrn_geo.contract`).

The whole inference graph (normalisation, backbone, RPN, NMS, RoI heads, decoding) is traced with the
legacy exporter (``dynamo=False``, opset 17) for one tile ``[1, 3, S, S]`` of 0..255 RGB values. Outputs:
boxes (building box), scores, roof / footprint masks (sigmoid, M x M in the box frame, not pasted),
offsets (px), heights (m), off_nadir_tan, offset_angle_sincos. The metadata (:class:`ModelMetadata`) goes
into ``metadata_props`` and is validated again after writing.
"""

from __future__ import annotations

import copy
import io
import json
import warnings
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np
import torch
from torch import Tensor, nn

from mlsbrn_geo.contract import (
    INPUT_NAME,
    METADATA_KEY,
    MIN_SCORE_NAME,
    OUTPUT_NAMES,
    ModelContractError,
    ModelMetadata,
    Normalisation,
)
from mlsbrn_geo.errors import InputError, OutputError
from mlsbrn_geo.io_atomic import atomic_path, check_writable

from . import __version__
from .config import InferenceValue, inference_values
from .model import MLSBRN
from .model.mlsbrn import count_parameters

OPSET = 17


class ContractWrapper(nn.Module):
    """``image [1, 3, H, W]``, ``min_score []`` -> the contract's outputs, in :data:`OUTPUT_NAMES` order."""

    def __init__(self, model: MLSBRN) -> None:
        super().__init__()
        self.model = model.eval()

    def forward(self, image: Tensor, min_score: Optional[Tensor] = None) -> Tuple[Tensor, ...]:
        r = self.model(image, min_score=min_score)[0]
        return tuple(r[name] for name in OUTPUT_NAMES)


def give_default(proto, name: str, value: float) -> None:
    """Make graph input ``name`` optional: an initializer of the same name is its default (ONNX IR >= 4;
    onnxruntime lists it in ``get_overridable_initializers``, not in ``get_inputs``)."""
    from onnx import numpy_helper

    if not any(i.name == name for i in proto.graph.input):
        raise ValueError(f"graph has no input {name!r}")
    if any(i.name == name for i in proto.graph.initializer):
        raise ValueError(f"input {name!r} already has a default")
    proto.graph.initializer.append(numpy_helper.from_array(np.asarray(value, dtype=np.float32), name))


def add_min_score_input(src, output, overwrite: bool = False, model_version: Optional[str] = None) -> float:
    """Give a graph exported before the contract's ``min_score`` input existed that input (atomic).

    Such a graph drops detections below the training score threshold in the RoI heads' one ``Greater``
    against a scalar constant (torchvision's ``score_thresh``, before NMS); that constant becomes the
    input, with its value as the default. Detections at or above any floor come out as before (NMS only
    lets a higher score suppress a lower one). ``model_version`` replaces the metadata's. Returns the
    default. :class:`InputError` for a graph that has the input or whose threshold cannot be found."""
    import onnx
    from onnx import numpy_helper

    proto = onnx.load(str(src))
    if any(i.name == MIN_SCORE_NAME for i in proto.graph.input):
        raise InputError(f"{src}: the graph already has the {MIN_SCORE_NAME!r} input")
    check_writable(output, overwrite)
    scalars = {i.name: numpy_helper.to_array(i) for i in proto.graph.initializer if not i.dims}
    for n in proto.graph.node:
        if n.op_type == "Constant" and n.attribute and n.attribute[0].name == "value":
            if not n.attribute[0].t.dims:
                scalars[n.output[0]] = numpy_helper.to_array(n.attribute[0].t)
    hits = [
        (n, j)
        for n in proto.graph.node
        if n.op_type == "Greater"
        for j, name in enumerate(n.input)
        if name in scalars and scalars[name].dtype == np.float32
    ]
    if len(hits) != 1:
        raise InputError(
            f"{src}: found {len(hits)} score-threshold comparisons (expected the RoI heads' one); "
            "re-export the checkpoint with `mlsbrn-train export` instead"
        )
    node, j = hits[0]
    default = float(scalars[node.input[j]])
    node.input[j] = MIN_SCORE_NAME
    proto.graph.input.append(onnx.helper.make_tensor_value_info(MIN_SCORE_NAME, onnx.TensorProto.FLOAT, []))
    give_default(proto, MIN_SCORE_NAME, default)
    if model_version is not None:
        for p in proto.metadata_props:
            if p.key == METADATA_KEY:
                d = json.loads(p.value)
                d["model_version"] = str(model_version)
                p.value = json.dumps(d, sort_keys=True)
    save_checked(proto, output, overwrite, source=str(src))
    return default


def save_checked(proto, output: str | Path, overwrite: bool, source: str) -> None:
    """Write ``proto`` to ``output`` (atomically) once its contract metadata parses and the ONNX checker
    passes; ``source`` names the file it came from in the error."""
    import onnx

    ModelMetadata.from_props({p.key: p.value for p in proto.metadata_props}, source=source)
    onnx.checker.check_model(proto)
    with atomic_path(output, overwrite=overwrite) as tmp:
        onnx.save(proto, str(tmp))


def metadata_for(
    model: MLSBRN,
    cfg,
    model_version: Optional[str] = None,
    step: int = 0,
    tile_size: Optional[int] = None,
    max_building_px: Optional[int] = None,
    footprint_source: str = "rofe",
    tta: int = 1,
    score_threshold: float = 0.5,
) -> ModelMetadata:
    """The contract metadata of ``model``; ``tile_size`` (input side, px) defaults to the training tile,
    ``max_building_px`` (largest building box + offset the core must keep whole, px) to half of it;
    ``footprint_source`` is the source, ``tta`` the number of test-time tile copies and
    ``score_threshold`` the detection threshold the core uses when the user names none."""
    m = cfg.model
    d = cfg.data
    tile = int(tile_size or d.tile_size)
    return ModelMetadata(
        model_name=cfg.name,
        model_version=model_version or f"{__version__}+step{step}",
        tile_size=tile,
        gsd_m=float(model.gsd_m),
        score_threshold=float(score_threshold),
        mask_threshold=0.5,
        mask_size=m.mask_size,
        max_building_px=int(max_building_px or tile // 2),
        footprint_source=footprint_source,
        tta=int(tta),
        modules=m.modules(),
        normalisation=Normalisation(
            mean=model.pixel_mean.flatten().tolist(), std=model.pixel_std.flatten().tolist(), in_graph=True
        ),
        training={
            "data": d.kind,
            "annotations": d.annotations,
            "styles": list(d.styles) if d.kind == "synthetic" else None,
            "steps": step,
            "batch_size": cfg.schedule.batch_size,
            "lr": cfg.schedule.lr,
            "seed": cfg.seed,
            "tile_size": d.tile_size,
        },
        architecture={
            "network": "MLS-BRN (torchvision detection parts)",
            "backbone": m.backbone,
            "norm": m.norm,
            "fpn_channels": m.fpn_channels,
            "parameters": count_parameters(model),
            "heads": {
                "mask_convs": m.mask_convs,
                "offset_convs": m.offset_convs,
                "rofe_convs": m.rofe_convs,
                "height_convs": m.height_convs,
                "offset_field": m.offset_field,
            },
            "inference": inference_values(m),
            "opset": OPSET,
        },
    )


def scale_limits_to_tile(model: MLSBRN, area_ratio: float) -> None:
    """Scale the per-image test limits (RPN pre/post-NMS proposals, detections) by the tile area ratio.

    The limits are set for the training tile; an inference tile with ``area_ratio`` times its area holds
    about that many times more buildings.
    """
    if area_ratio <= 1.0:
        return
    rpn = model.rpn
    for d in (rpn._pre_nms_top_n, rpn._post_nms_top_n):
        d["testing"] = int(round(d["testing"] * area_ratio))
    model.roi_heads.detections_per_img = int(round(model.roi_heads.detections_per_img * area_ratio))


def store_weights_fp16(proto, min_elements: int = 4096) -> int:
    """Store the large float32 initializers of ``proto`` as float16, each cast back to float32 in the graph.

    The graph still computes in float32 (onnxruntime folds the casts when the session is built), so only
    the file shrinks, to about half; the rounding of the weights is the whole accuracy cost. Returns the
    number of initializers converted.
    """
    from onnx import TensorProto, helper, numpy_helper

    casts = []
    for init in proto.graph.initializer:
        if init.data_type != TensorProto.FLOAT:
            continue
        arr = numpy_helper.to_array(init)
        if arr.size < min_elements:
            continue
        name = init.name
        init.CopyFrom(numpy_helper.from_array(arr.astype(np.float16), f"{name}__fp16"))
        casts.append(
            helper.make_node("Cast", [f"{name}__fp16"], [name], to=TensorProto.FLOAT, name=f"{name}__cast")
        )
    nodes = casts + list(proto.graph.node)
    del proto.graph.node[:]
    proto.graph.node.extend(nodes)
    return len(casts)


def store_conv_weights_int8(proto, min_elements: int = 4096) -> int:
    """Store the large float32 Conv kernels of ``proto`` as int8, per output channel (symmetric, scale =
    max |w| / 127), each turned back into float32 in the graph by a ``Cast`` and a ``Mul`` by its scales.

    Weight-only: activations and arithmetic stay float32, so only the file shrinks (a quarter of float32
    for those kernels); the rounding of the weights is the whole accuracy cost. Cast and Mul of constants
    are folded by onnxruntime when the session is built (a ``DequantizeLinear`` is not: it would run on
    every call). Returns the number of kernels converted; run :func:`store_weights_fp16` after it for the
    other weights.
    """
    from onnx import TensorProto, helper, numpy_helper

    kernels = {n.input[1] for n in proto.graph.node if n.op_type == "Conv" and len(n.input) > 1}
    nodes = []
    for init in proto.graph.initializer:
        if init.data_type != TensorProto.FLOAT or init.name not in kernels:
            continue
        arr = numpy_helper.to_array(init)
        if arr.ndim != 4 or arr.size < min_elements:
            continue
        name = init.name
        scale = np.abs(arr).reshape(arr.shape[0], -1).max(1) / 127.0
        scale = np.where(scale > 0, scale, 1.0).astype(np.float32).reshape(-1, 1, 1, 1)
        q = np.clip(np.round(arr / scale), -127, 127).astype(np.int8)
        init.CopyFrom(numpy_helper.from_array(q, f"{name}__int8"))
        proto.graph.initializer.append(numpy_helper.from_array(scale, f"{name}__scale"))
        nodes += [
            helper.make_node(
                "Cast", [f"{name}__int8"], [f"{name}__f32"], to=TensorProto.FLOAT, name=f"{name}__cast"
            ),
            helper.make_node("Mul", [f"{name}__f32", f"{name}__scale"], [name], name=f"{name}__dequantize"),
        ]
    n_kernels = len(nodes) // 2
    nodes += list(proto.graph.node)
    del proto.graph.node[:]
    proto.graph.node.extend(nodes)
    return n_kernels


def export_model(
    model: MLSBRN,
    cfg,
    output,
    overwrite: bool = False,
    model_version: Optional[str] = None,
    step: int = 0,
    fp16_weights: bool = False,
    tile_size: Optional[int] = None,
    max_building_px: Optional[int] = None,
    footprint_source: str = "rofe",
    int8_conv_weights: bool = False,
    tta: int = 1,
    score_threshold: float = 0.5,
    int8_activations: bool = False,
    calibration_tiles: int = 32,
    calibration: Optional[List[np.ndarray]] = None,
):
    """Trace ``model`` to ``output`` (atomic); return the embedded :class:`ModelMetadata`.

    ``fp16_weights`` stores the weights as float16 (see :func:`store_weights_fp16`), halving the file;
    ``int8_conv_weights`` stores the Conv kernels as int8 (:func:`store_conv_weights_int8`) and the other
    weights as float16, about a quarter of the float32 file.
    ``tile_size`` is the exported input side in pixels (default: the training tile). The network is fully
    convolutional, so a larger inference tile than the training tile is fine and means fewer overlapping
    tiles per scene; ``max_building_px`` sets the tile overlap the core uses (default: half the tile);
    ``footprint_source`` (``rofe`` or ``roof_offset``) is the source the core uses when the user names none,
    ``tta`` the number of test-time tile copies (:mod:`mlsbrn_geo.tta`; 1, 2, 4 or 8) and
    ``score_threshold`` the default detection threshold (0..1, measure it on a validation split).
    ``int8_activations`` quantises the Convs statically (weights and activations int8, QDQ; ranges from
    ``calibration_tiles`` generated tiles, or the given ``calibration`` inputs; :mod:`mlsbrn_train.quantize`): onnxruntime runs them as int8
    kernels, faster on CPU, at a measured accuracy cost; not combined with the weight-storage options.
    """
    import onnx

    if int8_activations and (int8_conv_weights or fp16_weights):
        raise InputError(
            "--int8-activations quantises the weights itself: drop --int8-conv-weights / --fp16-weights"
        )
    check_writable(output, overwrite)
    tile = int(tile_size or cfg.data.tile_size)
    if tile % 32:
        raise ValueError(f"tile_size {tile} must be a multiple of 32")
    if tile > cfg.data.tile_size:  # on a copy: the caller's model keeps its limits
        model = copy.deepcopy(model)
        scale_limits_to_tile(model, (tile / cfg.data.tile_size) ** 2)
    wrapper = ContractWrapper(model.cpu()).eval()
    dummy = torch.full((1, 3, tile, tile), 127.0)
    # a textured dummy so that the traced graph sees detections (shapes stay dynamic in K)
    dummy += 60 * torch.sin(torch.arange(tile, dtype=torch.float32) / 7.0)[None, None, :, None]
    # traced at a floor that keeps every detection of the dummy; the default is the training threshold
    floor = torch.tensor(0.0)
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with torch.no_grad():
            torch.onnx.export(
                wrapper,
                (dummy, floor),
                buf,
                input_names=[INPUT_NAME, MIN_SCORE_NAME],
                output_names=list(OUTPUT_NAMES),
                opset_version=OPSET,
                dynamo=False,
                dynamic_axes={n: {0: "K"} for n in OUTPUT_NAMES[:6]},
            )
    proto = onnx.load_from_string(buf.getvalue())
    give_default(proto, MIN_SCORE_NAME, float(model.roi_heads.score_thresh))
    meta = metadata_for(
        model, cfg, model_version, step, tile, max_building_px, footprint_source, tta, score_threshold
    )
    if int8_conv_weights:
        store_conv_weights_int8(proto)
        store_weights_fp16(proto)
        meta.architecture["weights_dtype"] = (
            "int8 conv kernels per channel, float16 others (computed in float32)"
        )
    elif fp16_weights:
        store_weights_fp16(proto)
        meta.architecture["weights_dtype"] = "float16 (computed in float32)"
    for k, v in meta.to_props().items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.checker.check_model(proto)
    if int8_activations:
        source = "tiles given"
        if calibration is None:
            from .quantize import calibration_tiles as generated

            calibration, source = (
                generated(tile, float(cfg.data.default_gsd_m), calibration_tiles),
                "generated tiles",
            )
        _save_quantized(proto, output, overwrite, calibration, source)
    else:
        with atomic_path(output, overwrite=overwrite) as tmp:
            onnx.save(proto, str(tmp))
    check = onnx.load(str(output), load_external_data=False)
    try:
        return ModelMetadata.from_props({p.key: p.value for p in check.metadata_props}, source=str(output))
    except ModelContractError as exc:  # pragma: no cover - would be a bug here
        raise OutputError(f"exported metadata does not validate: {exc}") from None


def _save_quantized(proto, output, overwrite: bool, tiles: List[np.ndarray], source: str) -> None:
    """The float graph ``proto`` statically quantised into ``output`` (:mod:`mlsbrn_train.quantize`)."""
    import tempfile

    import onnx

    from .quantize import quantize_model

    with tempfile.TemporaryDirectory() as tmp:
        float_path = Path(tmp) / "float.onnx"
        onnx.save(proto, str(float_path))
        quantize_model(float_path, output, tiles, overwrite=overwrite, source=source)


def export_onnx(
    checkpoint,
    output,
    overwrite: bool = False,
    model_version: Optional[str] = None,
    fp16_weights: bool = False,
    tile_size: Optional[int] = None,
    max_building_px: Optional[int] = None,
    inference: Optional[Dict[str, InferenceValue]] = None,
    footprint_source: str = "rofe",
    int8_conv_weights: bool = False,
    tta: int = 1,
    score_threshold: float = 0.5,
    int8_activations: bool = False,
    calibration_tiles: int = 32,
) -> ModelMetadata:
    """Export a training checkpoint (``last.pt``) to ``output`` (options as :func:`export_model`;
    ``inference`` overrides inference-only model keys, see :data:`~mlsbrn_train.config.INFERENCE_KEYS`)."""
    from .checkpoints import load_model

    loaded = load_model(checkpoint, "cpu", inference)
    return export_model(
        loaded.model,
        loaded.config,
        output,
        overwrite,
        model_version,
        step=loaded.step,
        fp16_weights=fp16_weights,
        tile_size=tile_size,
        max_building_px=max_building_px,
        footprint_source=footprint_source,
        int8_conv_weights=int8_conv_weights,
        tta=tta,
        score_threshold=score_threshold,
        int8_activations=int8_activations,
        calibration_tiles=calibration_tiles,
    )


__all__ = [
    "ContractWrapper",
    "export_model",
    "export_onnx",
    "metadata_for",
    "scale_limits_to_tile",
    "store_conv_weights_int8",
    "store_weights_fp16",
    "Path",
]
