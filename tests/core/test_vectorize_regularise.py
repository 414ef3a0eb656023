"""Masks -> polygons (sub-pixel edges, holes) and the shapely-only regulariser."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from affine import Affine
from rasterio import features
from shapely.affinity import rotate
from shapely.geometry import Polygon, box

from mlsbrn_geo.regularise import (
    STATUS_FAILED,
    STATUS_ORIGINAL,
    STATUS_REGULARISED,
    STATUS_SIMPLIFIED,
    dominant_angle,
    regularise,
)
from mlsbrn_geo.vectorize import mask_to_polygon, pixel_to_map, tile_to_source


def coverage(poly, bx, m=28, s=8):
    x1, y1, x2, y2 = bx
    tr = Affine((x2 - x1) / (m * s), 0, x1, 0, (y2 - y1) / (m * s), y1)
    r = features.rasterize([poly], out_shape=(m * s, m * s), transform=tr)
    return r.reshape(m, s, m, s).mean(axis=(1, 3)).astype(np.float32)


@pytest.mark.parametrize("bx", [(10.0, 20.0, 50.3, 47.7), (0.0, 0.0, 17.0, 90.0), (3.3, 4.4, 100.1, 60.2)])
def test_mask_to_polygon_recovers_box_subpixel(bx):
    poly = box(*bx)
    got = mask_to_polygon(coverage(poly, bx), bx)
    assert got is not None and got.is_valid
    assert got.intersection(poly).area / got.union(poly).area > 0.97


def test_mask_to_polygon_keeps_holes_and_largest_part():
    bx = (0.0, 0.0, 80.0, 80.0)
    ring = Polygon(box(5, 5, 60, 60).exterior, [box(20, 20, 45, 45).exterior])
    speck = box(70, 70, 75, 75)
    m = np.maximum(coverage(ring, bx), coverage(speck, bx))
    got = mask_to_polygon(m, bx)
    assert len(got.interiors) == 1
    assert got.intersection(ring).area / got.union(ring).area > 0.95
    assert not got.intersects(speck.buffer(-1))


def test_mask_to_polygon_empty():
    assert mask_to_polygon(np.zeros((28, 28), np.float32), (0, 0, 10, 10)) is None
    assert mask_to_polygon(np.ones((28, 28), np.float32), (5, 5, 5, 10)) is None


def test_tile_to_source_and_map_exact():
    p = box(1, 2, 3, 4)
    (q,) = tile_to_source([p], 100, 200, 2.0, 0.5)
    assert q.equals(box(102, 201, 106, 202))
    (r,) = pixel_to_map([q], Affine(0.5, 0, 1000, 0, -0.5, 5000))
    assert r.equals(box(1051, 4899, 1053, 4899.5))


def noisy(poly, rng, amp=0.12, step=0.5):
    pts = []
    coords = np.asarray(poly.exterior.coords)
    for a, b in zip(coords[:-1], coords[1:]):
        n = max(2, int(np.hypot(*(b - a)) / step))
        for t in np.linspace(0, 1, n, endpoint=False):
            pts.append(a + t * (b - a) + rng.normal(0, amp, 2))
    return Polygon(pts).buffer(0)


def _angles(poly):
    c = np.asarray(poly.exterior.coords)[:-1]
    d = np.roll(c, -1, axis=0) - c
    return np.degrees(np.arctan2(d[:, 1], d[:, 0])) % 180


@pytest.mark.parametrize("rot", [0.0, 17.0, 45.0, 71.0])
def test_right_angles_rectangle_and_L(rot):
    rng = np.random.default_rng(0)
    L = Polygon([(0, 0), (20, 0), (20, 8), (9, 8), (9, 15), (0, 15)])
    shapes = [rotate(box(0, 0, 14, 9), rot, origin=(0, 0)), rotate(L, rot, origin=(0, 0))]
    reg = regularise([noisy(s, rng) for s in shapes], "right_angles", tolerance_m=0.8)
    assert reg.status == [STATUS_REGULARISED] * 2
    for g, s, nverts in zip(reg.geometries, shapes, (4, 6)):
        assert len(g.exterior.coords) - 1 == nverts
        a = _angles(g)
        rel = (a - a[0]) % 90
        assert np.all(np.minimum(rel, 90 - rel) < 1e-6)  # all edges parallel or perpendicular
        dev = (a[0] - rot) % 90
        assert min(dev, 90 - dev) < 2.0  # aligned with the building
        assert g.intersection(s).area / g.union(s).area > 0.93


def test_right_angles_diagonals_keeps_a_chamfer():
    rng = np.random.default_rng(1)
    chamfer = Polygon([(0, 0), (20, 0), (20, 12), (14, 18), (0, 18)])
    reg = regularise([noisy(chamfer, rng, 0.12)], "right_angles_diagonals", tolerance_m=0.6)
    g = reg.geometries[0]
    assert reg.status == [STATUS_REGULARISED]
    a = _angles(g)
    rel = (a - a[0]) % 45
    assert np.all(np.minimum(rel, 45 - rel) < 1e-6)
    assert len(g.exterior.coords) - 1 == 5
    assert g.intersection(chamfer).area / g.union(chamfer).area > 0.95
    plain = regularise([noisy(chamfer, rng, 0.12)], "right_angles", tolerance_m=0.6).geometries[0]
    assert len(plain.exterior.coords) != len(g.exterior.coords) or not plain.equals(g)


def test_any_angle_none_status_and_min_area():
    rng = np.random.default_rng(2)
    p = noisy(box(0, 0, 10, 10), rng)
    small = box(0, 0, 2, 2)
    r = regularise([p, small], "any_angle", tolerance_m=0.5, min_area_m2=10.0)
    assert r.status == [STATUS_SIMPLIFIED] * 2
    assert len(r.geometries[0].exterior.coords) < len(p.exterior.coords)
    assert r.keep.tolist() == [True, False]
    n = regularise([p], "none")
    assert n.status == [STATUS_ORIGINAL] and n.geometries[0].equals(p)


def test_unregularisable_polygon_keeps_original_with_status():
    # a thin sliver that a 5 m tolerance collapses: the original is kept and flagged
    sliver = Polygon([(0, 0), (30, 0.2), (30, 0.6), (0, 0.5)])
    r = regularise([sliver], "right_angles", tolerance_m=5.0)
    assert r.status == [STATUS_FAILED]
    assert r.geometries[0].equals(sliver)


def test_round_building_is_not_squared():
    from shapely.geometry import Point

    from mlsbrn_geo.regularise import STATUS_NOT_RECTILINEAR

    disc = Point(0, 0).buffer(6.0, quad_segs=16)
    r = regularise([disc, box(10, 10, 20, 18)], "right_angles", tolerance_m=0.2)
    assert r.status == [STATUS_NOT_RECTILINEAR, STATUS_REGULARISED]
    assert r.geometries[0].intersection(disc).area / r.geometries[0].union(disc).area > 0.97


def test_bad_method():
    with pytest.raises(ValueError, match="choose one of"):
        regularise([box(0, 0, 1, 1)], "circle")


def test_dominant_angle():
    r = rotate(box(0, 0, 10, 4), 30, origin=(0, 0))
    assert math.isclose(dominant_angle(np.asarray(r.exterior.coords)), 30.0, abs_tol=1e-6)
    assert shapely.is_valid(r)


def test_speckled_mask_traces_one_part_with_few_holes():
    import time

    from mlsbrn_geo.vectorize import MAX_HOLES

    rng = np.random.default_rng(0)
    bx = (0.0, 0.0, 60.0, 50.0)
    m = coverage(box(5, 5, 55, 45), bx) * 0.7 + rng.uniform(0, 0.6, (28, 28)).astype(np.float32)
    t = time.perf_counter()
    g = mask_to_polygon(m, bx)
    assert time.perf_counter() - t < 0.5
    assert g is not None and g.is_valid and len(g.interiors) <= MAX_HOLES
    assert g.intersection(box(5, 5, 55, 45)).area / box(5, 5, 55, 45).area > 0.8
