"""reconstruct_many benchmark: 1 vs 2 local Dask workers on one VRT mosaic, and memory per worker for 2 vs 8 scenes.

The mosaic is four GeoTIFFs (each a block rendered by the project's generator) joined by a VRT,
``--size`` px on a side (the issue's case: 4096). Printed:

* single-process ``reconstruct`` of the mosaic and ``reconstruct_many`` on 1 and 2 worker processes:
  seconds (cluster start not included), the time ratio 1 / 2 workers, and whether the buildings are the
  same as the single process's (one-to-one, IoU > 0.99, same heights);
* the peak RSS of each worker process (``VmHWM`` read in the worker, and psutil's current RSS) for
  ``--scenes`` separate scenes (default 2 and 8) on 2 workers: it does not grow with the number of inputs.

``--model fixture`` is the test fixture graph (one constant building per tile, no compute): the
distribution overhead without the model's cost (on a busy 2-core machine the default model at 4096^2
takes an hour per run).

    python benchmarks/bench_distributed.py [--size 4096] [--model M.onnx|fixture] [--tta 1] [--scenes 2,8] [--skip-mosaic]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

GSD_M = 0.5


def render_block(size: int, seed: int = 1):
    """(image [3, H, W] uint8, CRS, transform, tags) of one scene from the generator."""
    from mlsbrn_geo.synthetic import SceneSpec, render_scene

    scene = render_scene(SceneSpec(size=size, seed=seed, style="midrise", gsd_m=GSD_M, off_nadir_deg=20.0))
    img = np.ascontiguousarray(np.transpose(scene.image, (2, 0, 1)))
    tags = dict(off_nadir_deg=str(scene.view.off_nadir_deg), sensor_azimuth_deg=str(scene.sensor_azimuth_deg))
    return img, scene.crs, scene.transform, tags


def write_tif(path: Path, img: np.ndarray, crs, transform, tags) -> Path:
    from mlsbrn_geo.raster import write_rgb_geotiff

    opts = dict(tiled=True, blockxsize=256, blockysize=256, compress="deflate")
    return write_rgb_geotiff(path, img, crs, transform, tags=tags, **opts)


def make_mosaic(size: int, work: Path) -> Path:
    """Four ``size / 2`` GeoTIFFs side by side (2 x 2), joined by ``gdalbuildvrt``."""
    from affine import Affine

    half = size // 2
    img, crs, t, _ = render_block(half)
    parts = []
    for i, (col, row) in enumerate([(0, 0), (1, 0), (0, 1), (1, 1)]):
        shifted = t * Affine.translation(col * half, row * half)
        parts.append(str(write_tif(work / f"part{i}.tif", img, crs, shifted, {})))
    vrt = work / "mosaic.vrt"
    subprocess.run(["gdalbuildvrt", "-q", str(vrt), *parts], check=True)
    return vrt


def same_buildings(gpkg: Path, ref) -> str:
    import geopandas as gpd
    import shapely

    got = gpd.read_file(gpkg, layer="buildings")
    if len(got) != len(ref):
        return f"NO ({len(got)} vs {len(ref)} buildings)"
    if not len(ref):
        return "yes (no buildings)"
    tree = shapely.STRtree(np.asarray(got.geometry))
    worst, heights, used = 1.0, 0.0, set()
    for g, h in zip(ref.geometry, ref["height_m"]):
        cands = tree.query(g)
        ious = [
            shapely.area(shapely.intersection(g, got.geometry.iloc[k]))
            / shapely.area(shapely.union(g, got.geometry.iloc[k]))
            for k in cands
        ]
        k = int(cands[int(np.argmax(ious))]) if len(cands) else -1
        worst = min(worst, max(ious) if ious else 0.0)
        heights = max(heights, abs(float(got["height_m"].iloc[k]) - float(h)) if k >= 0 else np.inf)
        used.add(k)
    ok = worst > 0.99 and heights < 1e-6 and len(used) == len(ref)
    return f"{'yes' if ok else 'NO'} ({len(ref)} buildings, min IoU {worst:.4f}, max |dh| {heights:.2g} m)"


def worker_memory() -> dict:
    """(In a worker) its peak RSS (Linux ``VmHWM``: this process image's high-water mark, MB) and its
    current RSS (psutil). Not ``ru_maxrss``: a worker spawned by a nanny in a big client process
    inherits the client's high-water mark there."""
    import psutil

    peak = float("nan")
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                peak = int(line.split()[1]) / 1024
    except OSError:
        pass
    return {"peak_mb": peak, "rss_mb": psutil.Process().memory_info().rss / 2**20}


def run_many(inputs, out: Path, workers: int, model, tta: int):
    """(seconds, ManyResult, per-worker memory) of reconstruct_many on a fresh LocalCluster."""
    import distributed

    from mlsbrn_geo.distributed import reconstruct_many

    cluster = distributed.LocalCluster(
        n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None
    )
    client = distributed.Client(cluster)
    try:
        client.wait_for_workers(workers)
        t0 = time.perf_counter()
        res = reconstruct_many(inputs, out, model=model, scheduler=client, tta=tta, merged=False)
        seconds = time.perf_counter() - t0
        mem = client.run(worker_memory)
    finally:
        client.close()
        cluster.close()
    return seconds, res, mem


def _mem_text(mem: dict) -> str:
    return ", ".join(f"peak {m['peak_mb']:.0f} MB (now {m['rss_mb']:.0f})" for m in mem.values())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=4096, help="mosaic side, px (four GeoTIFFs of size/2)")
    ap.add_argument("--model", default=None, help="ONNX model or 'fixture' (default: the embedded default)")
    ap.add_argument("--tta", type=int, default=1)
    ap.add_argument("--scenes", default="2,8", help="scene counts for the memory check")
    ap.add_argument("--scene-size", type=int, default=1024)
    ap.add_argument("--skip-mosaic", action="store_true", help="only the memory check")
    args = ap.parse_args(argv)
    from mlsbrn_geo.api import reconstruct

    with tempfile.TemporaryDirectory(prefix="bench_distributed_") as tmp:
        work = Path(tmp)
        if args.model == "fixture":
            from bench_pipeline import make_model

            args.model = str(make_model("fixture", work))
        if not args.skip_mosaic:
            vrt = make_mosaic(args.size, work)
            t0 = time.perf_counter()
            single = reconstruct(vrt, args.model, tta=args.tta)
            t_single = time.perf_counter() - t0
            print(
                f"mosaic {args.size}^2 (4 GeoTIFFs + VRT), {single.run['tiles']} tiles, {len(single.buildings)} buildings"
            )
            print(f"  single process reconstruct: {t_single:.1f} s")
            times = {}
            for n in (1, 2):
                times[n], res, mem = run_many([vrt], work / f"out_{n}", n, args.model, args.tta)
                same = same_buildings(res.outputs["mosaic"], single.buildings)
                print(
                    f"  reconstruct_many {n} worker(s): {times[n]:.1f} s; same as single: {same}; workers: {_mem_text(mem)}"
                )
            print(f"  time ratio 1 / 2 workers: {times[1] / times[2]:.2f}")
        img, crs, t, tags = render_block(args.scene_size, seed=3)
        for count in (int(c) for c in args.scenes.split(",")):
            folder = work / f"scenes_{count}"
            folder.mkdir()
            for i in range(count):
                write_tif(folder / f"scene{i:02d}.tif", img, crs, t, tags)
            seconds, res, mem = run_many([folder], work / f"many_{count}", 2, args.model, args.tta)
            print(
                f"{count} scenes of {args.scene_size}^2 on 2 workers: {res.tiles} tiles, {seconds:.1f} s; workers: {_mem_text(mem)}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
