"""Rebuild a training checkpoint from an exported ONNX model's initializers (``mlsbrn-train import-onnx``).

An exported graph keeps most weights under their ``state_dict`` names (prefix ``model.``, the export
wrapper), some stored compressed by :mod:`mlsbrn_train.export`: ``NAME__int8`` + ``NAME__scale`` (Conv
kernels, per output channel) and ``NAME__fp16``. GroupNorm is exported as InstanceNormalization followed
by ``Mul`` / ``Add`` with anonymous constants (``onnx::Mul_N``, shape ``[C, 1, 1]``): those are traced
back through the graph to the Conv that feeds the norm, and the norm is the module that follows that Conv
in the network (``conv1`` -> ``bn1``, ``downsample.0`` -> ``downsample.1``, ``body.0`` -> ``body.1``).

Parts the exported graph does not run (e.g. the RoI offset head when the offset field gives the offsets,
or unused FPN levels) are absent from the file and keep a fresh initialisation; the report lists them.
The int8 kernels are the rounded weights the product runs, so a rebuilt model reproduces the ONNX
model's outputs up to float rounding, not the original float32 checkpoint bit for bit.

The network's config is not in the ONNX metadata of models exported before this module existed; for the
shipped default it is its recipe's last stage (:data:`KNOWN_RECIPES`), with the inference switches of the
metadata applied. Any other model needs ``config=`` (the YAML it was trained with).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Tuple, Union

import numpy as np

from mlsbrn_geo.contract import MIN_SCORE_NAME
from mlsbrn_geo.errors import InputError

PathLike = Union[str, Path]

CONFIGS = Path(__file__).resolve().parent / "configs"
#: (model_name, model_version prefix) -> the config of the stage a shipped model was exported from.
KNOWN_RECIPES: Dict[Tuple[str, str], Path] = {
    ("mlsbrn-default", "0.4."): CONFIGS / "default_field.yaml",
    ("mlsbrn-default", "0.5."): CONFIGS / "sensor_terraced.yaml",
}
_PASS_THROUGH = {
    "Reshape",
    "InstanceNormalization",
    "Cast",
    "Identity",
    "Unsqueeze",
    "Squeeze",
    "QuantizeLinear",  # the activation pairs of a statically quantised graph (QDQ)
    "DequantizeLinear",
}
#: Suffixes onnxruntime's static quantiser gives a quantised initializer and the output of its dequantization.
_QDQ_SUFFIX, _QDQ_OUTPUT = "_quantized", "_DequantizeLinear_Output"


@dataclass
class ImportReport:
    """What :func:`state_dict_from_onnx` matched: parameter names by how they were found."""

    named: List[str] = field(default_factory=list)  # under their own name (float, fp16 or int8)
    norms: List[str] = field(default_factory=list)  # GroupNorm weights traced through the graph
    fresh: List[str] = field(default_factory=list)  # not in the graph: kept the fresh initialisation
    unused: List[str] = field(default_factory=list)  # graph constants no parameter took


def _load(path: PathLike):
    import onnx

    try:
        return onnx.load(str(path))
    except Exception as exc:  # DecodeError and friends
        raise InputError(
            f"{path} is not a valid ONNX file ({str(exc)[:100]}); pass an exported model"
        ) from None


def metadata_of(proto) -> Dict:
    from mlsbrn_geo.contract import METADATA_KEY

    props = {p.key: p.value for p in proto.metadata_props}
    try:
        return dict(json.loads(props[METADATA_KEY]))
    except (KeyError, json.JSONDecodeError):
        raise InputError(
            "the ONNX file has no mlsbrn metadata; it was not exported by mlsbrn-train"
        ) from None


def _named_arrays(proto) -> Dict[str, np.ndarray]:
    """Initializers under their original names, int8 / fp16 storage turned back into float32."""
    from onnx import numpy_helper

    raw = {i.name: numpy_helper.to_array(i) for i in proto.graph.initializer}
    out: Dict[str, np.ndarray] = {}
    for name, arr in raw.items():
        if name.endswith("__scale"):
            continue
        if name.endswith("__int8"):
            base = name[: -len("__int8")]
            out[base] = arr.astype(np.float32) * raw[base + "__scale"]
        elif name.endswith("__fp16"):
            out[name[: -len("__fp16")]] = arr.astype(np.float32)
        else:
            out[name] = arr.astype(np.float32) if arr.dtype == np.float16 else arr
    for n in proto.graph.node:
        # constants the exporter deduplicated: an Identity of another initializer
        if n.op_type == "Identity" and n.input[0] in out and n.output[0] not in out:
            out[n.output[0]] = out[n.input[0]]
        # static quantisation (QDQ): W = (q - zero_point) * scale, per channel along ``axis``
        elif n.op_type == "DequantizeLinear" and n.input[0].endswith(_QDQ_SUFFIX) and n.input[0] in raw:
            out[n.input[0][: -len(_QDQ_SUFFIX)]] = _dequantized(n, raw)
            out.pop(n.input[0], None)
    for n in proto.graph.node:  # scales and zero points are not parameters
        if n.op_type in ("QuantizeLinear", "DequantizeLinear"):
            for name in n.input[1:]:
                out.pop(name, None)
    return out


def _dequantized(node, raw: Dict[str, np.ndarray]) -> np.ndarray:
    q = raw[node.input[0]].astype(np.float32)
    scale = raw[node.input[1]].astype(np.float32)
    zero = raw[node.input[2]].astype(np.float32) if len(node.input) > 2 and node.input[2] else 0.0
    axis = next((a.i for a in node.attribute if a.name == "axis"), 1)
    if np.ndim(scale) == 1 and scale.size > 1:
        shape = [1] * q.ndim
        shape[axis] = -1
        scale = scale.reshape(shape)
        zero = np.reshape(zero, shape) if np.ndim(zero) else zero
    return (q - zero) * scale


def _weight_name(name: str) -> str:
    """The parameter name of a Conv weight input (a quantised graph feeds its dequantized copy)."""
    return name[: -len(_QDQ_OUTPUT)] if name.endswith(_QDQ_OUTPUT) else name


def _norm_constants(proto, arrays: Dict[str, np.ndarray]) -> Dict[str, Tuple[np.ndarray, np.ndarray]]:
    """``conv weight name -> (scale, shift)`` of the normalisation that follows that Conv in the graph."""
    producer = {o: n for n in proto.graph.node for o in n.output}
    consumers: Dict[str, List] = {}
    for n in proto.graph.node:
        for i in n.input:
            consumers.setdefault(i, []).append(n)
    found: Dict[str, Tuple[np.ndarray, np.ndarray]] = {}
    for node in proto.graph.node:
        if node.op_type != "Mul" or len(node.input) != 2:
            continue
        const = [i for i in node.input if i.startswith("onnx::") and i in arrays]
        data = [i for i in node.input if i not in const]
        if len(const) != 1 or len(data) != 1 or arrays[const[0]].ndim != 3:
            continue
        passed, src = _upstream(producer, data[0])
        if src is None or src.op_type != "Conv" or "InstanceNormalization" not in passed:
            continue
        adds = [c for c in consumers.get(node.output[0], []) if c.op_type == "Add"]
        shift = [i for a in adds for i in a.input if i.startswith("onnx::") and i in arrays]
        if len(shift) != 1:
            continue
        found[_weight_name(src.input[1])] = (arrays[const[0]].reshape(-1), arrays[shift[0]].reshape(-1))
    return found


def _upstream(producer, name: str):
    """Walk up from tensor ``name`` through shape and norm ops: (their op types, the first other node)."""
    passed = []
    node = producer.get(name)
    while node is not None and node.op_type in _PASS_THROUGH:
        passed.append(node.op_type)
        node = producer.get(node.input[0])
    return passed, node


def state_dict_from_onnx(proto, model) -> Tuple[Dict, ImportReport]:
    """A ``state_dict`` for ``model`` (a freshly built :class:`~mlsbrn_train.model.mlsbrn.MLSBRN`) from the
    exported graph ``proto``; parameters the graph lacks keep ``model``'s values (see :class:`ImportReport`).
    Raises :class:`InputError` when a weight in the graph has another shape than the model's."""
    import torch
    from torch import nn

    arrays = _named_arrays(proto)
    norms = _norm_constants(proto, arrays)
    own = model.state_dict()
    new: Dict[str, torch.Tensor] = {}
    report = ImportReport()
    taken = set()
    prev_conv: Optional[str] = None
    norm_of: Dict[str, str] = {}  # GroupNorm module -> the Conv before it (module order)
    for name, mod in model.named_modules():
        if isinstance(mod, nn.GroupNorm) and prev_conv is not None:
            norm_of[name] = prev_conv
        if isinstance(mod, (nn.Conv2d, nn.ConvTranspose2d, nn.Linear)):
            prev_conv = name
    for key, value in own.items():
        onnx_name = "model." + key
        if onnx_name in arrays:
            arr = arrays[onnx_name]
            if tuple(arr.shape) != tuple(value.shape):
                raise InputError(
                    f"{key}: the ONNX weight has shape {tuple(arr.shape)}, the network {tuple(value.shape)}; "
                    "the config does not describe this model (pass the YAML it was trained with)"
                )
            new[key] = torch.from_numpy(np.array(arr)).to(value.dtype)
            report.named.append(key)
            taken.add(onnx_name)
            continue
        module, _, leaf = key.rpartition(".")
        conv = norm_of.get(module)
        pair = norms.get(f"model.{conv}.weight") if conv else None
        if pair is not None and leaf in ("weight", "bias") and pair[0].size == value.numel():
            new[key] = torch.from_numpy(np.array(pair[0 if leaf == "weight" else 1])).to(value.dtype)
            report.norms.append(key)
            continue
        report.fresh.append(key)
    report.unused = [
        n
        for n in arrays
        if n not in taken
        and not n.startswith("onnx::")
        and n not in ("model.pixel_mean", "model.pixel_std", MIN_SCORE_NAME)  # the input's default
        and n.rstrip("0123456789") not in taken  # the quantiser's per-use copies of a shared bias
    ]
    return {**own, **new}, report


def recipe_config(meta: Dict, config: Optional[PathLike] = None):
    """The training config of an exported model: ``config`` if given, else its known recipe's."""
    from .config import INFERENCE_KEYS, load_config

    if config is None:
        name, version = str(meta.get("model_name", "")), str(meta.get("model_version", ""))
        hit = next((p for (n, v), p in KNOWN_RECIPES.items() if n == name and version.startswith(v)), None)
        if hit is None:
            raise InputError(
                f"the config of {name} {version} is unknown; pass the YAML it was trained with (--config)"
            )
        config = hit
    cfg = load_config(config)
    inference = dict((meta.get("architecture") or {}).get("inference") or {})
    for key, value in inference.items():
        if key in INFERENCE_KEYS:
            setattr(cfg.model, key, value)
    return cfg


def checkpoint_from_onnx(
    onnx_path: PathLike, out: PathLike, config: Optional[PathLike] = None, overwrite: bool = False
) -> ImportReport:
    """Write ``out``, an ``mlsbrn_train/1`` checkpoint (weights, config, step 0) rebuilt from ``onnx_path``,
    usable as ``init_from`` or ``mlsbrn-train finetune --from``. Returns what was matched."""
    import torch

    from mlsbrn_geo.io_atomic import atomic_path

    from .model.mlsbrn import build_model

    proto = _load(onnx_path)
    meta = metadata_of(proto)
    cfg = recipe_config(meta, config)
    torch.manual_seed(0)  # the parts the graph lacks start from the same fresh values every time
    model = build_model(cfg.model, gsd_m=float(meta.get("gsd_m", 0.5)), load_pretrained=False)
    state, report = state_dict_from_onnx(proto, model)
    if not report.named:
        raise InputError(f"{onnx_path}: no weight of the network was found in the graph; wrong --config?")
    cfg.init_from = None
    payload = {
        "model": state,
        "step": 0,
        "config": cfg.to_dict(),
        "format": "mlsbrn_train/1",
        "source_onnx": {
            "path": str(onnx_path),
            "model_name": meta.get("model_name"),
            "model_version": meta.get("model_version"),
            "fresh": report.fresh,
        },
    }
    with atomic_path(out, overwrite=overwrite) as tmp:
        torch.save(payload, tmp)
    return report


__all__ = ["ImportReport", "KNOWN_RECIPES", "checkpoint_from_onnx", "recipe_config", "state_dict_from_onnx"]
