"""Benchmark of the synthetic generator: speed (Mpx/s) and peak memory of large windowed scenes, and
the time of one 1024 x 1024 tile with labels on one core.

Each measurement runs in a fresh subprocess (peak RSS = ``ru_maxrss`` of that process), so the sizes
do not share memory. Usage::

    python benchmarks/bench_synth.py                 # 4096^2 and 16384^2 (windowed), tiles
    python benchmarks/bench_synth.py --sizes 4096 8192 --tiles 20 --style highrise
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


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def child_large(size: int, style: str, block: int, seed: int) -> dict:
    from mlsbrn_geo.synthetic import SceneSpec, render_large

    spec = SceneSpec(size=size, seed=seed, style=style, gsd_m=0.5, off_nadir_deg=25.0)
    with tempfile.TemporaryDirectory() as tmp:
        base = _peak_rss_mb()
        t0 = time.perf_counter()
        c0 = time.process_time()
        scene = render_large(spec, Path(tmp) / "big.tif", block=block)
        wall = time.perf_counter() - t0
        cpu = time.process_time() - c0
        file_mb = (Path(tmp) / "big.tif").stat().st_size / 1e6
    return {
        "size": size,
        "buildings": len(scene.buildings),
        "wall_s": wall,
        "cpu_s": cpu,
        "mpx_per_s": size * size / 1e6 / wall,
        "peak_rss_mb": _peak_rss_mb(),
        "rss_after_imports_mb": base,
        "file_mb": file_mb,
    }


def child_tiles(n: int, seed: int) -> dict:
    import numpy as np

    from mlsbrn_geo.synthetic import STYLES, SceneSpec, render_scene

    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # one core
    render_scene(SceneSpec(size=256, seed=0))  # warm-up (imports, noise pool)
    walls, cpus, counts = [], [], []
    for i in range(n):
        spec = SceneSpec(
            size=1024,
            seed=seed + i,
            style=STYLES[i % len(STYLES)],
            gsd_m=0.3 + 0.7 * ((i * 7) % 10) / 9,
            off_nadir_deg=float((i * 13) % 46),
        )
        t0, c0 = time.perf_counter(), time.process_time()
        scene = render_scene(spec)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
        counts.append(len(scene.buildings))
    return {
        "n": n,
        "wall_mean_s": float(np.mean(walls)),
        "wall_median_s": float(np.median(walls)),
        "wall_max_s": float(np.max(walls)),
        "cpu_mean_s": float(np.mean(cpus)),
        "cpu_median_s": float(np.median(cpus)),
        "buildings_mean": float(np.mean(counts)),
    }


def _run_child(args: list) -> dict:
    out = subprocess.run(
        [sys.executable, __file__, "--child", *args], check=True, capture_output=True, text=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[4096, 16384])
    p.add_argument("--style", default="midrise")
    p.add_argument("--block", type=int, default=2048)
    p.add_argument("--tiles", type=int, default=12, help="number of 1024^2 tiles to time (0: skip)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.child:
        kind = a.child[0]
        res = (
            child_large(int(a.child[1]), a.child[2], int(a.child[3]), int(a.child[4]))
            if kind == "large"
            else child_tiles(int(a.child[1]), int(a.child[2]))
        )
        print(json.dumps(res))
        return 0
    print(
        f"synthetic generator benchmark (style {a.style}, gsd 0.5 m, off-nadir 25 deg, block {a.block}); "
        f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}"
    )
    peaks = {}
    for size in a.sizes:
        r = _run_child(["large", str(size), a.style, str(a.block), str(a.seed)])
        peaks[size] = r["peak_rss_mb"]
        print(
            f"{size:>6}^2 windowed: {r['wall_s']:7.1f} s wall ({r['cpu_s']:.1f} s CPU), "
            f"{r['mpx_per_s']:6.2f} Mpx/s, peak RSS {r['peak_rss_mb']:7.1f} MB "
            f"(after imports {r['rss_after_imports_mb']:.0f} MB), {r['buildings']} buildings, "
            f"GeoTIFF {r['file_mb']:.0f} MB",
            flush=True,
        )
    if len(peaks) >= 2:
        small, large = min(peaks), max(peaks)
        ratio = peaks[large] / peaks[small]
        print(
            f"peak memory ratio {large}^2 / {small}^2: {ratio:.2f} (target <= 1.5: {'ok' if ratio <= 1.5 else 'FAIL'})"
        )
    if a.tiles:
        r = _run_child(["tiles", str(a.tiles), str(a.seed)])
        print(
            f"1024^2 tile with labels, one core ({r['n']} tiles, all styles, gsd 0.3-1.0, off-nadir 0-45): "
            f"wall mean {r['wall_mean_s']:.3f} s / median {r['wall_median_s']:.3f} s / max {r['wall_max_s']:.3f} s; "
            f"CPU mean {r['cpu_mean_s']:.3f} s / median {r['cpu_median_s']:.3f} s; "
            f"{r['buildings_mean']:.0f} buildings per tile (target < 0.2 s)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
