"""reconstruct_many on a Dask LocalCluster of 2 worker processes: the same buildings as one process for a
mosaic of four GeoTIFFs joined by a VRT, with a worker killed mid-run, and resumed after a cancel.

The predictor is the ground-truth oracle of ``_scenes.py`` (cheap; it pickles, so Dask scatters it to the
workers); :class:`CountingOracle` leaves one file per model call so that the test can count the calls the
worker processes made. The mosaic is the issue's 4096 x 4096 (four 2048 x 2048 GeoTIFFs); the same
mosaic with the real model runs in ``benchmarks/bench_distributed.py``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import geopandas as gpd
import numpy as np
import pytest
import rasterio
import shapely
from _scenes import Oracle, fixture_onnx, write_scene
from rasterio.windows import Window

from mlsbrn_geo.api import reconstruct
from mlsbrn_geo.errors import Cancelled, MlsbrnError
from mlsbrn_geo.progress import CancelToken

distributed = pytest.importorskip("distributed")
from mlsbrn_geo.distributed import MANIFEST_NAME, find_inputs, reconstruct_many  # noqa: E402

pytestmark = pytest.mark.slow
ORACLE = dict(tile_size=512, max_building_px=64)


class CountingOracle(Oracle):
    """The oracle, leaving a file in ``calls_dir`` per call and taking ``delay_s`` per call."""

    def __init__(self, truth, calls_dir: Path, delay_s: float = 0.0, **kw):
        super().__init__(truth, **kw)
        self.calls_dir, self.delay_s = Path(calls_dir), float(delay_s)

    def predict(self, image, job):
        (self.calls_dir / f"{job.index}-{uuid.uuid4().hex}").touch()
        time.sleep(self.delay_s)
        return super().predict(image, job)


def models_opened() -> int:
    """(In a worker) how many models this worker process has opened and keeps."""
    import mlsbrn_geo.distributed

    return len(mlsbrn_geo.distributed._WORKER_MODELS)


def calls(folder: Path) -> int:
    return len(list(Path(folder).iterdir()))


def write_mosaic(tmp: Path, size: int = 4096):
    """A scene cut into four GeoTIFFs (2 x 2) and joined again by ``gdalbuildvrt``: (truth, VRT path)."""
    truth = write_scene(tmp / "whole.tif", size=size, n=48, tags=False, seed=7)
    half = size // 2
    parts = []
    with rasterio.open(truth.path) as ds:
        for i, (col, row) in enumerate([(0, 0), (half, 0), (0, half), (half, half)]):
            w = Window(col, row, half, half)
            prof = dict(ds.profile, width=half, height=half, transform=ds.window_transform(w))
            part = tmp / "parts" / f"part{i}.tif"
            part.parent.mkdir(exist_ok=True)
            with rasterio.open(part, "w", **prof) as dst:
                dst.write(ds.read(window=w))
            parts.append(str(part))
    vrt = tmp / "parts" / "mosaic.vrt"
    subprocess.run(["gdalbuildvrt", "-q", str(vrt), *parts], check=True)
    return truth, vrt


@pytest.fixture(scope="module")
def client():
    cluster = distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    )
    c = distributed.Client(cluster)
    yield c
    c.close()
    cluster.close()


@pytest.fixture(scope="module")
def mosaic(tmp_path_factory):
    """The mosaic and its single-process reconstruction (the reference every test compares with)."""
    tmp = tmp_path_factory.mktemp("mosaic")
    truth, vrt = write_mosaic(tmp)
    single = reconstruct(vrt, Oracle(truth, **ORACLE), tta=1)
    assert len(single.buildings) >= len(truth.footprints_px) - 1  # seams merged (one lies at the edge)
    return truth, vrt, single


def assert_same_buildings(gpkg: Path, single) -> None:
    """One-to-one (IoU > 0.99), the same heights and ids as the single-process run."""
    got = gpd.read_file(gpkg, layer="buildings")
    ref = single.buildings
    assert len(got) == len(ref) > 0
    assert got.crs == ref.crs
    iou = np.array(
        [
            [
                shapely.area(shapely.intersection(a, b)) / shapely.area(shapely.union(a, b))
                for b in got.geometry
            ]
            for a in ref.geometry
        ]
    )
    best = iou.argmax(axis=1)
    assert len(set(best)) == len(ref)  # one-to-one
    assert iou.max(axis=1).min() > 0.99
    assert np.allclose(got["height_m"].to_numpy()[best], ref["height_m"].to_numpy(), atol=1e-6)
    assert sorted(got["id"]) == sorted(ref["id"])


def test_mosaic_identical_to_one_process(tmp_path, client, mosaic):
    truth, vrt, single = mosaic
    seen = []
    res = reconstruct_many(
        [vrt],
        tmp_path / "out",
        model=Oracle(truth, **ORACLE),
        scheduler=client,
        tta=1,
        progress=lambda d, t, m: seen.append((d, t, m)),
    )
    assert find_inputs([vrt.parent]) == find_inputs([vrt])  # a folder with a VRT: the VRT, not its parts
    n = single.run["tiles"]
    assert res.tiles == res.tiles_run == n > 64
    assert_same_buildings(res.outputs["mosaic"], single)
    assert res.buildings == len(single.buildings)
    # progress for the whole run: 0 .. total, buildings so far and an ETA in the message
    assert seen[0][:2] == (0, n) and seen[-1][:2] == (n, n)
    assert f"{len(single.buildings)} buildings" in seen[-1][2] and "ETA" in seen[-1][2]
    merged = gpd.read_file(res.merged, layer="buildings")
    assert len(merged) == len(single.buildings) and set(merged["input"]) == {"mosaic"}


def test_worker_killed_mid_run(tmp_path, client, mosaic):
    truth, vrt, single = mosaic
    (tmp_path / "calls").mkdir()
    oracle = CountingOracle(truth, tmp_path / "calls", delay_s=0.1, **ORACLE)
    pids = sorted(client.run(os.getpid).values())
    killed = []

    def kill_one(done, total, msg):
        if done >= 3 and not killed:
            os.kill(pids[0], signal.SIGKILL)
            killed.append(pids[0])

    res = reconstruct_many([vrt], tmp_path / "out", model=oracle, scheduler=client, tta=1, progress=kill_one)
    assert killed and res.tiles_run == single.run["tiles"]
    assert pids[0] not in client.run(os.getpid).values()  # that worker process is gone
    assert_same_buildings(res.outputs["mosaic"], single)


def test_cancelled_run_resumes_only_missing_tiles(tmp_path, client, mosaic):
    truth, vrt, single = mosaic
    out = tmp_path / "out"
    first, second = tmp_path / "calls1", tmp_path / "calls2"
    first.mkdir(), second.mkdir()
    token = CancelToken()

    def cancel_at_five(done, total, msg):
        if done >= 5:
            token.cancel()

    oracle = CountingOracle(truth, first, delay_s=0.1, **ORACLE)
    with pytest.raises(Cancelled, match="run the same call again to resume"):
        reconstruct_many(
            [vrt], out, model=oracle, scheduler=client, tta=1, progress=cancel_at_five, cancel=token
        )
    manifest = json.loads((out / MANIFEST_NAME).read_text())
    done = len(manifest["inputs"]["mosaic"]["done"])
    n = single.run["tiles"]
    assert 5 <= done < n and calls(first) >= done
    assert not (out / "mosaic.gpkg").exists()  # no output for an unfinished input
    assert not [p for p in out.iterdir() if ".mlsbrn-" in p.name]  # no temporaries left
    res = reconstruct_many([vrt], out, model=CountingOracle(truth, second, **ORACLE), scheduler=client, tta=1)
    assert res.tiles_run == n - done
    assert calls(second) == n - done  # only the missing tiles ran
    assert_same_buildings(res.outputs["mosaic"], single)
    # a third run has nothing to do; other options refuse to mix with this run
    again = reconstruct_many(
        [vrt], out, model=CountingOracle(truth, second, **ORACLE), scheduler=client, tta=1
    )
    assert again.tiles_run == 0 and calls(second) == n - done
    with pytest.raises(MlsbrnError, match="other options"):
        reconstruct_many([vrt], out, model=Oracle(truth, **ORACLE), scheduler=client, tta=1, min_area_m2=50.0)


def test_cli_folder_of_scenes_on_a_scheduler(tmp_path, client, capsys):
    from mlsbrn_geo.cli import main

    scenes = tmp_path / "scenes"
    scenes.mkdir()
    for seed in (1, 2):
        write_scene(scenes / f"s{seed}.tif", size=256, seed=seed)
    model = fixture_onnx(tmp_path / "m.onnx")
    out = tmp_path / "out"
    argv = ["reconstruct-many", str(scenes), "-o", str(out), "--model", str(model), "--tta", "1", "--quiet"]
    assert main([*argv, "--scheduler", client.scheduler.address]) == 0
    assert "from 2 inputs" in capsys.readouterr().out
    for seed in (1, 2):
        ref = reconstruct(scenes / f"s{seed}.tif", model, tta=1)
        got = gpd.read_file(out / f"s{seed}.gpkg", layer="buildings")
        assert len(got) == len(ref.buildings) > 0
        assert sorted(got["id"]) == sorted(ref.buildings["id"])
    merged = gpd.read_file(out / "merged.gpkg", layer="buildings")
    assert sorted(set(merged["input"])) == ["s1", "s2"]
    # each worker opened the ONNX model once and kept it
    opened = client.run(models_opened)
    assert all(n <= 1 for n in opened.values()) and sum(opened.values()) >= 1


def test_bad_inputs_and_missing_dask(tmp_path, monkeypatch, capsys):
    from mlsbrn_geo.cli import main

    (tmp_path / "empty").mkdir()
    with pytest.raises(MlsbrnError, match="holds no GeoTIFF"):
        find_inputs([tmp_path / "empty"])
    with pytest.raises(MlsbrnError, match="does not exist"):
        find_inputs([tmp_path / "nope.tif"])
    monkeypatch.setitem(sys.modules, "distributed", None)  # as if Dask were not installed
    assert main(["reconstruct-many", str(tmp_path / "empty"), "-o", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and 'pip install "mlsbrn-geo[distributed]"' in err[0]
