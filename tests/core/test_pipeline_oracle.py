"""Georeferencing end to end: ground-truth masks through the real post-processing reproduce the truth.

The oracle (see ``_scenes.py``) produces the same per-tile record as the ONNX runner, so these tests run
the exact code path of ``reconstruct``: windows resampled to the model GSD, tile pixels -> source pixels
-> map CRS, seam merge, regularisation, heights and angles.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from _scenes import Oracle, match_ious, write_scene
from shapely.geometry import box

from mlsbrn_geo import view as view_geometry
from mlsbrn_geo.api import reconstruct
from mlsbrn_geo.errors import Cancelled, InputError
from mlsbrn_geo.progress import CancelToken

VARIANTS = {
    "utm_rgb8_same_gsd": dict(crs="EPSG:32650", gsd_m=0.5),
    "utm_finer_gsd": dict(crs="EPSG:32650", gsd_m=0.3, size=600),
    "utm_coarser_gsd": dict(crs="EPSG:32633", gsd_m=0.8, building_m=(24.0, 34.0)),
    "geographic_wgs84": dict(crs="EPSG:4326", gsd_m=0.6),
    "uint16_single_band": dict(crs="EPSG:32650", gsd_m=0.4, dtype="uint16", bands=1),
    "float32_rgb": dict(crs="EPSG:3067", gsd_m=0.5, dtype="float32"),
}


def _check(res, truth, iou_min=0.95, h_tol=0.1):
    b = res.buildings
    assert len(b) == len(truth.footprints_px)
    ious = match_ious(b.geometry, truth.footprints_map(), b.crs, res.metric_crs, truth.crs)
    assert ious.min() > iou_min, ious
    # heights: match each truth building to its prediction by IoU, then compare
    tm = truth.footprints_map()
    pb = b.to_crs(truth.crs).geometry if b.crs is not None else b.geometry
    for g, h in zip(tm, truth.heights):
        k = int(np.argmax([g.intersection(p).area for p in pb]))
        assert abs(b["height_m"].iloc[k] - h) < h_tol
        assert abs(b["height_geom_m"].iloc[k] - h) < h_tol


@pytest.mark.parametrize("name", list(VARIANTS))
def test_truth_reproduced_in_map_coordinates(tmp_path, name):
    truth = write_scene(tmp_path / f"{name}.tif", **VARIANTS[name])
    res = reconstruct(truth.path, Oracle(truth), tolerance_m=0.5, min_area_m2=1.0)
    assert res.buildings.crs == truth.crs
    assert res.angle_source == "metadata"
    _check(res, truth)
    # the view read from the tags agrees with the predicted one
    assert res.run["angle_check"]["offset_angle_diff_deg"] < 1.0
    assert abs(res.run["view_used"]["sensor_azimuth_deg"] - truth.sensor_azimuth_deg) < 0.5
    assert res.roofs["id"].tolist() == res.buildings["id"].tolist()


def test_out_crs_and_roof_offset_footprints(tmp_path):
    truth = write_scene(tmp_path / "a.tif", crs="EPSG:4326", gsd_m=0.5, seed=3)
    res = reconstruct(truth.path, Oracle(truth), footprint_source="roof_offset", out_crs="EPSG:3857")
    assert res.buildings.crs.to_epsg() == 3857
    _check(res, truth)


@pytest.mark.parametrize("crs,gsd", [("EPSG:32650", 0.4), ("EPSG:4326", 0.6), (None, 0.5)])
def test_roof_height_footprints(tmp_path, crs, gsd):
    # roofs moved back by h * tan(off_nadir) / gsd along the view: exact heights -> exact footprints
    truth = write_scene(tmp_path / "a.tif", crs=crs, gsd_m=gsd, seed=4, off_nadir_deg=30.0)
    kw = dict(footprint_source="roof_height", tolerance_m=0.5, min_area_m2=1.0, pixel_coords=crs is None)
    if crs is None:  # no georeference: the view comes from arguments (north assumed up)
        kw.update(angle_mode="metadata", off_nadir_deg=30.0, sensor_azimuth_deg=210.0)
    res = reconstruct(truth.path, Oracle(truth), **kw)
    assert res.run["parameters"]["footprint_source"] == "roof_height"
    _check(res, truth)
    # the offsets written are the geometric ones used for the shift
    assert np.allclose(res.buildings["height_geom_m"], res.buildings["height_m"], rtol=1e-3)


class CrossViewOracle(Oracle):
    """The oracle with every offset wrong by ``cross`` tile pixels across its own direction."""

    cross = 6.0

    def predict(self, image, job):
        det = super().predict(image, job)
        o = det.offsets.astype(np.float64)
        n = np.hypot(o[:, 0], o[:, 1])[:, None].clip(1e-9)
        det.offsets = (o + self.cross * np.stack([-o[:, 1], o[:, 0]], 1) / n).astype(np.float32)
        return det


@pytest.mark.parametrize("name", ["utm_rgb8_same_gsd", "utm_finer_gsd"])
def test_metadata_view_gives_the_offset_direction(tmp_path, name):
    # roof_offset footprints: with the image's view metadata (angle_mode auto) the offsets are projected
    # onto its direction and the cross-view error goes; with predicted angles it stays in the footprints
    truth = write_scene(tmp_path / f"{name}.tif", off_nadir_deg=35.0, **VARIANTS[name])
    kw = dict(footprint_source="roof_offset", tolerance_m=0.5, min_area_m2=1.0)
    res = reconstruct(truth.path, CrossViewOracle(truth), **kw)
    assert res.run["parameters"]["offsets_projected_onto"] == "metadata view"
    _check(res, truth)
    raw = reconstruct(truth.path, CrossViewOracle(truth), angle_mode="predicted", **kw)
    assert raw.run["parameters"]["offsets_projected_onto"] is None
    b = raw.buildings
    ious = match_ious(b.geometry, truth.footprints_map(), b.crs, raw.metric_crs, truth.crs)
    assert ious.max() < 0.95, ious


def test_the_predicted_view_keeps_the_models_own_offsets(tmp_path):
    # a model without PBC heads: its predicted angle comes from its offsets, which the metadata view must
    # not have turned first, or the angle check would always agree with the metadata
    truth = write_scene(tmp_path / "a.tif", off_nadir_deg=35.0, seed=6)
    mods = {"roof_mask": True, "offset": True, "rofe": True, "height": True, "pbc": False}
    res = reconstruct(truth.path, CrossViewOracle(truth, modules=mods), footprint_source="roof_offset")
    assert res.run["parameters"]["offsets_projected_onto"] == "metadata view"
    assert res.run["angle_check"]["offset_angle_diff_deg"] > 3.0, res.run["angle_check"]


def test_roof_height_needs_view_angles(tmp_path):
    truth = write_scene(tmp_path / "a.tif", tags=False, seed=5)
    oracle = Oracle(truth, modules={"pbc": False, "rofe": True, "height": True})
    with pytest.raises(InputError, match="view angles"):
        reconstruct(truth.path, _NoAngles(oracle), footprint_source="roof_height")


class _NoAngles:
    """An oracle whose image angles and offsets are unknown (a model without PBC and no offsets)."""

    def __init__(self, oracle):
        self.metadata, self._o = oracle.metadata, oracle

    def predict(self, image, job):
        d = self._o.predict(image, job)
        d.offsets[:] = 0.0
        return d


def test_predicted_angles_without_metadata(tmp_path):
    truth = write_scene(tmp_path / "a.tif", tags=False, off_nadir_deg=28.0, sensor_azimuth_deg=120.0, seed=5)
    res = reconstruct(truth.path, Oracle(truth))
    assert res.angle_source == "predicted"
    assert abs(res.view.off_nadir_deg - 28.0) < 0.5
    expect = float(view_geometry.offset_angle_from_sensor_azimuth(120.0, tuple(truth.transform)[:6]))
    assert view_geometry.angle_diff_deg(res.view.offset_angle_deg, expect) < 1.0
    _check(res, truth)
    oracle = Oracle(truth)
    with pytest.raises(InputError, match="view metadata"):
        reconstruct(truth.path, oracle, angle_mode="metadata")
    assert oracle.calls == 0  # refused before any tile was computed
    # overrides replace metadata
    res2 = reconstruct(
        truth.path, Oracle(truth), angle_mode="metadata", off_nadir_deg=28.0, sensor_azimuth_deg=120.0
    )
    assert res2.angle_source == "metadata" and res2.run["metadata_view_source"] == "arguments"
    _check(res2, truth)


def test_geometric_height_when_model_has_no_height_head(tmp_path):
    truth = write_scene(tmp_path / "a.tif", seed=2)
    mods = {"roof_mask": True, "offset": True, "rofe": True, "height": False, "pbc": False}
    res = reconstruct(truth.path, Oracle(truth, modules=mods), angle_mode="metadata")
    assert res.buildings["height_pred_m"].isna().all()
    _check(res, truth)


def test_holes_kept(tmp_path):
    from shapely.geometry import Polygon, box

    court = Polygon(box(100, 100, 180, 170).exterior, [box(125, 120, 155, 150).exterior])
    truth = write_scene(tmp_path / "a.tif", footprints_px=[court], heights=[15.0])
    res = reconstruct(truth.path, Oracle(truth), regularise="right_angles", tolerance_m=0.3)
    g = res.buildings.geometry.iloc[0]
    assert len(g.interiors) == 1
    _check(res, truth)


def test_nodata_tiles_skipped_and_buildings_over_nodata_dropped(tmp_path):
    from shapely.geometry import box

    feet = [box(40, 40, 90, 90), box(300, 300, 350, 350)]
    truth = write_scene(
        tmp_path / "a.tif",
        size=512,
        footprints_px=feet,
        heights=[10.0, 10.0],
        nodata_rect=(256, 256, 512, 512),
    )
    oracle = Oracle(truth, tile_size=128, max_building_px=48)
    res = reconstruct(truth.path, oracle)
    assert len(res.buildings) == 1
    assert res.run["tiles_skipped"] >= 1
    assert oracle.calls < res.run["tiles"]


def test_progress_and_cancel(tmp_path):
    truth = write_scene(tmp_path / "a.tif", size=512)
    calls = []
    res = reconstruct(
        truth.path,
        Oracle(truth, tile_size=128, max_building_px=64),
        progress=lambda d, t, m: calls.append((d, t)),
    )
    assert calls[0] == (0, res.run["tiles"]) and calls[-1] == (res.run["tiles"], res.run["tiles"])
    assert len(calls) == res.run["tiles"] + 1
    token = CancelToken()

    def cancel_after_two(done, total, msg):
        if done >= 2:
            token.cancel()

    oracle = Oracle(truth, tile_size=128, max_building_px=64)
    with pytest.raises(Cancelled):
        reconstruct(truth.path, oracle, progress=cancel_after_two, cancel=token)
    assert oracle.calls == 2


def test_pixel_coords_consent(tmp_path):
    truth = write_scene(tmp_path / "a.tif", crs=None)
    with pytest.raises(InputError, match="pixel"):
        reconstruct(truth.path, Oracle(truth))
    res = reconstruct(truth.path, Oracle(truth), pixel_coords=True)
    assert res.buildings.crs is None
    ious = match_ious(res.buildings.geometry, truth.footprints_px, None, None)
    assert ious.min() > 0.95
    assert np.allclose(np.sort(res.buildings["height_m"]), np.sort(truth.heights), atol=0.1)
    assert math.isfinite(res.view.off_nadir_deg)


def test_footprint_source_defaults_to_the_models_choice(tmp_path):
    from mlsbrn_geo.contract import ModelContractError, ModelMetadata

    truth = write_scene(tmp_path / "a.tif", gsd_m=0.5, seed=3)
    oracle = Oracle(truth)
    assert reconstruct(truth.path, oracle).run["parameters"]["footprint_source"] == "rofe"  # metadata default
    oracle.metadata.footprint_source = "roof_offset"
    res = reconstruct(truth.path, oracle)
    assert res.run["parameters"]["footprint_source"] == "roof_offset"
    _check(res, truth)
    explicit = reconstruct(truth.path, oracle, footprint_source="rofe")
    assert explicit.run["parameters"]["footprint_source"] == "rofe"  # the caller's choice wins
    no_rofe = Oracle(
        truth, modules={"roof_mask": True, "offset": True, "rofe": False, "height": True, "pbc": True}
    )
    assert reconstruct(truth.path, no_rofe).run["parameters"]["footprint_source"] == "roof_offset"
    with pytest.raises(ModelContractError, match="footprint_source 'roof_height'"):
        ModelMetadata.from_dict(
            {
                "model_name": "m",
                "model_version": "1",
                "tile_size": 256,
                "gsd_m": 0.5,
                "footprint_source": "roof_height",
            }
        )


class NoLeanOracle(Oracle):
    """The oracle with no offsets at all (a model that sees no lean, or one against the view)."""

    def predict(self, image, job):
        det = super().predict(image, job)
        det.offsets = np.zeros_like(det.offsets)
        return det


def test_offsets_are_at_least_the_lowest_buildings(tmp_path):
    # roof_offset footprints of 4 m buildings at 40 deg (6.7 px at 0.5 m): a model that sees no lean
    # leaves each footprint on its roof; with the view metadata the offset is at least a min_height_m
    # (default 4 m) building's, which puts the footprints back on the ground
    feet = [box(60 + 90 * i, 80 + 70 * (i % 2), 88 + 90 * i, 104 + 70 * (i % 2)) for i in range(4)]
    truth = write_scene(tmp_path / "a.tif", off_nadir_deg=40.0, footprints_px=feet, heights=[4.0] * 4)
    kw = dict(footprint_source="roof_offset", tolerance_m=0.5, min_area_m2=1.0)
    res = reconstruct(truth.path, NoLeanOracle(truth), **kw)
    per_m = math.tan(math.radians(40.0)) / 0.5
    assert res.run["parameters"]["min_offset_px"] == pytest.approx(4.0 * per_m, rel=1e-6)
    b = res.buildings
    ious = match_ious(b.geometry, truth.footprints_map(), b.crs, res.metric_crs, truth.crs)
    assert len(b) == 4 and ious.min() > 0.9, ious
    assert np.allclose(b["height_geom_m"], 4.0, atol=0.05)
    off = reconstruct(truth.path, NoLeanOracle(truth), min_height_m=0.0, **kw)
    assert off.run["parameters"]["min_offset_px"] == 0.0
    b = off.buildings
    ious_off = match_ious(b.geometry, truth.footprints_map(), b.crs, off.metric_crs, truth.crs)
    assert ious_off.max() < 0.8, ious_off
    # without view metadata the direction is unknown: nothing is lengthened
    bare = write_scene(
        tmp_path / "b.tif", off_nadir_deg=40.0, footprints_px=feet, heights=[4.0] * 4, tags=False
    )
    res = reconstruct(bare.path, NoLeanOracle(bare), **kw)
    assert res.run["parameters"]["min_offset_px"] == 0.0
