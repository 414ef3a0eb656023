"""Multi-level supervision claims of MLS-BRN (issue 7) on the synthetic benchmark, same budget per arm.

One generated dataset (``mlsbrn synth``, seed 2000), one level split (seed 0), one held-out test set
(seed 3000, never a training seed); every arm trains with the same config, schedule (``--steps`` at
batch 2), data budget and seeds, then is evaluated on the same test images. Arms:

==================  ===========================================================  =====  ====  ======
arm                 data                                                          PBC    ROFE  height
==================  ===========================================================  =====  ====  ======
``loft_oh30``       only the 30 % X^OH images of the 30/70 split                  off    off   off
``loft_oh100``      all images, X^OH                                              off    off   off
``mlsbrn_30_70``    30 % X^OH + 70 % X^H                                          on     on    on
``mlsbrn_30_30``    30 % X^OH + 30 % X^H (the X^OH and X^H images of 30/30/40)    on     on    on
``mlsbrn_30_30_40`` 30 % X^OH + 30 % X^H + 40 % X^N                               on     on    on
``pbc_30_70``       30/70                                                         on     off   on
``rofe_30_70``      30/70                                                         off    on    on
==================  ===========================================================  =====  ====  ======

The X^OH images are the same in every split (same permutation, same count). Claims (paper values):

1. ``mlsbrn_30_70`` > ``loft_oh30`` (+4.14 F1, BONAI).
2. ``mlsbrn_30_70`` close to (not worse than 2 F1 points below) ``loft_oh100`` (65.49 vs 64.31).
3. ``mlsbrn_30_30_40`` > ``mlsbrn_30_30`` (+0.44 F1, OmniCity): the paper's data ablation adds X^N to
   30 % X^OH + 30 % X^H, not to 30/70.
4. Module ablation (table 5). The paper's baseline row is LOFT-FOA trained on BN_30 (``loft_oh30``);
   +PBC / +ROFE / +both train on 30/70; +both is ``mlsbrn_30_70``. Choice: the height head stays on in
   every 30/70 row (X^H images are defined by their heights, and the paper's +PBC+ROFE 65.40 is its full
   MLS-BRN 30/70 result, 65.49, nearly), so the 30/70 rows differ only in the named modules.
   Caveat: without PBC (``rofe_30_70``) the X^H pseudo boxes come from the image angles stated in the
   synthetic records, which the split keeps: an oracle the paper's +ROFE row did not have.

A verdict compares the per-seed paired difference of strict F1 (:func:`verdict`). Each arm/seed runs as
its own process with one torch thread (``--parallel`` at a time) and writes ``OUT/arms/ARM/sSEED/
metrics.json``; a rerun skips finished ones and, with ``--resume``, continues half-trained ones from
their ``last.pt``. The markdown doc is written atomically.

Time estimate for the defaults (7 arms x 2 seeds = 14 runs of 600 steps, resnet18 + FPN 64, 256 px,
batch 2, ``--parallel 2``) on this project's 2-core machine with nothing else running: about 1.4 s/step
per process (1.3 s/step for one thread on an idle core, docs/training.md, plus some contention between
the two processes), so 14 x 600 x 1.4 s / 2 = 1.6 h of training, plus data (1060 tiles, about 0.07 s of CPU each)
and evaluation (14 x 60 images, about 5 min): about 1.9 h. Measured basis: 20 steps of two arms side by
side took 2.7-2.9 s/step each while the 2-thread default training held both cores (load 4) at higher
priority; that machine state would double the estimate.

    python benchmarks/multilevel.py                      # the full experiment -> docs/multilevel.md
    python benchmarks/multilevel.py --budget epochs --doc docs/multilevel-epochs.md  # equal epochs per arm
    python benchmarks/multilevel.py --arms loft_oh30 mlsbrn_30_70 --seeds 0 --steps 100 --doc /tmp/x.md
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shlex
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

REPO = Path(__file__).resolve().parents[1]
TRAIN_SEED = 2000  # `mlsbrn synth` seed of the training tiles
TEST_SEED = 3000  # of the held-out test tiles (tile seeds derive from (seed, index): disjoint sets)
SPLIT_SEED = 0


@dataclass(frozen=True)
class Arm:
    """One experimental arm: which split it trains on and which modules are on."""

    name: str
    split: str  # "oh30" | "oh100" | "30_70" | "30_30" | "30_30_40"
    pbc: bool
    rofe: bool
    height: bool
    label: str


ARMS: Dict[str, Arm] = {
    a.name: a
    for a in (
        Arm("loft_oh30", "oh30", False, False, False, "LOFT-FOA, 30 % X^OH only"),
        Arm("loft_oh100", "oh100", False, False, False, "LOFT-FOA, 100 % X^OH"),
        Arm("mlsbrn_30_70", "30_70", True, True, True, "MLS-BRN, 30/70 (OH/H)"),
        Arm("mlsbrn_30_30", "30_30", True, True, True, "MLS-BRN, 30/30 (OH/H, 60 % of images)"),
        Arm("mlsbrn_30_30_40", "30_30_40", True, True, True, "MLS-BRN, 30/30/40 (OH/H/N)"),
        Arm("pbc_30_70", "30_70", True, False, True, "+PBC on 30/70 (ROFE off)"),
        Arm("rofe_30_70", "30_70", False, True, True, "+ROFE on 30/70 (PBC off)"),
    )
}


@dataclass(frozen=True)
class Claim:
    """``a - b`` of strict F1; ``kind`` "greater" (a beats b) or "close" (a at most ``margin`` below b)."""

    key: str
    text: str
    a: str
    b: str
    kind: str
    paper: str
    margin: float = 0.0


CLAIMS: Tuple[Claim, ...] = (
    Claim("1", "MLS-BRN 30/70 beats LOFT-FOA on 30 % X^OH", "mlsbrn_30_70", "loft_oh30", "greater", "+4.14"),
    Claim(
        "2",
        "MLS-BRN 30/70 comes close to LOFT-FOA on 100 % X^OH (at most 2 points below)",
        "mlsbrn_30_70",
        "loft_oh100",
        "close",
        "+1.18",
        0.02,
    ),
    Claim("3", "adding X^N (30/30/40) beats 30/30", "mlsbrn_30_30_40", "mlsbrn_30_30", "greater", "+0.44"),
    Claim("4a", "+PBC beats the baseline", "pbc_30_70", "loft_oh30", "greater", "+0.97"),
    Claim("4b", "+ROFE beats the baseline", "rofe_30_70", "loft_oh30", "greater", "+1.52"),
    Claim("4c", "+PBC+ROFE beats +PBC", "mlsbrn_30_70", "pbc_30_70", "greater", "+3.08"),
    Claim("4d", "+PBC+ROFE beats +ROFE", "mlsbrn_30_70", "rofe_30_70", "greater", "+2.53"),
)

#: reported metrics: (key, JSON path, scale, column title)
METRICS: Tuple[Tuple[str, Tuple[str, ...], float, str], ...] = (
    ("f1", ("strict", "f1"), 100.0, "F1 strict (%)"),
    ("precision", ("strict", "precision"), 100.0, "P strict (%)"),
    ("recall", ("strict", "recall"), 100.0, "R strict (%)"),
    ("f1_ref", ("reference", "f1"), 100.0, "F1 ref (%)"),
    ("precision_ref", ("reference", "precision"), 100.0, "P ref (%)"),
    ("recall_ref", ("reference", "recall"), 100.0, "R ref (%)"),
    ("epe", ("offset_epe_px",), 1.0, "EPE (px)"),
    ("height_mae", ("height_mae_m",), 1.0, "height MAE (m)"),
    ("height_rmse", ("height_rmse_m",), 1.0, "height RMSE (m)"),
    ("angle_mae", ("offset_angle_mae_deg",), 1.0, "offset angle MAE (deg)"),
    ("nadir_err", ("off_nadir_error_tan",), 1.0, "off-nadir error (tan)"),
)

#: smallest strict-F1 difference (fraction) that counts as an effect, whatever the spread
MIN_EFFECT = 0.005


# ------------------------------------------------------------------------------------------------ stats


@dataclass
class Stat:
    """Mean and sample standard deviation (``ddof=1``; NaN with one value) of the finite values."""

    mean: float
    std: float
    n: int

    @staticmethod
    def of(values: Sequence[Optional[float]]) -> Stat:
        v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
        if not v:
            return Stat(math.nan, math.nan, 0)
        return Stat(statistics.fmean(v), statistics.stdev(v) if len(v) > 1 else math.nan, len(v))

    def fmt(self, scale: float = 1.0, digits: int = 2) -> str:
        if self.n == 0:
            return "-"
        m = f"{self.mean * scale:.{digits}f}"
        return m if self.n < 2 else f"{m} ± {self.std * scale:.{digits}f}"


def metric_value(summary: Dict, path: Sequence[str]) -> Optional[float]:
    v: object = summary
    for k in path:
        if not isinstance(v, dict) or k not in v:
            return None
        v = v[k]
    return None if v is None else float(v)  # type: ignore[arg-type]


def aggregate(per_seed: Dict[int, Dict]) -> Dict[str, Stat]:
    """Per-metric :class:`Stat` over the seeds' summaries (in the JSON's units, unscaled)."""
    return {key: Stat.of([metric_value(s, path) for s in per_seed.values()]) for key, path, _, _ in METRICS}


def verdict(diffs: Sequence[float], kind: str = "greater", margin: float = 0.0) -> str:
    """Plain verdict from per-seed paired differences ``a - b`` (fractions of F1).

    ``greater``: "holds" if the mean difference exceeds both the standard deviation of the differences
    and :data:`MIN_EFFECT`; "does not hold" if it is that far the other way; else "within noise".
    ``close``: "holds" if mean - spread >= -margin, "does not hold" if mean + spread < -margin.
    One seed has no spread: "within noise" unless the effect is over 3 x :data:`MIN_EFFECT`.
    """
    st = Stat.of(diffs)
    if st.n == 0:
        return "not run"
    spread = st.std if st.n > 1 else 3 * MIN_EFFECT
    if kind == "close":
        if st.mean - spread >= -margin:
            return "holds"
        if st.mean + spread < -margin:
            return "does not hold"
        return "within noise"
    if kind != "greater":
        raise ValueError(f"claim kind {kind!r}")
    thresh = max(spread, MIN_EFFECT)
    if st.mean > thresh:
        return "holds"
    if st.mean < -thresh:
        return "does not hold"
    return "within noise"


def paired_diffs(results: Dict[str, Dict[int, Dict]], a: str, b: str, path=("strict", "f1")) -> List[float]:
    seeds = sorted(set(results.get(a, {})) & set(results.get(b, {})))
    out = []
    for s in seeds:
        va, vb = metric_value(results[a][s], path), metric_value(results[b][s], path)
        if va is not None and vb is not None:
            out.append(va - vb)
    return out


# ------------------------------------------------------------------------------------------------ setup


def split_images(data: Dict[str, Path]) -> Dict[str, int]:
    """Training images in each split file (the X^OH-only and 30/30 splits hold fewer)."""
    return {
        k: len(json.loads(data[k].read_text())["images"])
        for k in ("oh30", "oh100", "30_70", "30_30", "30_30_40")
    }


def arm_steps(arm: Arm, args: argparse.Namespace, n_images: Dict[str, int]) -> int:
    """Training steps of an arm: ``--steps`` for every arm (``--budget steps``), or the same number of
    epochs for every arm (``--budget epochs``, the paper's protocol: ``--steps`` is the budget of an arm
    that trains on all the images, an arm on fewer images trains proportionally fewer steps)."""
    if args.budget == "steps":
        return args.steps
    return max(1, int(round(args.steps * n_images[arm.split] / n_images["oh100"])))


def run_dir_of(out: Path, name: str, seed: int, steps: int, args: argparse.Namespace) -> Path:
    """``OUT/arms/ARM/sSEED`` for ``--steps`` steps; ``OUT/arms/ARM-NNNsteps/sSEED`` for other counts
    (an epoch-budget arm with all the images is the same run as its step-budget twin, and is reused)."""
    folder = name if steps == args.steps else f"{name}-{steps}steps"
    return out / "arms" / folder / f"s{seed}"


def arm_config(
    arm: Arm, args: argparse.Namespace, seed: int, data: Dict[str, Path], steps: Optional[int] = None
) -> Dict:
    """The training config (as a dict for :func:`mlsbrn_train.config.config_from_dict`) of one arm/seed."""
    steps = args.steps if steps is None else steps
    import yaml
    from mlsbrn_train.config import packaged_config

    base = (
        Path(args.config) if Path(args.config).suffix in (".yaml", ".yml") else packaged_config(args.config)
    )
    raw = yaml.safe_load(base.read_text()) or {}
    model = dict(raw.get("model", {}))
    model.update(backbone=args.backbone, fpn_channels=args.fpn, pbc=arm.pbc, rofe=arm.rofe, height=arm.height)
    legacy = getattr(args, "pbc_heads", "legacy") == "legacy"
    model.update(pbc_norm=legacy, pbc_angle_tanh=legacy, pbc_leaky=not legacy)
    sched = dict(raw.get("schedule", {}))
    warm = int(sched.get("warmup_iters", 100))
    sched.update(steps=steps, batch_size=2, warmup_iters=min(warm, max(1, steps // 5)))
    augment = dict(raw.get("data", {}).get("augment", {}))
    return {
        "name": f"{arm.name}-s{seed}",
        "seed": seed,
        "log_every": max(1, min(20, steps)),
        "ckpt_every": max(1, min(100, steps)),
        "model": model,
        "data": {
            "kind": "coco",
            "annotations": str(data[arm.split]),
            "images": str(data["images"]),
            "tile_size": args.size,
            "default_gsd_m": args.gsd,
            "augment": augment,
        },
        "schedule": sched,
    }


def prepare_data(args: argparse.Namespace, out: Path) -> Dict[str, Path]:
    """Training tiles, the level splits and the test tiles (each made once; reused when present)."""
    from mlsbrn_train.data.splits import split_file

    from mlsbrn_geo.synthetic import write_dataset

    ranges = dict(style=["suburb", "midrise", "mixed"], gsd_m=(args.gsd, args.gsd), off_nadir_deg=(5.0, 38.0))
    train_dir, test_dir = out / "data" / "train", out / "data" / "test"
    for d, n, seed in ((train_dir, args.tiles, TRAIN_SEED), (test_dir, args.test_images, TEST_SEED)):
        ann = d / "annotations.json"
        if ann.is_file():
            coco = json.loads(ann.read_text())
            info, rec = coco.get("info", {}), coco["images"][0]
            made = (info.get("n"), info.get("seed"), rec.get("width"), rec.get("gsd_m"))
            if made != (n, seed, args.size, args.gsd):
                raise SystemExit(
                    f"{ann} holds {made[0]} tiles of {made[2]} px at {made[3]} m (seed {made[1]}); "
                    "use another --out"
                )
            continue
        write_dataset(d, n, size=args.size, seed=seed, overwrite=True, **ranges)
    ann = train_dir / "annotations.json"
    paths = {
        "images": train_dir,
        "test": test_dir / "annotations.json",
        "test_images": test_dir,
        "oh100": ann,
    }
    for name, fractions, keep in (
        ("oh30", (0.3, 0.7), ["OH"]),
        ("30_70", (0.3, 0.7), None),
        ("30_30", (0.3, 0.3, 0.4), ["OH", "H"]),
        ("30_30_40", (0.3, 0.3, 0.4), None),
    ):
        dst = out / "data" / f"split_{name}.json"
        if not dst.is_file():
            split_file(ann, dst, fractions, seed=SPLIT_SEED, overwrite=True, keep=keep)
        paths[name] = dst
    return paths


# ------------------------------------------------------------------------------------------------ worker


def run_worker(spec_path: Path) -> int:
    """Train (or resume) one arm/seed and evaluate it: the child process of :func:`run_jobs`."""
    import torch

    torch.set_num_threads(1)
    from mlsbrn_train.checkpoints import CKPT_NAME
    from mlsbrn_train.config import config_from_dict
    from mlsbrn_train.evaluate import evaluate_model
    from mlsbrn_train.train import train

    spec = json.loads(spec_path.read_text())
    run_dir = spec_path.parent
    cfg = config_from_dict(spec["config"])
    ckpt = run_dir / CKPT_NAME
    resume = bool(spec["resume"]) and ckpt.is_file()
    t0 = time.perf_counter()
    train(cfg, run_dir, resume=resume, progress=False, tensorboard=False)
    t_train = time.perf_counter() - t0
    summary = evaluate_model(
        ckpt, data=spec["test"], images=spec["test_images"], progress=False, json_out=None, overwrite=True
    )
    summary["train_seconds"] = t_train
    summary["eval_seconds"] = time.perf_counter() - t0 - t_train
    summary["resumed"] = resume
    from mlsbrn_geo.io_atomic import atomic_path

    with atomic_path(run_dir / "metrics.json", overwrite=True) as tmp:
        tmp.write_text(json.dumps(summary, indent=2))
    return 0


@dataclass
class Job:
    arm: str
    seed: int
    run_dir: Path


def run_jobs(jobs: List[Job], parallel: int, log) -> List[str]:
    """Run the jobs' worker processes, ``parallel`` at a time; return the failures."""
    pending, running, failed = list(jobs), [], []
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    while pending or running:
        while pending and len(running) < parallel:
            j = pending.pop(0)
            f = open(j.run_dir / "worker.log", "a")
            p = subprocess.Popen(
                [sys.executable, str(Path(__file__).resolve()), "--worker", str(j.run_dir / "spec.json")],
                stdout=f,
                stderr=subprocess.STDOUT,
                env=env,
            )
            running.append((j, p, f, time.perf_counter()))
            log(f"start {j.arm} seed {j.seed} (pid {p.pid})")
        time.sleep(0.5)
        for item in list(running):
            j, p, f, t0 = item
            if p.poll() is None:
                continue
            running.remove(item)
            f.close()
            ok = p.returncode == 0 and (j.run_dir / "metrics.json").is_file()
            log(f"{'done' if ok else 'FAILED'} {j.arm} seed {j.seed} in {time.perf_counter() - t0:.0f} s")
            if not ok:
                failed.append(f"{j.arm}/s{j.seed} (see {j.run_dir / 'worker.log'})")
    return failed


# ------------------------------------------------------------------------------------------------ report


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import torch

    return f"{cpu}, {os.cpu_count()} cores, torch {torch.__version__}, Python {platform.python_version()}"


def load_results(
    out: Path, arms: Sequence[str], seeds: Sequence[int], dirs: Optional[Dict[Tuple[str, int], Path]] = None
) -> Dict[str, Dict[int, Dict]]:
    res: Dict[str, Dict[int, Dict]] = {}
    for a in arms:
        for s in seeds:
            d = dirs[(a, s)] if dirs and (a, s) in dirs else out / "arms" / a / f"s{s}"
            p = d / "metrics.json"
            if p.is_file():
                res.setdefault(a, {})[s] = json.loads(p.read_text())
    return res


def _cell_formatter(summary: Dict):
    def f(path: Tuple[str, ...], scale: float = 1.0) -> str:
        v = metric_value(summary, path)
        return "-" if v is None else f"{v * scale:.2f}"

    return f


CAVEATS = (
    "Synthetic tiles, not BONAI / OmniCity, and a budget of a few hundred steps from scratch: compare the "
    "differences between arms, not absolute F1 with the paper's.",
    "`rofe_30_70` (PBC off) builds its X^H pseudo boxes from the image angles that the synthetic records "
    "state (the split keeps them): an oracle the paper's +ROFE row did not have, which favours it in 4b/4d.",
    "`loft_oh30` sees its 30 % of the images about 3x as often as the mixed arms see theirs (same steps).",
    "Verdicts rest on as many paired seeds as listed; with two seeds the spread is itself uncertain.",
)


def budget_text(args: argparse.Namespace, steps: Optional[Dict[str, int]]) -> str:
    if getattr(args, "budget", "steps") == "steps":
        return f"{args.steps} steps at batch 2 for every arm (same steps)"
    per = ", ".join(f"`{k}` {v}" for k, v in (steps or {}).items())
    return (
        f"the same epochs for every arm (the paper's protocol): {args.steps} steps at batch 2 on all the "
        f"images, proportionally fewer on fewer images ({per})"
    )


def render(
    results: Dict[str, Dict[int, Dict]],
    args: argparse.Namespace,
    command: str,
    wall_s: float,
    failed: Sequence[str],
    steps: Optional[Dict[str, int]] = None,
) -> str:
    runs = [r for per in results.values() for r in per.values()]
    n_runs = len(runs)
    busy_s = sum(float(r.get("train_seconds", 0.0)) + float(r.get("eval_seconds", 0.0)) for r in runs)
    lines = [
        "# Multi-level supervision on the synthetic benchmark (issue 7)",
        "",
        f"Produced by `{command}` ({time.strftime('%Y-%m-%d %H:%M %Z')}), machine: {machine()}; wall time of "
        f"this invocation {wall_s / 60:.1f} min (arms finished by earlier invocations are reused, not re-timed); "
        f"train + evaluation time summed over the {n_runs} arm/seed processes in the table {busy_s / 3600:.2f} h.",
        "",
        f"Setup: {args.tiles} training tiles of {args.size} px at {args.gsd} m (`mlsbrn synth` seed {TRAIN_SEED}, "
        f"styles suburb/midrise/mixed, off-nadir 5-38 deg), level splits seed {SPLIT_SEED}, "
        f"{args.test_images} held-out test tiles (seed {TEST_SEED}); config `{args.config}` with backbone "
        f"{args.backbone}, FPN {args.fpn}; {budget_text(args, steps)}; seeds "
        f"{' '.join(map(str, args.seeds))}. Values: mean ± sample std over seeds. F1/P/R in %, strict = one-to-one "
        "matching with every image counted, ref = the MLS-BRN reference code's protocol.",
        "",
        "## Claims (strict F1, per-seed paired differences a - b)",
        "",
        "| claim | a - b | difference (points) | ref-F1 difference | paper | verdict |",
        "|---|---|---|---|---|---|",
    ]
    for c in CLAIMS:
        d = Stat.of(paired_diffs(results, c.a, c.b))
        dr = Stat.of(paired_diffs(results, c.a, c.b, ("reference", "f1")))
        v = verdict(paired_diffs(results, c.a, c.b), c.kind, c.margin)
        lines.append(
            f"| {c.key}. {c.text} | `{c.a}` - `{c.b}` | {d.fmt(100)} | {dr.fmt(100)} | {c.paper} | **{v}** |"
        )
    lines += [
        "",
        f"Verdicts: *holds* = the mean difference exceeds both the spread of the per-seed differences and "
        f"{MIN_EFFECT * 100:.1f} points (claim 2: mean - spread >= -2 points); *does not hold* = as far the "
        "other way; *within noise* otherwise.",
        "",
        "## Arms",
        "",
        "| arm | data | PBC | ROFE | height | steps | seeds | "
        + " | ".join(t for _, _, _, t in METRICS)
        + " |",
        "|" + "---|" * (7 + len(METRICS)),
    ]
    for name in args.arms:
        arm = ARMS[name]
        agg = aggregate(results.get(name, {}))
        onoff = ["on" if x else "off" for x in (arm.pbc, arm.rofe, arm.height)]
        cells = [agg[k].fmt(scale) for k, _, scale, _ in METRICS]
        lines.append(
            f"| `{name}` | {arm.label} | {' | '.join(onoff)} | {(steps or {}).get(name, args.steps)} | "
            f"{len(results.get(name, {}))} | {' | '.join(cells)} |"
        )
    lines += [
        "",
        "## Per seed",
        "",
        "| arm | seed | F1 strict | P | R | F1 ref | EPE (px) | height MAE (m) | train (s) | resumed |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name in args.arms:
        for s in sorted(results.get(name, {})):
            r = results[name][s]

            f = _cell_formatter(r)
            lines.append(
                f"| `{name}` | {s} | {f(('strict', 'f1'), 100)} | {f(('strict', 'precision'), 100)} | "
                f"{f(('strict', 'recall'), 100)} | {f(('reference', 'f1'), 100)} | {f(('offset_epe_px',))} | "
                f"{f(('height_mae_m',))} | {f(('train_seconds',))} | {r.get('resumed', False)} |"
            )
    if failed:
        lines += ["", "Failed runs (not in the table): " + ", ".join(failed)]
    lines += ["", "## Caveats", ""] + [f"- {c}" for c in CAVEATS]
    return "\n".join(lines) + "\n"


#: Text below this line of an existing doc is written by people (the discussion) and kept on rewrite.
DISCUSSION_MARKER = (
    "<!-- discussion: written by hand below this line, kept when the script rewrites the doc -->"
)


def write_doc(path: Path, text: str) -> None:
    """Write the generated doc atomically, keeping an existing hand-written discussion below the marker."""
    from mlsbrn_geo.io_atomic import atomic_path

    tail = ""
    if path.is_file():
        old = path.read_text()
        if DISCUSSION_MARKER in old:
            tail = old[old.index(DISCUSSION_MARKER) :]
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, overwrite=True) as tmp:
        tmp.write_text(text + ("\n" + tail if tail else ""))


# ------------------------------------------------------------------------------------------------ main


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="runs/multilevel", help="work folder (data, runs, metrics)")
    p.add_argument("--tiles", type=int, default=1000, help="training tiles")
    p.add_argument("--size", type=int, default=256, help="tile side, px (multiple of 32)")
    p.add_argument("--gsd", type=float, default=0.5, help="ground sample distance of the tiles, m/px")
    p.add_argument("--steps", type=int, default=600, help="training steps per arm (batch 2); see --budget")
    p.add_argument(
        "--budget",
        choices=["steps", "epochs"],
        default="steps",
        help="steps: --steps for every arm; epochs: the same epochs for every arm (--steps on all images)",
    )
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1], help="training seeds (same for every arm)")
    p.add_argument(
        "--config", default="default_30_30_40", help="packaged config name or YAML: model/schedule base"
    )
    p.add_argument("--backbone", default="resnet18", help="resnet18 | resnet34 | resnet50 | tiny")
    p.add_argument("--fpn", type=int, default=64, help="FPN channels")
    p.add_argument(
        "--pbc-heads",
        choices=("legacy", "fixed"),
        default="legacy",
        help="PBC heads with GroupNorm, tanh and ReLU: legacy (default) is how the committed tables were made; "
        "fixed is without the norm and the tanh and with LeakyReLU (docs/training.md); use it with a new --out",
    )
    p.add_argument("--parallel", type=int, default=2, help="arm processes at once (one torch thread each)")
    p.add_argument("--test-images", type=int, default=60, help="held-out synthetic test tiles")
    p.add_argument("--arms", nargs="+", default=list(ARMS), choices=list(ARMS), help="subset of arms")
    p.add_argument("--doc", default="docs/multilevel.md", help="markdown results path")
    p.add_argument("--resume", action="store_true", help="continue half-trained arms from their last.pt")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    return p


def main(argv: Optional[List[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    if args.worker:
        return run_worker(Path(args.worker))
    t0 = time.perf_counter()
    argv_used = sys.argv[1:] if argv is None else list(argv)
    command = "python benchmarks/multilevel.py " + " ".join(shlex.quote(a) for a in argv_used)
    out = Path(args.out)

    def log(msg: str) -> None:
        print(f"[{time.perf_counter() - t0:7.0f} s] {msg}", flush=True)

    data = prepare_data(args, out)
    log("data ready")
    n_images = split_images(data)
    steps = {name: arm_steps(ARMS[name], args, n_images) for name in args.arms}
    dirs: Dict[Tuple[str, int], Path] = {}
    jobs = []
    for seed in args.seeds:  # seed-major: a partial run holds comparable arms
        for name in args.arms:
            run_dir = run_dir_of(out, name, seed, steps[name], args)
            dirs[(name, seed)] = run_dir
            run_dir.mkdir(parents=True, exist_ok=True)
            spec = {
                "config": arm_config(ARMS[name], args, seed, data, steps[name]),
                "test": str(data["test"]),
                "test_images": str(data["test_images"]),
            }
            spec_path = run_dir / "spec.json"
            if spec_path.is_file():
                old = json.loads(spec_path.read_text())
                old.pop("resume", None)
                if old != json.loads(json.dumps(spec)):
                    raise SystemExit(f"{run_dir} was run with other settings; use another --out")
            if (run_dir / "metrics.json").is_file():
                log(f"skip {name} seed {seed} (finished)")
                continue
            spec_path.write_text(json.dumps({**spec, "resume": args.resume}, indent=2))
            jobs.append(Job(name, seed, run_dir))
    failed = run_jobs(jobs, max(1, args.parallel), log)
    results = load_results(out, args.arms, args.seeds, dirs)
    text = render(results, args, command, time.perf_counter() - t0, failed, steps)
    write_doc(Path(args.doc), text)
    print(text)
    log(f"wrote {args.doc}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

__all__ = ["ARMS", "CLAIMS", "Stat", "aggregate", "verdict", "paired_diffs", "main"]
