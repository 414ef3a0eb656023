"""Tile plan, serialisable jobs and the seam merge (each building once and whole)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import shapely
from _scenes import Oracle, match_ious, write_scene
from shapely.geometry import box

from mlsbrn_geo.api import reconstruct
from mlsbrn_geo.raster import RasterSource
from mlsbrn_geo.tiling import (
    PostParams,
    Space,
    TileBuildings,
    TileJob,
    image_angles,
    merge_tiles,
    plan_tiles,
    run_tile,
)


@pytest.mark.parametrize(
    "w,h,tile,ov,scale",
    [
        (1000, 700, 128, 48, (1.0, 1.0)),
        (300, 300, 256, 64, (2.0, 2.0)),
        (513, 129, 64, 16, (0.5, 0.75)),
        (50, 40, 128, 32, (1.0, 1.0)),
    ],
)
def test_plan_covers_and_cores_partition(w, h, tile, ov, scale):
    plan = plan_tiles(w, h, tile, ov, scale)
    cover = shapely.union_all(
        [box(j.window[0], j.window[1], j.window[0] + j.window[2], j.window[1] + j.window[3]) for j in plan]
    )
    assert cover.equals(box(0, 0, w, h))
    cores = [box(*j.core) for j in plan]
    assert abs(sum(c.area for c in cores) - w * h) < 1e-6
    assert shapely.union_all(cores).equals(box(0, 0, w, h))
    for j in plan:
        x0, y0, ww, hh = j.window
        assert 0 <= x0 and x0 + ww <= w and 0 <= y0 and y0 + hh <= h
        assert j.out_shape[0] <= tile and j.out_shape[1] <= tile
        # core lies inside the window, at least overlap/2 model px from inner edges
        cx0, cy0, cx1, cy1 = j.core
        assert x0 <= cx0 < cx1 <= x0 + ww and y0 <= cy0 < cy1 <= y0 + hh
        if not j.edges[0]:
            assert cx0 - x0 >= ov / 2 * scale[0] - 1
        if not j.edges[2]:
            assert x0 + ww - cx1 >= ov / 2 * scale[0] - 1


def test_plan_rejects_overlap_too_big():
    with pytest.raises(ValueError, match="half the tile"):
        plan_tiles(500, 500, 128, 100)


def test_jobs_and_results_serialise(tmp_path):
    truth = write_scene(tmp_path / "a.tif", size=300, n=3)
    plan = plan_tiles(300, 300, 128, 48)
    oracle = Oracle(truth, tile_size=128, max_building_px=48)
    with RasterSource(truth.path) as src:
        for job in plan:
            job2 = TileJob.from_dict(json.loads(json.dumps(job.to_dict())))
            assert job2 == job
            r = run_tile(src, oracle, job2, PostParams())
            r2 = TileBuildings.from_dict(json.loads(json.dumps(r.to_dict())))
            assert len(r2) == len(r)
            for a, b in zip(r.footprints, r2.footprints):
                assert a.equals(b)
            assert np.allclose(r.heights, r2.heights)


POSITIONS = (
    [(x, 150) for x in range(56, 136, 4)]
    + [(150, y) for y in range(60, 136, 8)]
    + [(d, d) for d in range(64, 132, 6)]
)


@pytest.mark.parametrize("x,y", POSITIONS)
def test_building_straddling_seams_comes_out_once_and_whole(tmp_path, x, y):
    # tile 128 px, overlap 48: tile edges at 80 / 128, core boundary at 104 (both axes)
    foot = box(x, y, x + 30, y + 22)
    truth = write_scene(
        tmp_path / "a.tif", size=256, footprints_px=[foot], heights=[10.0], off_nadir_deg=20.0
    )
    res = reconstruct(truth.path, Oracle(truth, tile_size=128, max_building_px=48), min_area_m2=1.0)
    assert res.run["tiles"] == 9
    assert len(res.buildings) == 1
    iou = match_ious(res.buildings.geometry, truth.footprints_map(), res.buildings.crs, res.metric_crs)
    assert iou[0] > 0.95
    assert abs(res.buildings["height_m"].iloc[0] - 10.0) < 0.1


def test_many_buildings_across_seams(tmp_path):
    truth = write_scene(tmp_path / "a.tif", size=700, n=40, building_m=(12.0, 20.0), seed=11)
    res = reconstruct(truth.path, Oracle(truth, tile_size=128, max_building_px=64), min_area_m2=1.0)
    assert len(res.buildings) == len(truth.footprints_px)
    ious = match_ious(res.buildings.geometry, truth.footprints_map(), res.buildings.crs, res.metric_crs)
    assert ious.min() > 0.95


def _tile(index, footprints, scores, heights, roofs=None, offset=0.0):
    """A source-space tile result with one constant offset per building."""
    n = len(footprints)
    return TileBuildings(
        index=index,
        footprints=list(footprints),
        roofs=list(roofs if roofs is not None else footprints),
        scores=np.asarray(scores, dtype=float),
        heights=np.asarray(heights, dtype=float),
        offsets_model=np.full((n, 2), offset),
        offsets_src=np.full((n, 2), offset),
    )


def test_merge_suppresses_cross_tile_duplicates_only():
    a = _tile(
        0, [box(0, 0, 10, 10), box(11, 0, 20, 10)], [0.9, 0.8], [5.0, 6.0], roofs=[box(0, 0, 10, 10)] * 2
    )
    b = _tile(1, [box(0.5, 0, 10, 10.5)], [0.95], [7.0], roofs=[box(0, 0, 10, 10)])
    m = merge_tiles([a, b])
    assert len(m) == len(m.footprints) == 2
    assert sorted(m.heights.tolist()) == [6.0, 7.0]  # the higher-scored duplicate wins


def test_run_job_from_plain_data_matches_in_process(tmp_path):
    pytest.importorskip("onnx")
    from dataclasses import asdict

    from _scenes import fixture_onnx

    from mlsbrn_geo.model import OnnxModel
    from mlsbrn_geo.tiling import run_job

    truth = write_scene(tmp_path / "a.tif", size=300, n=2, dtype="uint16")
    model = fixture_onnx(tmp_path / "m.onnx")
    plan = plan_tiles(300, 300, 128, 48)
    job = plan.jobs[4]
    remote = TileBuildings.from_dict(
        json.loads(json.dumps(run_job(str(truth.path), str(model), job.to_dict(), asdict(PostParams()))))
    )
    with RasterSource(truth.path) as src:
        local = run_tile(src, OnnxModel(model), job, PostParams())
    assert len(remote) == len(local) == 1
    assert remote.footprints[0].equals(local.footprints[0])


def test_finalise_tile_maps_regularises_and_filters(tmp_path):
    from mlsbrn_geo.buildings import BuildingOptions, WorkFrame, finalise_tile
    from mlsbrn_geo.vectorize import pixel_to_map

    truth = write_scene(tmp_path / "a.tif", size=256, n=2)
    ragged = shapely.Polygon([(10, 10), (40, 10.3), (40.2, 30), (25, 29.7), (10, 30)])
    speck = box(100, 100, 102, 102)  # 4 px at 0.5 m: 1 m2, below min_area_m2
    r = _tile(3, [ragged, speck], [0.9, 0.8], [5.0, 6.0], offset=1.0)
    with RasterSource(truth.path) as src:
        frame = WorkFrame.of(src, 0.5)
        before = r
        r = finalise_tile(r, frame, BuildingOptions("right_angles", 1.0, 10.0))
        assert before.space is Space.SOURCE and len(before) == 2  # a new record: the input is kept
        assert r.space is Space.WORK and len(r) == 1 and r.heights.tolist() == [5.0]
        assert r.reg_status == ["regularised"]
        expected = pixel_to_map([ragged], src.transform)[0]
        assert r.roofs[0].equals(expected)  # roofs mapped, not regularised
        assert shapely.get_num_coordinates(r.footprints[0]) == 5  # a rectangle
        assert r.footprints[0].intersection(expected).area / expected.area > 0.95
        assert np.allclose(r.anchors_px, [[ragged.centroid.x, ragged.centroid.y]])
        again = finalise_tile(r, frame, BuildingOptions("right_angles", 1.0, 10.0))
        assert again is r and len(r) == 1  # idempotent
    back = TileBuildings.from_dict(json.loads(json.dumps(r.to_dict())))
    assert back.space is Space.WORK and back.reg_status == r.reg_status
    assert np.allclose(back.anchors_px, r.anchors_px)
    src_space = _tile(4, [box(0, 0, 10, 10)], [0.9], [5.0])
    with pytest.raises(ValueError, match="different spaces"):
        merge_tiles([r, src_space])


def _tile_angles(index, angle_deg, offsets, tan=0.3, skipped=False):
    rad = math.radians(angle_deg)
    off = np.asarray(offsets, dtype=np.float64).reshape(-1, 2)
    return TileBuildings(
        index=index,
        offsets_model=off,
        off_nadir_tan=tan,
        offset_angle_sincos=(math.sin(rad), math.cos(rad)),
        n_detections=len(off),
        skipped=skipped,
    )


def test_image_angles_weight_tiles_by_their_offset_length():
    # many low buildings that lean 1 px one way, three tall ones leaning 30 px at 90 deg to them
    low = _tile_angles(0, 0.0, [[1.0, 0.0]] * 20, tan=0.1)
    tall = _tile_angles(1, 90.0, [[0.0, 30.0]] * 3, tan=0.5)
    t, (s, c) = image_angles([low, tall])
    assert math.degrees(math.atan2(s, c)) == pytest.approx(math.degrees(math.atan2(90, 20)), abs=0.01)
    assert t == pytest.approx((0.1 * 20 + 0.5 * 90) / 110)
    # offsets all zero: the detection counts weigh; skipped tiles and tiles without a prediction are out
    z1, z2 = _tile_angles(0, 0.0, [[0, 0]] * 3), _tile_angles(1, 90.0, [[0, 0]])
    gone = _tile_angles(2, 180.0, [[50.0, 0.0]], skipped=True)
    nan = _tile_angles(3, 180.0, [[50.0, 0.0]], tan=float("nan"))
    _, (s, c) = image_angles([z1, z2, gone, nan])
    assert (s, c) == pytest.approx((0.25, 0.75))
    assert all(math.isnan(v) for v in (image_angles([gone])[0], *image_angles([])[1]))
