"""Checkpoint files (``last.pt``): a typed record, reading, writing, loading a model, fine-tuning init.

The file is a ``torch.save`` of a plain dict (format ``mlsbrn_train/1``, unchanged since the first run):
``model`` (the network's ``state_dict``; its key names are also the initializer names of an exported
ONNX), ``optimizer``, ``scheduler``, ``step``, ``rng`` (python, numpy, torch states), ``config`` (the
:class:`~mlsbrn_train.config.TrainConfig` as a dict) and ``format``. :class:`Checkpoint` is that dict as
a dataclass; :func:`read_checkpoint` accepts every file written so far.
"""

from __future__ import annotations

import random
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import torch

from mlsbrn_geo.errors import InputError
from mlsbrn_geo.io_atomic import atomic_path

from .config import InferenceValue, TrainConfig, apply_inference_options, config_from_dict
from .model import MLSBRN, build_model

FORMAT = "mlsbrn_train/1"
CKPT_NAME = "last.pt"

#: Old ``state_dict`` key prefixes -> today's, applied when a checkpoint is loaded (empty: no parameter
#: has been renamed; a rename must add its pair here, with a test that an old file still loads).
KEY_RENAMES: Tuple[Tuple[str, str], ...] = ()

PathLike = Union[str, Path]


@dataclass
class Checkpoint:
    """One checkpoint file.

    Attributes:
        model: the network's ``state_dict`` (parameter / buffer name -> tensor).
        config: the training config as written (a dict; :meth:`train_config` parses it).
        step: optimiser steps done.
        optimizer, scheduler: their ``state_dict`` (None in a weights-only record).
        rng: the python / numpy / torch RNG states at ``step`` (:func:`rng_state`).
        path: where it was read from (None for a record made in memory).
    """

    model: Dict[str, torch.Tensor]
    config: Dict[str, Any]
    step: int = 0
    optimizer: Optional[Dict[str, Any]] = None
    scheduler: Optional[Dict[str, Any]] = None
    rng: Optional[Dict[str, Any]] = None
    path: Optional[Path] = None

    def train_config(self) -> TrainConfig:
        """The config it was trained with (keys it predates get the values it was trained with)."""
        return config_from_dict(self.config, legacy=True)

    def to_file_dict(self) -> Dict[str, Any]:
        """The dict :func:`torch.save` writes (format ``mlsbrn_train/1``)."""
        return {
            "model": self.model,
            "optimizer": self.optimizer,
            "scheduler": self.scheduler,
            "step": int(self.step),
            "rng": self.rng,
            "config": self.config,
            "format": FORMAT,
        }


@dataclass
class LoadedModel:
    """A network built from a checkpoint, in eval mode, with its config and step."""

    model: MLSBRN
    config: TrainConfig
    step: int
    path: Optional[Path] = None


def rng_state() -> Dict[str, Any]:
    """The python, numpy (global) and torch RNG states."""
    numpy_state = np.random.get_state()  # noqa: NPY002 - global state for third-party code
    return {"python": random.getstate(), "numpy": numpy_state, "torch": torch.get_rng_state()}


def set_rng_state(st: Mapping[str, Any]) -> None:
    """Restore states returned by :func:`rng_state`."""
    random.setstate(st["python"])
    np.random.set_state(st["numpy"])  # noqa: NPY002
    torch.set_rng_state(st["torch"])


def save_checkpoint(path: PathLike, model, opt, sched, step: int, cfg: TrainConfig) -> None:
    """Write the training state at ``step`` to ``path`` (atomic: temporary file, then rename)."""
    ck = Checkpoint(
        model=model.state_dict(),
        config=cfg.to_dict(),
        step=int(step),
        optimizer=opt.state_dict(),
        scheduler=sched.state_dict(),
        rng=rng_state(),
    )
    with atomic_path(Path(path), overwrite=True) as tmp:
        torch.save(ck.to_file_dict(), tmp)


def _renamed(state: Mapping[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
    out = {}
    for k, v in state.items():
        for old, new in KEY_RENAMES:
            if k.startswith(old):
                k = new + k[len(old) :]
                break
        out[k] = v
    return out


def read_checkpoint(path: PathLike, device: str = "cpu", prefix: str = "", hint: str = "") -> Checkpoint:
    """The record of a checkpoint file; :class:`InputError` if it is missing or not an mlsbrn_train one.

    ``prefix`` starts the error messages (e.g. ``"init_from: "``), ``hint`` ends the not-found one.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{prefix}checkpoint {p} not found{hint}")
    try:
        st = torch.load(p, map_location=device, weights_only=False)
    except Exception as exc:  # pickle / zip errors of a foreign or truncated file
        raise InputError(f"{prefix}{p} is not an mlsbrn_train checkpoint ({str(exc)[:80]})") from None
    if not isinstance(st, dict) or st.get("format") != FORMAT:
        raise InputError(f"{prefix}{p} is not an mlsbrn_train checkpoint")
    return Checkpoint(
        model=_renamed(st["model"]),
        config=dict(st.get("config") or {}),
        step=int(st.get("step", 0)),
        optimizer=st.get("optimizer"),
        scheduler=st.get("scheduler"),
        rng=st.get("rng"),
        path=p,
    )


def model_gsd_m(cfg: TrainConfig) -> float:
    """The GSD (m/px) a config trains at: the generator's, or a COCO dataset's default."""
    return cfg.data.gsd_m if cfg.data.kind == "synthetic" else cfg.data.default_gsd_m


def load_model(
    path: PathLike, device: str = "cpu", inference: Optional[Mapping[str, InferenceValue]] = None
) -> LoadedModel:
    """The network of a checkpoint (eval mode, on ``device``) with its config and step; ``inference``
    overrides inference-only model keys (:data:`~mlsbrn_train.config.INFERENCE_KEYS`)."""
    ck = read_checkpoint(path, device)
    cfg = ck.train_config()
    if inference:
        apply_inference_options(cfg.model, inference)
    model = build_model(cfg.model, gsd_m=model_gsd_m(cfg), load_pretrained=False)
    model.load_state_dict(ck.model)
    return LoadedModel(model.eval().to(device), cfg, ck.step, ck.path)


def init_from_checkpoint(
    model: torch.nn.Module, path: PathLike, skip: Sequence[str] = (), alias: Sequence[str] = ()
) -> Dict[str, List[str]]:
    """Copy the weights of checkpoint ``path`` into ``model`` where names and shapes agree (fine-tuning).

    Parameters and buffers whose name starts with one of ``skip``, that the checkpoint lacks, or whose shape
    differs keep the model's own (fresh) values. ``alias``: ``"new.=old."`` pairs; a name the checkpoint
    lacks that starts with ``new.`` is read from ``old.`` + the rest (counted as ``aliased``). Returns the
    names ``loaded``, ``aliased``, ``skipped`` (by prefix), ``missing`` (not in the checkpoint),
    ``mismatched`` (shape) and ``unused`` (checkpoint only).
    """
    src = read_checkpoint(
        path, prefix="init_from: ", hint="; train it first or fix the path in the config"
    ).model
    own = model.state_dict()
    report: Dict[str, List[str]] = {
        "loaded": [],
        "aliased": [],
        "skipped": [],
        "missing": [],
        "mismatched": [],
    }
    pairs = [tuple(a.split("=", 1)) for a in alias]
    new = {}
    for name, value in own.items():
        old = next((o + name[len(n) :] for n, o in pairs if name.startswith(n) and name not in src), None)
        if any(name.startswith(pre) for pre in skip):
            report["skipped"].append(name)
        elif old is not None and old in src and tuple(src[old].shape) == tuple(value.shape):
            new[name] = src[old].to(value.device, value.dtype)
            report["aliased"].append(name)
        elif name not in src:
            report["missing"].append(name)
        elif tuple(src[name].shape) != tuple(value.shape):
            report["mismatched"].append(name)
        else:
            new[name] = src[name].to(value.device, value.dtype)
            report["loaded"].append(name)
    report["unused"] = [k for k in src if k not in own]
    model.load_state_dict({**own, **new})
    return report


__all__ = [
    "CKPT_NAME",
    "FORMAT",
    "KEY_RENAMES",
    "Checkpoint",
    "LoadedModel",
    "init_from_checkpoint",
    "load_model",
    "model_gsd_m",
    "read_checkpoint",
    "rng_state",
    "save_checkpoint",
    "set_rng_state",
]
