"""Pipeline benchmark: whole-scene reconstruct on synthetic 4096^2 and 16384^2 GeoTIFFs.

For each size a fresh subprocess runs ``reconstruct`` + ``to_gpkg`` and reports Mpx/s, the time split
(read, model, post, write), the non-model share and its peak RSS; then onnxruntime and eager torch run
the same model on the same tiles, side by side (torch only when importable).

Models (``--model``):

* ``tiny`` (default when torch and ``mlsbrn_train`` import): an *untrained* MLS-BRN with the tiny
  backbone, exported to ONNX here by ``mlsbrn_train.export.export_model``. Untrained, so its detections
  are noise, but its compute per tile is the real network's at that size, and its ~100 detections per
  tile exercise the post-processing harder than real imagery does.
  Its masks are speckled noise, far costlier to trace than a trained model's smooth masks, and at the
  model's score threshold it keeps ~75 detections per 256^2 tile (real imagery: 5-20); use
  ``--score-threshold 0.56`` for a realistic count (~12 per tile).
* ``fixture``: the test fixture graph (one constant building per tile, no compute): isolates the
  non-model cost and the memory scaling.
* a path to any mlsbrn ``.onnx``.

Scenes: a 2048^2 block rendered by the project's generator, repeated by windows into the large GeoTIFF
(deflate, tiled), with the generator's view tags. Expect about 5 us/px of model time for ``tiny`` on
two CPU cores (16384^2 takes about half an hour there); ``--sizes`` chooses the sizes.

    python benchmarks/bench_pipeline.py [--sizes 4096,16384] [--model tiny|fixture|M.onnx] [--checkpoint M.pt] [--baseline OLD.onnx] [--threads N]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
GSD_M = 0.5  # of the benchmark scenes, m/px


def _have_torch() -> bool:
    try:
        import mlsbrn_train  # noqa: F401
        import torch  # noqa: F401
    except Exception:
        return False
    return True


def make_model(kind: str, work: Path) -> Path:
    if kind not in ("tiny", "fixture"):
        return Path(kind)
    out = work / f"bench_{kind}.onnx"
    if out.exists():
        return out
    if kind == "fixture":
        sys.path.insert(0, str(ROOT / "tests" / "core"))
        from _scenes import fixture_onnx

        from mlsbrn_geo.contract import ModelMetadata

        meta = ModelMetadata("fixture", "0.0", tile_size=256, gsd_m=0.5, mask_size=28, max_building_px=64)
        return fixture_onnx(out, meta)
    import torch
    from mlsbrn_train.config import DataConfig, ModelConfig, TrainConfig
    from mlsbrn_train.export import export_model
    from mlsbrn_train.model import build_model

    torch.manual_seed(0)
    cfg = TrainConfig(model=ModelConfig(backbone="tiny", fpn_channels=32), data=DataConfig(tile_size=256))
    model = build_model(cfg.model, gsd_m=0.5)
    export_model(model, cfg, out)
    torch.save(model.state_dict(), work / "bench_tiny.pt")
    return out


def make_scene(size: int, work: Path) -> Path:
    import rasterio
    from rasterio.windows import Window

    from mlsbrn_geo.synthetic import SceneSpec, render_scene

    out = work / f"scene_{size}.tif"
    if out.exists():
        return out
    block = 2048
    scene = render_scene(SceneSpec(size=block, seed=1, style="midrise", gsd_m=GSD_M, off_nadir_deg=20.0))
    img = np.ascontiguousarray(np.transpose(scene.image, (2, 0, 1)))
    t = scene.transform
    prof = dict(
        driver="GTiff",
        width=size,
        height=size,
        count=3,
        dtype="uint8",
        crs=scene.crs,
        transform=t,
        tiled=True,
        blockxsize=512,
        blockysize=512,
        compress="deflate",
    )
    tmp = out.with_suffix(".part.tif")
    with rasterio.open(tmp, "w", **prof) as ds:
        for r in range(0, size, block):
            for c in range(0, size, block):
                h, w = min(block, size - r), min(block, size - c)
                ds.write(img[:, :h, :w], window=Window(c, r, w, h))
        ds.update_tags(
            off_nadir_deg=str(scene.view.off_nadir_deg), sensor_azimuth_deg=str(scene.sensor_azimuth_deg)
        )
    os.replace(tmp, out)
    return out


def child(args: argparse.Namespace) -> None:
    """One measurement in a fresh process: reconstruct + write, timings and peak RSS."""
    from mlsbrn_geo.api import reconstruct

    t0 = time.perf_counter()
    res = reconstruct(
        args.image,
        args.model_path,
        threads=args.threads,
        tile_overlap_px=args.overlap,
        score_threshold=args.score_threshold,
    )
    t1 = time.perf_counter()
    out = Path(args.work) / f"out_{Path(args.image).stem}.gpkg"
    res.to_gpkg(out, overwrite=True)
    t2 = time.perf_counter()
    tm = res.run["timings"]
    w, h = res.run["image_size"]
    total = t2 - t0
    split = {"read": tm["read"], "model": tm["model"], "post": tm["post"], "write": t2 - t1}
    rec = {
        "size": w,
        "mpx": w * h / 1e6,
        "tiles": res.run["tiles"],
        "buildings": len(res.buildings),
        "detections_kept_per_tile": res.run["detections_kept"] / max(1, res.run["tiles"]),
        "total_s": total,
        "mpx_per_s": w * h / 1e6 / total,
        "split_s": split,
        "other_s": total - sum(split.values()),
        "non_model_share": 1.0 - split["model"] / total,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "model": res.run["model_name"] + " " + res.run["model_version"],
    }
    print("RESULT " + json.dumps(rec))


def _torch_model(kind: str, model_path: Path, checkpoint: str | None, tile: int):
    """The eager torch twin of the benchmarked ONNX model, or None (no torch / no checkpoint)."""
    if not _have_torch() or (kind != "tiny" and not checkpoint):
        return None
    import torch

    if checkpoint:  # a trained checkpoint, with the per-tile limits its export at ``tile`` has
        from mlsbrn_train.checkpoints import load_model
        from mlsbrn_train.export import scale_limits_to_tile

        loaded = load_model(checkpoint)
        scale_limits_to_tile(loaded.model, (tile / loaded.config.data.tile_size) ** 2)
        return loaded.model.eval()
    from mlsbrn_train.config import ModelConfig
    from mlsbrn_train.model import build_model

    model = build_model(ModelConfig(backbone="tiny", fpn_channels=32), gsd_m=0.5)
    model.load_state_dict(torch.load(model_path.with_suffix(".pt")))
    return model.eval()


def ort_vs_torch(
    model_path: Path, kind: str, image: Path, n_tiles: int, threads: int | None, checkpoint: str | None = None
) -> dict:
    """Per-tile inference time of onnxruntime and eager torch on the same tiles of ``image``."""
    import rasterio
    from rasterio.windows import Window

    from mlsbrn_geo.model import OnnxModel

    om = OnnxModel(model_path, threads=threads)
    ts = om.metadata.tile_size
    tiles = []
    with rasterio.open(image) as ds:
        per_row = max(1, ds.width // ts)
        for i in range(n_tiles):
            r, c = divmod(i % (per_row * max(1, ds.height // ts)), per_row)
            tiles.append(ds.read(window=Window(c * ts, r * ts, ts, ts)).astype(np.float32))
    om.predict(tiles[0])
    t = time.perf_counter()
    k_ort = [len(om.predict(x)) for x in tiles]
    ort_ms = (time.perf_counter() - t) / n_tiles * 1000
    out = {"onnxruntime_ms_per_tile": ort_ms, "detections_per_tile": float(np.mean(k_ort)), "tile": ts}
    model = _torch_model(kind, model_path, checkpoint, ts)
    if model is None:
        out["torch_ms_per_tile"] = None
        out["torch_note"] = (
            "eager torch needs torch and the tiny model built here or --checkpoint of the ONNX"
        )
        return out
    import torch

    if threads:
        torch.set_num_threads(threads)
    with torch.no_grad():
        model(torch.from_numpy(tiles[0])[None])
        t = time.perf_counter()
        k_t = [len(model(torch.from_numpy(x)[None])[0]["boxes"]) for x in tiles]
    out["torch_ms_per_tile"] = (time.perf_counter() - t) / n_tiles * 1000
    out["torch_detections_per_tile"] = float(np.mean(k_t))
    return out


def run_sizes(model_path: Path, work: Path, args: argparse.Namespace) -> list:
    """Reconstruct + write each ``--sizes`` scene with ``model_path``, each in a fresh process."""
    results = []
    for size in [int(s) for s in args.sizes.split(",")]:
        t = time.perf_counter()
        image = make_scene(size, work)
        print(f"scene {size}^2 ready ({time.perf_counter() - t:.0f} s): {image}")
        cmd = [
            sys.executable,
            __file__,
            "--child",
            "--image",
            str(image),
            "--model-path",
            str(model_path),
            "--work",
            str(work),
        ]
        if args.threads:
            cmd += ["--threads", str(args.threads)]
        if args.overlap is not None:
            cmd += ["--overlap", str(args.overlap)]
        if args.score_threshold is not None:
            cmd += ["--score-threshold", str(args.score_threshold)]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
        if proc.returncode != 0 or not line:
            print(proc.stderr[-2000:], file=sys.stderr)
            raise SystemExit(1)
        rec = json.loads(line[0][7:])
        rec["km2_per_min"] = rec["mpx"] * GSD_M**2 / (rec["total_s"] / 60.0)
        results.append(rec)
        s = rec["split_s"]
        print(
            f"{rec['model']}: {size:>6}^2 {rec['mpx']:7.1f} Mpx {rec['tiles']:6d} tiles {rec['buildings']:7d} "
            f"buildings ({rec['detections_kept_per_tile']:.0f} detections/tile) | "
            f"{rec['total_s']:8.1f} s {rec['mpx_per_s']:6.2f} Mpx/s {rec['km2_per_min']:6.2f} km^2/min | "
            f"read {s['read']:.1f} model {s['model']:.1f} "
            f"post {s['post']:.1f} write {s['write']:.1f} s | non-model {100 * rec['non_model_share']:.1f} % | "
            f"peak RSS {rec['peak_rss_mb']:.0f} MB"
        )
    return results


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="4096,16384")
    ap.add_argument(
        "--model", default="auto", help="tiny | fixture | PATH.onnx | auto (tiny if torch imports)"
    )
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--overlap", type=int, default=None, help="tile overlap, model px (default: the model's)")
    ap.add_argument(
        "--work", default=None, help="folder for scenes, models, outputs (default: a temp folder)"
    )
    ap.add_argument(
        "--compare-tiles", type=int, default=8, help="tiles for the onnxruntime / torch comparison"
    )
    ap.add_argument(
        "--checkpoint", default=None, help="training checkpoint (.pt) of --model PATH.onnx, for eager torch"
    )
    ap.add_argument("--score-threshold", type=float, default=None, help="default: the model's")
    ap.add_argument(
        "--baseline",
        default=None,
        help="another .onnx run on the same scenes in the same run, each at its own default settings; "
        "prints the area-rate ratio",
    )
    ap.add_argument("--json", default=None, help="also write the results to this JSON file")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--image", help=argparse.SUPPRESS)
    ap.add_argument("--model-path", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        child(args)
        return 0
    work = Path(args.work or tempfile.mkdtemp(prefix="mlsbrn-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    kind = args.model if args.model != "auto" else ("tiny" if _have_torch() else "fixture")
    model_path = make_model(kind, work)
    print(f"model: {kind} ({model_path})" + (" - untrained network, real compute" if kind == "tiny" else ""))
    results = run_sizes(model_path, work, args)
    summary = {"model_kind": kind, "model": str(model_path), "cpu_count": os.cpu_count(), "results": results}
    if args.baseline:
        base = run_sizes(Path(args.baseline), work, args)
        summary["baseline"] = {"model": args.baseline, "results": base}
        for new, old in zip(results, base):
            ratio = new["km2_per_min"] / old["km2_per_min"]
            print(
                f"{new['size']}^2 at {GSD_M} m: {new['model']} {new['km2_per_min']:.2f} km^2/min vs "
                f"{old['model']} {old['km2_per_min']:.2f} km^2/min: x{ratio:.2f}"
            )
    if len(results) >= 2:
        summary["rss_ratio_largest_vs_smallest"] = results[-1]["peak_rss_mb"] / results[0]["peak_rss_mb"]
        print(
            f"peak RSS {results[-1]['size']}^2 / {results[0]['size']}^2 = {summary['rss_ratio_largest_vs_smallest']:.2f}"
        )
    cmp_ = ort_vs_torch(
        model_path,
        kind,
        make_scene(int(args.sizes.split(",")[0]), work),
        args.compare_tiles,
        args.threads,
        args.checkpoint,
    )
    summary["ort_vs_torch"] = cmp_
    tms = cmp_["torch_ms_per_tile"]
    print(
        f"same model, same {cmp_['tile']}^2 tiles: onnxruntime {cmp_['onnxruntime_ms_per_tile']:.0f} ms/tile | "
        f"eager torch {f'{tms:.0f} ms/tile' if tms is not None else 'n/a (' + cmp_['torch_note'] + ')'}"
    )
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
