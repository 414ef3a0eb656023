"""Training setup: a config -> seeded model, data source, optimiser and schedule, resumed or initialised.

:func:`prepare_run` does, in this order (the order fixes the random draws, so a seeded run repeats):
seed every RNG, build the model, freeze what ``train_only`` excludes, make the optimiser and the schedule,
then either restore ``OUT/last.pt`` (``resume``) or copy the weights of ``init_from``, and write
``OUT/config.json``. The loop itself is :func:`mlsbrn_train.train.train`.
"""

from __future__ import annotations

import json
import random
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, Optional

import numpy as np
import torch

from mlsbrn_geo.errors import InputError
from mlsbrn_geo.io_atomic import atomic_path

from .checkpoints import CKPT_NAME, init_from_checkpoint, model_gsd_m, read_checkpoint
from .config import TrainConfig
from .model import MLSBRN, build_model


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)  # noqa: NPY002 - global state for third-party code; ours uses Generators
    torch.manual_seed(seed)


def make_source(cfg: TrainConfig):
    """The sample source ``i -> Sample`` of the config's data section."""
    d = cfg.data
    if d.kind == "synthetic":
        from .data.synthetic import SyntheticSource

        return SyntheticSource(d.tile_size, cfg.seed, d.styles, d.gsd_m, d.off_nadir_deg, d.native_gsd_m)
    from .data.coco import CocoBuildings
    from .data.stream import EpochPermutation

    ds = CocoBuildings(d.annotations, d.images, d.default_gsd_m)
    index = list(range(len(ds)))
    if d.levels:
        index = [i for i in index if ds.level(i) in d.levels]
        if not index:
            raise InputError(f"data.levels {list(d.levels)}: {d.annotations} has no image of these levels")
    perm = EpochPermutation(len(index), cfg.seed)
    return lambda i: ds[index[perm(i)]]


def lr_lambda(cfg: TrainConfig) -> Callable[[int], float]:
    """Learning-rate factor at iteration ``it``: linear warm-up, then step decay at the milestones."""
    s = cfg.schedule
    milestones = [int(round(m * s.steps)) if m <= 1 else int(m) for m in s.milestones]

    def f(it: int) -> float:
        warm = 1.0
        if it < s.warmup_iters:
            a = it / max(1, s.warmup_iters)
            warm = s.warmup_factor * (1 - a) + a
        return warm * s.gamma ** sum(it >= m for m in milestones)

    return f


def freeze_except(model: torch.nn.Module, prefixes) -> int:
    """Freeze every parameter whose name starts with none of ``prefixes``; returns how many still train.

    Raises :class:`InputError` when no parameter matches (a misspelt prefix would train nothing)."""
    prefixes = tuple(prefixes)
    n_on = 0
    for name, p in model.named_parameters():
        on = name.startswith(prefixes)
        p.requires_grad_(on)
        n_on += int(on)
    if n_on == 0:
        top = sorted({n.split(".")[0] + "." for n, _ in model.named_parameters()})
        raise InputError(f"train_only {list(prefixes)} matches no parameter; the model's modules are {top}")
    return n_on


def make_optimizer(model: torch.nn.Module, cfg: TrainConfig):
    """SGD (or AdamW) over the trainable parameters, no weight decay on biases / norms, and its schedule."""
    s = cfg.schedule
    decay, no_decay = [], []
    for p in model.parameters():
        if not p.requires_grad:
            continue
        (no_decay if p.ndim <= 1 else decay).append(p)
    groups = [{"params": decay, "weight_decay": s.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    if s.optimizer == "sgd":
        opt: torch.optim.Optimizer = torch.optim.SGD(groups, lr=s.lr, momentum=s.momentum)
    elif s.optimizer == "adamw":
        opt = torch.optim.AdamW(groups, lr=s.lr)
    else:
        raise InputError(f"schedule.optimizer must be 'sgd' or 'adamw', got '{s.optimizer}'")
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda(cfg))
    return opt, sched


@dataclass
class TrainingRun:
    """What the loop starts from: the model (train mode not yet set), optimiser, schedule, the step to
    start at, and the RNG states to restore once the data loader exists (``None``: a fresh run)."""

    model: MLSBRN
    optimizer: torch.optim.Optimizer
    scheduler: Any
    step: int
    rng: Optional[Dict[str, Any]]
    checkpoint: Path


def prepare_run(cfg: TrainConfig, out: Path, device: str = "cpu", resume: bool = False) -> TrainingRun:
    """Seeded model, optimiser and schedule of ``cfg``; restored from ``out/last.pt`` when ``resume``,
    else initialised from ``cfg.init_from`` when set. Writes ``out/config.json``."""
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise InputError("--device cuda requested but CUDA is not available; use --device cpu")
    seed_everything(cfg.seed)
    model = build_model(cfg.model, gsd_m=model_gsd_m(cfg)).to(device)
    if cfg.train_only:
        n_on = freeze_except(model, cfg.train_only)
        print(
            f"train_only {list(cfg.train_only)}: {n_on} parameter tensors train, the rest is frozen",
            flush=True,
        )
    opt, sched = make_optimizer(model, cfg)
    step, rng = 0, None
    ckpt = out / CKPT_NAME
    if resume:
        if not ckpt.is_file():
            raise InputError(f"--resume: no checkpoint {ckpt}; start without --resume")
        st = read_checkpoint(ckpt, device, prefix="--resume: ")
        model.load_state_dict(st.model)
        opt.load_state_dict(st.optimizer)
        sched.load_state_dict(st.scheduler)
        step, rng = st.step, st.rng
    elif cfg.init_from:
        rep = init_from_checkpoint(model, cfg.init_from, cfg.init_skip, cfg.init_alias)
        print(
            f"init_from {cfg.init_from}: {len(rep['loaded'])} tensors loaded, {len(rep['aliased'])} by "
            f"init_alias, {len(rep['skipped'])} skipped "
            f"(prefixes {list(cfg.init_skip)}), {len(rep['missing']) + len(rep['mismatched'])} fresh "
            f"(missing or other shape), {len(rep['unused'])} unused",
            flush=True,
        )
    with atomic_path(out / "config.json", overwrite=True) as tmp:
        tmp.write_text(json.dumps(cfg.to_dict(), indent=2))
    return TrainingRun(model, opt, sched, step, rng, ckpt)


__all__ = [
    "TrainingRun",
    "freeze_except",
    "lr_lambda",
    "make_optimizer",
    "make_source",
    "prepare_run",
    "seed_everything",
]
