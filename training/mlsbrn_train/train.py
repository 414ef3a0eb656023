"""Training loop: SGD with linear warm-up and step decay, gradient clipping, checkpoints, CSV + TensorBoard.

Resume restores model, optimiser, scheduler, RNG states (python, numpy, torch) and the data position
(the stream is a pure function of the global sample index, see :mod:`mlsbrn_train.data.stream`), so a
resumed run continues exactly as an uninterrupted one.
"""

from __future__ import annotations

import csv
import json
import random
import time
import warnings
from pathlib import Path
from typing import Callable, Dict, List, Mapping, Optional

import numpy as np
import torch
from torch.utils.data import DataLoader

from mlsbrn_geo.errors import InputError
from mlsbrn_geo.io_atomic import atomic_path

from .config import InferenceValue, TrainConfig, apply_inference_options, config_from_dict
from .data.stream import EpochPermutation, TrainStream
from .data.targets import collate
from .model import MLSBRN, build_model

CKPT_NAME = "last.pt"
MAX_BAD_STEPS = 10  # consecutive non-finite steps before training stops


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

    ds = CocoBuildings(d.annotations, d.images, d.default_gsd_m)
    index = list(range(len(ds)))
    if d.levels:
        index = [i for i in index if ds.level(i) in d.levels]
        if not index:
            raise InputError(f"data.levels {list(d.levels)}: {d.annotations} has no image of these levels")
    perm = EpochPermutation(len(index), cfg.seed)
    return lambda i: ds[index[perm(i)]]


def lr_lambda(cfg: TrainConfig) -> Callable[[int], float]:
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


def _rng_state() -> Dict:
    numpy_state = np.random.get_state()  # noqa: NPY002
    return {"python": random.getstate(), "numpy": numpy_state, "torch": torch.get_rng_state()}


def _set_rng_state(st: Dict) -> None:
    random.setstate(st["python"])
    np.random.set_state(st["numpy"])  # noqa: NPY002
    torch.set_rng_state(st["torch"])


def save_checkpoint(path: Path, model, opt, sched, step: int, cfg: TrainConfig) -> None:
    state = {
        "model": model.state_dict(),
        "optimizer": opt.state_dict(),
        "scheduler": sched.state_dict(),
        "step": step,
        "rng": _rng_state(),
        "config": cfg.to_dict(),
        "format": "mlsbrn_train/1",
    }
    with atomic_path(path, overwrite=True) as tmp:
        torch.save(state, tmp)


def read_checkpoint(path, device: str = "cpu", prefix: str = "", hint: str = "") -> Dict:
    """The state dict of a checkpoint written by :func:`train`; a clear error if it is missing or foreign.

    ``prefix`` starts the error messages (e.g. ``"init_from: "``), ``hint`` ends the not-found one.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{prefix}checkpoint {p} not found{hint}")
    st = torch.load(p, map_location=device, weights_only=False)
    if not isinstance(st, dict) or st.get("format") != "mlsbrn_train/1":
        raise InputError(f"{prefix}{p} is not an mlsbrn_train checkpoint")
    return st


def load_model(
    ckpt_path, device: str = "cpu", inference: Optional[Mapping[str, InferenceValue]] = None
) -> MLSBRN:
    """Model (eval mode) and its config from a checkpoint written by :func:`train`; ``inference`` overrides
    inference-only model keys (:data:`~mlsbrn_train.config.INFERENCE_KEYS`)."""
    st = read_checkpoint(ckpt_path, device)
    cfg = config_from_dict(st["config"], legacy=True)
    if inference:
        apply_inference_options(cfg.model, inference)
    model = build_model(
        cfg.model,
        gsd_m=cfg.data.gsd_m if cfg.data.kind == "synthetic" else cfg.data.default_gsd_m,
        load_pretrained=False,
    )
    model.load_state_dict(st["model"])
    model.cfg_full = cfg  # type: ignore[attr-defined]
    model.train_step = int(st["step"])  # type: ignore[attr-defined]
    return model.eval().to(device)


def init_from_checkpoint(model: torch.nn.Module, path, skip=(), alias=()) -> Dict[str, List[str]]:
    """Copy the weights of checkpoint ``path`` into ``model`` where names and shapes agree (fine-tuning).

    Parameters and buffers whose name starts with one of ``skip``, that the checkpoint lacks, or whose shape
    differs keep the model's own (fresh) values. ``alias``: ``"new.=old."`` pairs; a name the checkpoint
    lacks that starts with ``new.`` is read from ``old.`` + the rest (counted as ``aliased``). Returns the
    names ``loaded``, ``aliased``, ``skipped`` (by prefix), ``missing`` (not in the checkpoint),
    ``mismatched`` (shape) and ``unused`` (checkpoint only).
    """
    st = read_checkpoint(path, prefix="init_from: ", hint="; train it first or fix the path in the config")
    src = st["model"]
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


class ActivityMonitor:
    """Fraction of active (> 0) ReLU outputs of the RPN head and the box head, from forward hooks.

    Training from scratch with too high a learning rate can kill these heads (all ReLUs dead after one
    large update): every proposal then gets the same score and the run is lost although the losses look
    merely flat. ``collapsed`` says so, so that training warns early instead of after hours.
    """

    def __init__(self, model: MLSBRN) -> None:
        self._sum: Dict[str, float] = {}
        self._n: Dict[str, int] = {}
        self.active: Dict[str, float] = {}
        self._hooks = [
            model.rpn.head.conv.register_forward_hook(self._hook("rpn_active")),
            model.roi_heads.box_head.register_forward_hook(self._hook("box_active")),
        ]

    def _hook(self, name: str):
        def f(_module, _inp, out) -> None:
            if isinstance(out, (list, tuple)):
                out = torch.cat([o.detach().flatten() for o in out])
            self._sum[name] = self._sum.get(name, 0.0) + float((out.detach() > 0).float().mean())
            self._n[name] = self._n.get(name, 0) + 1

        return f

    def read(self) -> Dict[str, float]:
        """Mean active fractions since the last read (also kept in ``active``)."""
        self.active = {k: self._sum[k] / self._n[k] for k in self._sum}
        self._sum, self._n = {}, {}
        return dict(self.active)

    @property
    def collapsed(self) -> bool:
        return bool(self.active) and max(self.active.values()) < 0.01

    def remove(self) -> None:
        for h in self._hooks:
            h.remove()


class _Logger:
    def __init__(self, out: Path, tensorboard: bool) -> None:
        self.csv_path = out / "losses.csv"
        self.fields: Optional[List[str]] = None
        self.tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(out / "tb"))
            except Exception:  # pragma: no cover - tensorboard missing
                self.tb = None

    def log(self, step: int, row: Dict[str, float]) -> None:
        row = {"step": step, **row}
        if self.fields is None:
            self.fields = list(row)
            old: List[Dict[str, str]] = []
            if self.csv_path.exists():  # a resumed run: keep the earlier rows, under the current columns
                with open(self.csv_path, newline="") as f:
                    reader = csv.DictReader(f)
                    self.fields += [k for k in (reader.fieldnames or []) if k not in self.fields]
                    old = list(reader)
            with open(self.csv_path, "w", newline="") as f:
                w = csv.writer(f)
                w.writerow(self.fields)
                w.writerows([[r.get(k, "") for k in self.fields] for r in old])
        with open(self.csv_path, "a", newline="") as f:
            csv.writer(f).writerow([row.get(k, "") for k in self.fields])
        if self.tb is not None:
            for k, v in row.items():
                if k != "step":
                    self.tb.add_scalar(k, v, step)

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


def train(
    cfg: TrainConfig,
    out_dir,
    device: str = "cpu",
    resume: bool = False,
    progress: bool = True,
    source=None,
    max_steps: Optional[int] = None,
    tensorboard: bool = True,
) -> Dict[str, float]:
    """Train ``cfg`` into ``out_dir`` (``last.pt``, ``losses.csv``, ``tb/``, ``config.json``).

    ``source`` overrides the config's data (a callable ``i -> Sample``); ``max_steps`` stops early
    (the schedule still spans ``cfg.schedule.steps``). Returns the last logged loss row.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise InputError("--device cuda requested but CUDA is not available; use --device cpu")
    seed_everything(cfg.seed)
    gsd = cfg.data.gsd_m if cfg.data.kind == "synthetic" else cfg.data.default_gsd_m
    model = build_model(cfg.model, gsd_m=gsd).to(device)
    if cfg.train_only:
        n_on = freeze_except(model, cfg.train_only)
        print(
            f"train_only {list(cfg.train_only)}: {n_on} parameter tensors train, the rest is frozen",
            flush=True,
        )
    opt, sched = make_optimizer(model, cfg)
    step = 0
    ckpt = out / CKPT_NAME
    if resume:
        if not ckpt.is_file():
            raise InputError(f"--resume: no checkpoint {ckpt}; start without --resume")
        st = torch.load(ckpt, map_location=device, weights_only=False)
        model.load_state_dict(st["model"])
        opt.load_state_dict(st["optimizer"])
        sched.load_state_dict(st["scheduler"])
        step = int(st["step"])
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
    s = cfg.schedule
    end = s.steps if max_steps is None else min(s.steps, max_steps)
    stream = TrainStream(
        source if source is not None else make_source(cfg),
        cfg.data.augment,
        cfg.seed,
        s.batch_size,
        step * s.batch_size,
    )
    loader = DataLoader(
        stream,
        batch_size=s.batch_size,
        collate_fn=collate,
        num_workers=cfg.data.num_workers,
        persistent_workers=False,
    )
    if not resume and (out / "losses.csv").exists():
        (out / "losses.csv").unlink()  # a fresh run starts a fresh log
    logger = _Logger(out, tensorboard)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=end, initial=step, desc=cfg.name, unit="step")
    model.train()
    monitor = ActivityMonitor(model)
    warned_collapse = False
    last: Dict[str, float] = {}
    acc: Dict[str, float] = {}
    n_acc = 0
    t0 = time.perf_counter()
    bad_steps = 0
    gnorm = torch.tensor(0.0)
    it = iter(loader)  # draws DataLoader's base seed from the torch RNG: before restoring it
    if resume:
        _set_rng_state(st["rng"])
    try:
        while step < end:
            images, targets = next(it)
            images = images.to(device)
            targets = [{k: v.to(device) for k, v in t.items()} for t in targets]
            losses = model(images, targets, cfg.loss_terms)
            total = sum(losses.values())
            opt.zero_grad(set_to_none=True)
            if torch.isfinite(total):
                total.backward()
                gnorm = torch.nn.utils.clip_grad_norm_(model.parameters(), s.grad_clip)
            if not torch.isfinite(total) or not torch.isfinite(gnorm):
                # skip the update (the step still counts, so the data position stays a function of it)
                bad_steps += 1
                bad = [k for k, v in losses.items() if not torch.isfinite(v)]
                warnings.warn(
                    f"step {step}: non-finite loss/gradient ({bad or 'grad'}); update skipped", stacklevel=1
                )
                if bad_steps >= MAX_BAD_STEPS:
                    raise FloatingPointError(
                        f"{bad_steps} consecutive non-finite steps (last at {step}): lower schedule.lr or check the data"
                    )
                opt.zero_grad(set_to_none=True)
            else:
                bad_steps = 0
                opt.step()
                for k, v in losses.items():
                    acc[k] = acc.get(k, 0.0) + float(v.detach())
                acc["total"] = acc.get("total", 0.0) + float(total.detach())
                acc["grad_norm"] = acc.get("grad_norm", 0.0) + float(gnorm)
                n_acc += 1
            sched.step()
            step += 1
            if (step % cfg.log_every == 0 or step == end) and n_acc:
                last = {k: v / n_acc for k, v in acc.items()}
                last["lr"] = opt.param_groups[0]["lr"]
                last["sec_per_step"] = (time.perf_counter() - t0) / n_acc
                last.update(monitor.read())
                if monitor.collapsed and not warned_collapse:
                    warned_collapse = True
                    warnings.warn(
                        f"step {step}: the RPN and box heads have collapsed (under 1 % active units: "
                        f"{monitor.active}); every proposal now scores the same. Restart with a lower "
                        "schedule.lr or a longer warm-up",
                        stacklevel=1,
                    )
                logger.log(step, last)
                acc, n_acc, t0 = {}, 0, time.perf_counter()
                if bar is not None:
                    bar.set_postfix(loss=f"{last['total']:.3f}")
            if bar is not None:
                bar.update(1)
            if step % cfg.ckpt_every == 0 or step == end:
                save_checkpoint(ckpt, model, opt, sched, step, cfg)
    finally:
        monitor.remove()
        if bar is not None:
            bar.close()
        logger.close()
    return last
