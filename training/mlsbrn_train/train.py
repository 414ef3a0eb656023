"""Training loop: one optimiser step per batch, gradient clipping, skipped non-finite steps, CSV +
TensorBoard logs, checkpoints. Setup (config -> model, optimiser, schedule, data source) is
:mod:`mlsbrn_train.run_setup`; checkpoint files are :mod:`mlsbrn_train.checkpoints`.

Resume restores model, optimiser, scheduler, RNG states (python, numpy, torch) and the data position
(the stream is a pure function of the global sample index, see :mod:`mlsbrn_train.data.stream`), so a
resumed run continues exactly as an uninterrupted one.
"""

from __future__ import annotations

import csv
import time
import warnings
from pathlib import Path
from typing import Dict, List, Optional

import torch
from torch.utils.data import DataLoader

from .checkpoints import save_checkpoint, set_rng_state
from .config import TrainConfig
from .data.stream import TrainStream
from .data.targets import collate
from .model import MLSBRN
from .run_setup import make_source, prepare_run

MAX_BAD_STEPS = 10  # consecutive non-finite steps before training stops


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
    run = prepare_run(cfg, out, device, resume)
    model, opt, sched, step = run.model, run.optimizer, run.scheduler, run.step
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
    if run.rng is not None:
        set_rng_state(run.rng)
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
                save_checkpoint(run.checkpoint, model, opt, sched, step, cfg)
    finally:
        monitor.remove()
        if bar is not None:
            bar.close()
        logger.close()
    return last
