"""Fine-tuning the default on a domain it handles poorly, with the labels a GIS user has (issue 18).

The target domain lies outside the default's training ranges: 0.3 m panchromatic uint16 (11-bit) images,
768 x 768 px, off-nadir 40-45 deg, the four benchmark styles (the default 0.5.0 trained on 0.35-0.9 m
resampled to 0.5 m, mostly RGB, off-nadir 5-40 deg). What the user has, per image: the GeoTIFF with its
view metadata and a footprint layer in EPSG:4326 (GeoJSON, as OpenStreetMap gives it); for 30 % of the
images the layer also has a ``height`` field (metres). Nothing else: no roofs, no offsets.

1. ``images``: ``--images`` training images (seeds from 700000, never a held-out seed) written as a user
   has them: ``OUT/images/NNN/image.tif`` + ``footprints.geojson``.
2. ``prepare``: ``mlsbrn prepare`` of every image with the default's tiling, no validation strip
   (held-out images of the domain measure instead): ``OUT/datasets/N/NNN`` (footprints only, X^N),
   ``OUT/datasets/I/NNN`` (the same footprints with ``--offsets-from-image``) and,
   for the images with heights, ``OUT/datasets/H/NNN`` (``--height-field height --no-view-offsets``:
   footprint + height, X^H, the level the issue names; with view offsets these would be X^OH).
3. ``finetune``: ``mlsbrn-train finetune DATASETS... --from default`` for the ``--arms`` and ``--seeds``:
   ``xn`` (all images, X^N); ``xn_xh`` (the same images, heights on 30 %: X^N + X^H); ``xn_rofe`` (X^N,
   only the ROFE head trains); ``xn_img`` (X^N layers prepared with ``--offsets-from-image``: each roof
   found in the image along its view, :mod:`mlsbrn_geo.roof_search`, so the tiles are pseudo-X^OH with
   ignore regions where no roof was placed; the user still gives only footprints, the image and its view
   metadata do the rest); ``xn_img_lr`` (the same, lr 0.0005); ``xn_img_h4`` (the same, the height loss
   weighted 4 instead of the base's 32, so that the detector's terms lead the gradient); ``xh_img`` (the images with heights
   prepared with ``--height-field height``, so their view gives every offset (X^OH), the others as in
   ``xn_img``); ``xoh_true`` (every image with every true height and the view's offsets: the bound that
   labels can give). One torch thread per run, ``--parallel`` runs at a time; a rerun skips
   finished runs.
4. ``evaluate``: ``benchmarks/accuracy.py`` on held-out images of the domain (seeds from 900000, the
   issue-17 "outside" split: ``--gsd 0.3 --size 768 --bands pan --dtype uint16 --off-nadir 40,45``) for
   the default and every fine-tuned ``model.onnx``, each at its own default settings (a fine-tuned model
   keeps its base's: TTA, footprint source, threshold) and ``--angle-mode`` (default ``auto``, the core's:
   the images' view metadata gives the angles and the offsets' direction; ``predicted`` scores as the
   runs before 2026-12-21 did), into ``OUT/eval_auto`` or ``OUT/eval``.
5. ``OUT/results.json`` and the markdown ``--doc``: strict F1, EPE, height MAE, angle MAE per run, mean
   and spread (half the range) per arm over the seeds, and the change against the default.

    python benchmarks/finetune_domain.py --out runs/finetune_domain --steps 700 --doc docs/finetune-domain.md
    python benchmarks/finetune_domain.py --out /tmp/fd --images 4 --steps 2 --seeds 0 --scenes 2  # smoke
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import statistics
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

HERE = Path(__file__).resolve().parent
#: The target domain: generator settings outside the default's training ranges.
DOMAIN = {"gsd_m": 0.3, "size": 768, "bands": "pan", "dtype": "uint16", "off_nadir": (40.0, 45.0)}
#: ``--bands``: the sensor look of the domain (``rgb``: the same geometry in 8-bit colour, to tell what the
#: panchromatic look costs from what the GSD and view cost)
LOOKS = {"pan": {"bands": "pan", "dtype": "uint16"}, "rgb": {"bands": "rgb", "dtype": "uint8"}}


def domain(args) -> Dict[str, Any]:
    """The generator settings of the run's domain: :data:`DOMAIN` in the ``--bands`` look."""
    return {**DOMAIN, **LOOKS[args.bands]}


TRAIN_FIRST_SEED = 700_000
ARMS = ("xn", "xn_xh", "xn_rofe", "xn_img", "xn_img_lr", "xn_img_h4", "xh_img", "xoh_true")
#: Extra ``finetune`` arguments per arm (``xn_rofe``: X^N only, and only the head X^N supervises trains).
ARM_ARGS = {
    "xn_rofe": ["--train-only", "roi_heads.rofe_head"],
    "xn_img_lr": ["--lr", "0.0005"],
    "xn_img_h4": ["--loss-weight", "height=4"],
}
ARM_LABEL = {
    "default": "default (no fine-tuning)",
    "default_rofe": "default, ROFE footprints",
    "xn": "fine-tuned, X^N only",
    "xn_xh": "fine-tuned, X^N + X^H",
    "xn_rofe": "fine-tuned, X^N only, ROFE head only",
    "xn_img": "fine-tuned, X^N only, roofs found in the image (pseudo X^OH)",
    "xn_img_lr": "the same, lr 0.0005",
    "xn_img_h4": "the same, height loss weight 4 (not 32)",
    "xh_img": "fine-tuned, heights on 30 % (X^OH from the view), roofs found in the image on the rest",
    "xoh_true": "fine-tuned, true X^OH (every height known, offsets from the view): the bound",
}


#: Arms that train on another arm's data (the same datasets, other ``finetune`` arguments).
DATA_OF = {"xn_rofe": "xn", "xn_img_lr": "xn_img", "xn_img_h4": "xn_img"}
#: Arms with data of their own.
DATA_ARMS = tuple(a for a in ARMS if a not in DATA_OF)


def dataset_level(arm: str, has_heights: bool) -> str:
    """The prepared dataset (``OUT/datasets/<level>``) arm ``arm`` trains on for an image whose layer has
    heights (``has_heights``) or not: ``N`` footprints only, ``H`` + heights, ``I`` roofs found in the
    image, ``T`` every height with the view's offsets (a layer with heights gives the same as
    ``truth.geojson``)."""
    arm = DATA_OF.get(arm, arm)
    if arm == "xoh_true" or (arm == "xh_img" and has_heights):
        return "T"
    if arm in ("xn_img", "xh_img"):
        return "I"
    return "H" if arm == "xn_xh" and has_heights else "N"


def heights_images(n: int, share: float, seed: int = 0) -> List[int]:
    """The images whose layer has heights: ``round(share * n)`` of them, a seeded choice."""
    k = int(round(share * n))
    return sorted(np.random.default_rng(seed).permutation(n)[:k].tolist())


def make_image(i: int, out: str, with_heights: bool, look: str = "pan") -> str:
    """Render training image ``i`` of the domain (in ``look``, a :data:`LOOKS` key) and write it as a user
    has it (GeoTIFF + GeoJSON)."""
    import geopandas as gpd
    from shapely import affinity

    from mlsbrn_geo.synthetic import STYLES, SceneSpec, render_scene
    from mlsbrn_geo.synthetic.io import write_geotiff

    folder = Path(out) / "images" / f"{i:03d}"
    layer = folder / "footprints.geojson"
    truth = folder / "truth.geojson"  # every footprint with its true height: the oracle arm's layer
    if layer.is_file() and truth.is_file():
        return str(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(TRAIN_FIRST_SEED + i)
    spec = SceneSpec(
        size=DOMAIN["size"],
        seed=TRAIN_FIRST_SEED + i,
        style=STYLES[i % len(STYLES)],
        gsd_m=DOMAIN["gsd_m"],
        off_nadir_deg=float(rng.uniform(*DOMAIN["off_nadir"])),
        bands=LOOKS[look]["bands"],
        dtype=LOOKS[look]["dtype"],
    )
    scene = render_scene(spec)
    if not (folder / "image.tif").is_file():
        write_geotiff(scene, folder / "image.tif", overwrite=True)
    t = scene.transform
    to_map = (t.a, t.b, t.d, t.e, t.xoff, t.yoff)
    geoms = [affinity.affine_transform(b.footprint, to_map) for b in scene.buildings]
    heights = [round(float(b.height_m), 2) for b in scene.buildings]
    for path, rows in (
        (layer, {"geometry": geoms, **({"height": heights} if with_heights else {})}),
        (truth, {"geometry": geoms, "height": heights}),
    ):
        if path.is_file():
            continue
        frame = gpd.GeoDataFrame(rows, crs=scene.crs).to_crs("EPSG:4326")
        tmp = folder / f".{path.stem}.part.geojson"
        frame.to_file(tmp, driver="GeoJSON")
        os.replace(tmp, path)
    return str(folder)


def prepare_image(folder: str, out: str, with_heights: bool) -> Dict[str, Any]:
    """``mlsbrn prepare`` of one image: X^N always, X^N with ``--offsets-from-image`` (``I``), and X^H
    too when its layer has heights."""
    from mlsbrn_geo.prepare import prepare_dataset

    f = Path(folder)
    done: Dict[str, Any] = {}
    todo = [("N", None), ("I", None), ("T", "height")] + ([("H", "height")] if with_heights else [])
    for level, field in todo:
        ds = Path(out) / "datasets" / level / f.name
        if not (ds / "dataset.json").is_file():
            ds.parent.mkdir(parents=True, exist_ok=True)
            prepare_dataset(
                f / "image.tif",
                f / ("truth.geojson" if level == "T" else "footprints.geojson"),
                ds,
                height_field=field,
                use_view=level == "T",
                offsets_from_image=level == "I",
                val_fraction=0.0,
            )
        done[level] = json.loads((ds / "dataset.json").read_text())
    return done


def _pool(parallel: int):
    return ProcessPoolExecutor(max_workers=max(1, parallel))


def stage_data(out: Path, n: int, share: float, parallel: int, look: str = "pan") -> Dict[str, Any]:
    with_h = set(heights_images(n, share))
    marker = out / "look.txt"  # one look per work folder: its images, datasets and runs belong to it
    # a folder from before --bands has pan images and no marker
    held = marker.read_text().strip() if marker.is_file() else "pan" if (out / "images").exists() else look
    if held != look:
        raise SystemExit(f"{out} holds {held} images; give --bands {held} or another --out")
    marker.write_text(look + "\n")
    t0 = time.perf_counter()
    with _pool(parallel) as ex:
        folders = list(
            ex.map(make_image, range(n), [str(out)] * n, [i in with_h for i in range(n)], [look] * n)
        )
    t1 = time.perf_counter()
    with _pool(parallel) as ex:
        reports = list(ex.map(prepare_image, folders, [str(out)] * n, [i in with_h for i in range(n)]))
    t2 = time.perf_counter()
    levels: Dict[str, Dict[str, int]] = {a: {} for a in DATA_ARMS}
    tiles = {a: 0 for a in DATA_ARMS}
    search = {"searched": 0, "placed": 0, "ignored": 0}
    for i, rep in enumerate(reports):
        for k in search:
            search[k] += int((rep["I"].get("offsets_from_image") or {}).get(k, 0))
        for arm in DATA_ARMS:
            r = rep[dataset_level(arm, i in with_h)]
            tiles[arm] += int(r["train_tiles"])
            for k, v in (r.get("tile_levels") or {}).get("train", {}).items():
                levels[arm][k] = levels[arm].get(k, 0) + int(v)
    print(
        f"data: {n} images in {t1 - t0:.0f} s, prepared in {t2 - t1:.0f} s; tiles {tiles}; levels {levels}; "
        f"roof search {search}"
    )
    return {
        "images": n,
        "heights_images": sorted(with_h),
        "train_tiles": tiles,
        "tile_levels": levels,
        "roof_search": search,
        "render_s": round(t1 - t0, 1),
        "prepare_s": round(t2 - t1, 1),
    }


def done_runs(out: Path, args) -> List[tuple]:
    """(arm, seed) of every finished run, in arm order (what is evaluated and reported)."""
    return [
        (a, s) for a in ARMS for s in args.seeds if (out / "runs" / a / f"s{s}" / "minutes.txt").is_file()
    ]


def arm_datasets(out: Path, arm: str, n: int, share: float) -> List[str]:
    with_h = set(heights_images(n, share))
    return [str(out / "datasets" / dataset_level(arm, i in with_h) / f"{i:03d}") for i in range(n)]


def finetune_cmd(out: Path, arm: str, seed: int, args) -> List[str]:
    run = out / "runs" / arm / f"s{seed}"
    cmd = [
        sys.executable,
        "-m",
        "mlsbrn_train.cli",
        "finetune",
        *arm_datasets(out, arm, args.images, args.heights_share),
    ]
    cmd += ["--from", args.base, "--steps", str(args.steps), "--seed", str(seed), "--out", str(run)]
    cmd += ["--no-eval", "--quiet", "--threads", "1", "--overwrite", *ARM_ARGS.get(arm, [])]
    if args.lr is not None:
        cmd += ["--lr", str(args.lr)]
    return cmd


def _run_logged(cmd: Sequence[str], log: Path, env: Optional[Dict[str, str]] = None) -> float:
    t0 = time.perf_counter()
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as fh:
        fh.write(" ".join(shlex.quote(c) for c in cmd[:6]) + " ...\n")
        fh.flush()
        rc = subprocess.run(cmd, stdout=fh, stderr=subprocess.STDOUT, env=env).returncode
    if rc != 0:
        raise SystemExit(f"{cmd[2:4]} failed (exit {rc}); see {log}")
    return time.perf_counter() - t0


def _parallel(jobs: List[tuple], parallel: int) -> List[float]:
    """Run ``(cmd, log, env)`` jobs, ``parallel`` at a time (each its own process)."""
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=max(1, parallel)) as ex:
        return list(ex.map(lambda j: _run_logged(*j), jobs))


def one_thread_env() -> Dict[str, str]:
    env = dict(os.environ)
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    return env


def stage_finetune(out: Path, args) -> Dict[str, float]:
    jobs, names = [], []
    for arm in args.arms:
        for seed in args.seeds:
            run = out / "runs" / arm / f"s{seed}"
            if (run / "model.onnx").is_file() and (run / "minutes.txt").is_file():
                continue
            jobs.append((finetune_cmd(out, arm, seed, args), run.with_suffix(".log"), one_thread_env()))
            names.append(run)
    secs = _parallel(jobs, args.parallel)
    for run, s in zip(names, secs):
        (run / "minutes.txt").write_text(f"{s / 60:.2f}\n")
    return {str(r): s for r, s in zip(names, secs)}


def held_out_args(args) -> List[str]:
    dom = domain(args)
    lo, hi = dom["off_nadir"]
    return [
        "--gsd", str(dom["gsd_m"]), "--size", str(dom["size"]), "--bands", dom["bands"],
        "--dtype", dom["dtype"], "--off-nadir", f"{lo:g},{hi:g}", "--scenes", str(args.scenes),
        "--angle-mode", args.angle_mode,
    ]  # fmt: skip


def eval_dir(out: Path, args) -> Path:
    """Where the held-out scores of ``--angle-mode`` go (``eval``: ``predicted``, as runs before
    2026-12-21 scored; ``eval_auto``: the core's default)."""
    return out / ("eval" if args.angle_mode == "predicted" else f"eval_{args.angle_mode}")


def models(out: Path, args) -> Dict[str, tuple]:
    """Name -> (model or None for the default, extra accuracy.py arguments)."""
    found: Dict[str, tuple] = {"default": (None, []), "default_rofe": (None, ["--footprint-source", "rofe"])}
    for arm, seed in done_runs(out, args):
        found[f"{arm}/s{seed}"] = (out / "runs" / arm / f"s{seed}" / "model.onnx", [])
    return found


def stage_evaluate(out: Path, args) -> Dict[str, Dict[str, Any]]:
    jobs, targets = [], []
    for name, (model, extra) in models(out, args).items():
        target = eval_dir(out, args) / f"{name.replace('/', '_')}.json"
        if target.is_file():
            continue
        cmd = [sys.executable, str(HERE / "accuracy.py"), *held_out_args(args), *extra, "--json", str(target)]
        if model is not None:
            cmd += ["--model", str(model)]
        env = dict(os.environ)
        env.update(OMP_NUM_THREADS=str(max(1, 2 // args.parallel)))
        jobs.append((cmd, target.with_suffix(".log"), env))
        targets.append(target)
    _parallel(jobs, args.parallel)
    return {
        n: json.loads((eval_dir(out, args) / f"{n.replace('/', '_')}.json").read_text())
        for n in models(out, args)
    }


METRICS = (
    ("strict F1", lambda o: o["strict"]["f1"]),
    ("strict P", lambda o: o["strict"]["precision"]),
    ("strict R", lambda o: o["strict"]["recall"]),
    ("EPE px", lambda o: o.get("offset_epe_px")),
    ("height MAE m", lambda o: o.get("height_mae_m")),
    ("angle MAE deg", lambda o: o.get("offset_angle_mae_deg")),
)


def _row(o: Dict[str, Any]) -> List[Optional[float]]:
    vals = []
    for _, get in METRICS:
        try:
            v = get(o)
        except (KeyError, TypeError):
            v = None
        vals.append(None if v is None else float(v))
    return vals


def _f(v: Optional[float], nd: int = 3) -> str:
    return "-" if v is None or not np.isfinite(v) else f"{v:.{nd}f}"


def summarise(evals: Dict[str, Dict[str, Any]], args) -> Dict[str, Any]:
    runs = {n: _row(e["overall"]) for n, e in evals.items()}
    arms: Dict[str, Any] = {
        k: {"mean": runs[k], "spread": [0.0] * len(METRICS)} for k in ("default", "default_rofe")
    }
    arms_done = sorted({a for a, _ in done_runs(Path(args.out), args)}, key=ARMS.index)
    seeds_of = {a: [s for b, s in done_runs(Path(args.out), args) if b == a] for a in arms_done}
    for arm in arms_done:
        rows = [runs[f"{arm}/s{s}"] for s in seeds_of[arm]]
        mean, spread = [], []
        for k in range(len(METRICS)):
            vals = [r[k] for r in rows if r[k] is not None]
            mean.append(statistics.fmean(vals) if vals else None)
            spread.append((max(vals) - min(vals)) / 2 if len(vals) > 1 else 0.0)
        arms[arm] = {"mean": mean, "spread": spread}
    base_f1 = runs["default"][0]
    gains = {arm: [runs[f"{arm}/s{s}"][0] - base_f1 for s in seeds_of[arm]] for arm in arms_done}
    return {"runs": runs, "arms": arms, "f1_gain_per_seed": gains}


def _search_text(search: Optional[Dict[str, int]]) -> str:
    if not search:
        return "nothing (not run)"
    return (
        f"{search['placed']} of {search['searched']} footprints, the other {search['ignored']} being ignore "
        "regions"
    )


def write_doc(path: Path, data: Dict[str, Any], summary: Dict[str, Any], args, minutes) -> None:
    from mlsbrn_geo.io_atomic import atomic_path

    names = [m[0] for m in METRICS]
    lines = [
        "# Fine-tuning the default on a domain it handles poorly (issue 18)",
        "",
        "Written by `benchmarks/finetune_domain.py` (its docstring gives the method). Command:",
        "",
        f"    python benchmarks/finetune_domain.py {' '.join(shlex.quote(a) for a in sys.argv[1:])}",
        "",
        f"Machine: {platform.node()}, {os.cpu_count()} CPUs, {platform.python_version()}; one torch thread per "
        f"fine-tuning run, {args.parallel} at a time. Base: `{args.base}`.",
        "",
        "**Domain** (outside the default's training ranges): 0.3 m "
        + ("panchromatic uint16 (11-bit)" if domain(args)["bands"] == "pan" else "RGB uint8")
        + ", 768 px, "
        "off-nadir 40-45 deg, styles suburb / midrise / highrise / mixed.",
        "",
        f"**What the user gives `prepare`**: {data['images']} images (seeds from {TRAIN_FIRST_SEED}) with their "
        f"footprint layers (GeoJSON, EPSG:4326); heights (`--height-field height`) on "
        f"{len(data['heights_images'])} of them ({args.heights_share:.0%}). Training tiles: "
        f"{data['train_tiles']['xn']} (384 px at 0.5 m, the default's tiling); tile levels X^N only: "
        f"{data['tile_levels']['xn']}, X^N + X^H: {data['tile_levels']['xn_xh']}, X^N with roofs found in "
        f"the image (`--offsets-from-image`): {data['tile_levels'].get('xn_img')}; the search placed "
        f"{_search_text(data.get('roof_search'))}.",
        "",
        f"**Fine-tuning**: {args.steps} steps each (batch 2, SGD, lr {args.lr or 0.002}), wall minutes per run: "
        + ", ".join(f"{Path(k).parent.name}/{Path(k).name} {v / 60:.1f}" for k, v in minutes.items())
        + ".",
        "",
        f"**Held-out**: {args.scenes} images of the domain (seeds from 900000, never trained on), through "
        "`benchmarks/accuracy.py` (the core's pipeline), each model at its default settings, "
        f"`--angle-mode {args.angle_mode}`.",
        "",
        "## Per run",
        "",
        "| model | " + " | ".join(names) + " |",
        "|---" * (len(names) + 1) + "|",
    ]
    for n, r in summary["runs"].items():
        lines.append(f"| {n} | " + " | ".join(_f(v) for v in r) + " |")
    lines += ["", "## Per arm (mean ± half the range over its seeds)", ""]
    lines += ["| arm | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for arm, d in summary["arms"].items():
        cells = [f"{_f(m)} ± {_f(s)}" if arm in ARMS else _f(m) for m, s in zip(d["mean"], d["spread"])]
        lines.append(f"| {ARM_LABEL[arm]} | " + " | ".join(cells) + " |")
    lines += ["", "## Strict F1 gain over the default, per seed", ""]
    for arm, g in summary["f1_gain_per_seed"].items():
        verdict = "met" if min(g) >= 0.15 else "NOT met"
        lines.append(
            f"- {ARM_LABEL[arm]}: " + ", ".join(f"{v:+.3f}" for v in g) + f" (target +0.15: {verdict})"
        )
    lines.append("")
    with atomic_path(path, overwrite=True) as tmp:
        Path(tmp).write_text("\n".join(lines))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="runs/finetune_domain", help="work folder (resumable)")
    p.add_argument("--images", type=int, default=200, help="training images of the domain")
    p.add_argument("--heights-share", type=float, default=0.3, help="share of images whose layer has heights")
    p.add_argument("--steps", type=int, default=700, help="fine-tuning steps per run")
    p.add_argument("--lr", type=float, default=None, help="fine-tuning learning rate (default: finetune's)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    p.add_argument(
        "--arms",
        nargs="+",
        choices=ARMS,
        default=list(ARMS[:2]),
        help="arms to train (all finished are reported)",
    )
    p.add_argument("--scenes", type=int, default=12, help="held-out images of the domain")
    p.add_argument("--base", default="default", help="--from of the fine-tuning runs")
    p.add_argument(
        "--angle-mode",
        choices=["auto", "predicted"],
        default="auto",
        help="image angles of the held-out runs: auto (the core's default: the images' view metadata, "
        "which also gives the offsets their direction) or predicted (the model's, as runs before "
        "2026-12-21 scored)",
    )
    p.add_argument(
        "--bands",
        choices=sorted(LOOKS),
        default="pan",
        help="the domain's look: pan (one 11-bit band, the issue-18 domain) or rgb (8-bit colour, the same "
        "geometry); one look per --out",
    )
    p.add_argument("--parallel", type=int, default=2, help="processes at a time")
    p.add_argument("--stop-after", choices=["data", "finetune", "evaluate"], default=None)
    p.add_argument("--doc", default=None, help="markdown report to write")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data = stage_data(out, args.images, args.heights_share, args.parallel, args.bands)
    if args.stop_after == "data":
        return 0
    stage_finetune(out, args)
    minutes = {
        str(out / "runs" / a / f"s{s}"): 60 * float((out / "runs" / a / f"s{s}" / "minutes.txt").read_text())
        for a, s in done_runs(out, args)
    }
    if args.stop_after == "finetune":
        return 0
    evals = stage_evaluate(out, args)
    summary = summarise(evals, args)
    result = {
        "domain": domain(args),
        "data": data,
        "minutes": minutes,
        "summary": summary,
        "argv": sys.argv[1:],
    }
    (out / "results.json").write_text(json.dumps(result, indent=2))
    print(json.dumps(summary, indent=2))
    if args.doc:
        write_doc(Path(args.doc), data, summary, args, minutes)
        print(f"wrote {args.doc}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
