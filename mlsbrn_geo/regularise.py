"""Footprint regularisation with shapely only (works with shapely 2.0 and numpy 1.24).

Methods (the names GIS users know from "Regularize Building Footprint"):

* ``"right_angles"``: edges snapped to the polygon's dominant direction and its perpendicular;
* ``"right_angles_diagonals"``: the same plus the two 45 degree diagonals;
* ``"any_angle"``: Douglas-Peucker simplification only;
* ``"none"``: polygons kept as traced.

``tolerance_m`` (map metres, the polygons must be in a metric CRS) drives the Douglas-Peucker pass that
precedes the snapping. When a polygon cannot be regularised (the result is invalid, or it departs from
the original by more than the allowed area change) the original is kept and ``reg_status`` says so:
``regularised``, ``simplified`` (any_angle), ``simplified_not_rectilinear`` (a right-angle fit would
change a round or curved outline too much: the simplified outline is kept), ``failed_kept_original``,
``original`` (method none).
Polygons smaller than ``min_area_m2`` are flagged for removal (``keep`` is False).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import numpy as np
import shapely
from shapely.geometry import LinearRing, Polygon

from .options import REGULARISE_METHODS

#: The regularisation methods (their one home is :mod:`mlsbrn_geo.options`).
METHODS = REGULARISE_METHODS

#: Status values written to ``reg_status``.
STATUS_REGULARISED = "regularised"
STATUS_SIMPLIFIED = "simplified"
STATUS_ORIGINAL = "original"
STATUS_FAILED = "failed_kept_original"

STATUS_NOT_RECTILINEAR = "simplified_not_rectilinear"

#: A simplified polygon must overlap its original with at least this IoU, else the original is kept.
MIN_IOU = 0.75
#: A snapped (right-angle) polygon must overlap the original with at least this IoU, else the
#: simplified polygon is kept (round and curved buildings).
MIN_FIT_IOU = 0.9


@dataclass
class Regularised:
    geometries: np.ndarray  # object array of Polygons
    status: List[str]
    keep: np.ndarray  # bool, area >= min_area_m2


def dominant_angle(coords: np.ndarray, step_deg: float = 90.0) -> float:
    """Length-weighted dominant edge direction (degrees in ``[0, step)``) of a closed ring."""
    d = np.diff(coords, axis=0)
    length = np.hypot(d[:, 0], d[:, 1])
    if length.sum() <= 0:
        return 0.0
    ang = np.arctan2(d[:, 1], d[:, 0])
    k = 2.0 * np.pi / np.radians(step_deg)
    z = np.sum(length * np.exp(1j * k * ang))
    return float(np.degrees(np.angle(z) / k)) % step_deg


def _snap_ring(
    coords: np.ndarray, base_deg: float, step_deg: float, min_edge: float = 0.0
) -> Optional[np.ndarray]:
    """Snap a closed ring's edges to directions ``base + n * step`` and intersect consecutive lines."""
    pts = coords[:-1]
    n = len(pts)
    if n < 3:
        return None
    d = np.roll(pts, -1, axis=0) - pts
    length = np.hypot(d[:, 0], d[:, 1])
    ang = np.degrees(np.arctan2(d[:, 1], d[:, 0]))
    nclass = int(round(180.0 / step_deg))
    cls = np.round((ang - base_deg) / step_deg).astype(int) % nclass
    # Merge consecutive edges of the same class into one line (through their length-weighted midpoint).
    start = 0
    while start < n and cls[start] == cls[start - 1]:
        start += 1
    if start == n:
        return None
    order = [(start + i) % n for i in range(n)]
    groups: List[Tuple[int, List[int]]] = []
    for i in order:
        if groups and groups[-1][0] == cls[i]:
            groups[-1][1].append(i)
        else:
            groups.append((int(cls[i]), [i]))
    if len(groups) > 1 and groups[0][0] == groups[-1][0]:
        first = groups.pop(0)
        groups[-1][1].extend(first[1])

    # Drop short groups (zig-zags the simplification left), merging their neighbours, shortest first.
    def glen(g: Tuple[int, List[int]]) -> float:
        return float(length[g[1]].sum())

    while len(groups) > 4:
        k = min(range(len(groups)), key=lambda i: glen(groups[i]))
        if glen(groups[k]) >= min_edge:
            break
        groups.pop(k)
        m = len(groups)
        a, b = (k - 1) % m, k % m
        if groups[a][0] == groups[b][0] and a != b:
            merged = (groups[a][0], groups[a][1] + groups[b][1])
            if b == 0:
                groups[a] = merged
                groups.pop(0)
            else:
                groups[a] = merged
                groups.pop(b)
    if len(groups) < 3:
        return None
    lines = []
    for c, idx in groups:
        theta = np.radians(base_deg + c * step_deg)
        u = np.array([np.cos(theta), np.sin(theta)])
        mids = pts[idx] + 0.5 * d[idx]
        w = length[idx]
        p = (mids * w[:, None]).sum(axis=0) / max(w.sum(), 1e-12)
        lines.append((p, u))
    out = []
    m = len(lines)
    for i in range(m):
        p1, u1 = lines[i - 1]
        p2, u2 = lines[i]
        den = u1[0] * u2[1] - u1[1] * u2[0]
        if abs(den) < 1e-9:  # parallel neighbours (cannot happen for merged classes, but be safe)
            out.append(p2)
            continue
        t = ((p2[0] - p1[0]) * u2[1] - (p2[1] - p1[1]) * u2[0]) / den
        out.append(p1 + t * u1)
    out.append(out[0])
    return np.asarray(out)


def _regularise_one(poly: Polygon, step_deg: float, min_edge: float = 0.0) -> Optional[Polygon]:
    ext = np.asarray(poly.exterior.coords)
    base = dominant_angle(ext, 90.0)
    shell = _snap_ring(ext, base, step_deg, min_edge)
    if shell is None:
        return None
    holes = []
    for ring in poly.interiors:
        h = _snap_ring(np.asarray(ring.coords), base, step_deg, min_edge)
        if h is not None and LinearRing(h).is_valid:
            holes.append(h)
    out = Polygon(shell, holes)
    if not out.is_valid or out.is_empty:
        return None
    return out


def regularise(
    polygons: Sequence[Polygon],
    method: str = "right_angles",
    tolerance_m: float = 1.0,
    min_area_m2: float = 0.0,
) -> Regularised:
    """Regularise footprints (metric CRS). Returns geometries, a status per polygon, and the area filter."""
    if method not in METHODS:
        raise ValueError(f"regularise={method!r}: choose one of {', '.join(METHODS)}")
    if tolerance_m < 0:
        raise ValueError(f"tolerance_m={tolerance_m}: give a non-negative distance in metres")
    geoms = np.asarray(list(polygons), dtype=object)
    n = len(geoms)
    if n == 0:
        return Regularised(np.asarray([], dtype=object), [], np.zeros(0, dtype=bool))
    geoms = shapely.make_valid(geoms) if not shapely.is_valid(geoms).all() else geoms
    geoms = np.asarray([_largest_polygon(g) for g in geoms], dtype=object)
    status = [STATUS_ORIGINAL] * n
    if method == "none":
        out = geoms
    else:
        simp = shapely.simplify(geoms, tolerance_m, preserve_topology=True)
        ok = shapely.is_valid(simp) & ~shapely.is_empty(simp)
        out = np.where(ok, simp, geoms)
        for i in range(n):
            status[i] = STATUS_SIMPLIFIED if ok[i] else STATUS_FAILED
        # The simplified polygon must stay close to the traced one: else keep the original.
        bad = _iou(out, geoms) < MIN_IOU
        for i in np.flatnonzero(bad):
            out[i] = geoms[i]
            status[i] = STATUS_FAILED
        if method in ("right_angles", "right_angles_diagonals"):
            step = 90.0 if method == "right_angles" else 45.0
            snapped = np.empty(n, dtype=object)
            for i in range(n):
                g = out[i]
                ok_g = g is not None and g.geom_type == "Polygon" and status[i] != STATUS_FAILED
                snapped[i] = _regularise_one(g, step, min_edge=1.5 * tolerance_m) if ok_g else None
            has = np.asarray([s_ is not None for s_ in snapped])
            fit = np.zeros(n)
            if has.any():
                fit[has] = _iou(snapped[has], geoms[has])
            # Shapes that are not rectilinear (round, curved) keep the simplified outline: their status
            # says so; a failed snap keeps the simplified polygon too (or the original if that failed).
            for i in range(n):
                if has[i] and fit[i] >= MIN_FIT_IOU:
                    out[i] = snapped[i]
                    status[i] = STATUS_REGULARISED
                elif status[i] == STATUS_SIMPLIFIED:
                    status[i] = STATUS_NOT_RECTILINEAR
    keep = shapely.area(out) >= float(min_area_m2)
    return Regularised(np.asarray(out, dtype=object), status, keep)


def _iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    inter = shapely.area(shapely.intersection(a, b))
    union = shapely.area(shapely.union(a, b))
    return inter / np.maximum(union, 1e-12)


def _largest_polygon(g: object) -> Optional[Polygon]:
    if g is None:
        return None
    if g.geom_type == "Polygon":
        return g
    polys = [p for p in getattr(g, "geoms", []) if p.geom_type == "Polygon"]
    if not polys:
        polys = [
            p for gg in getattr(g, "geoms", []) for p in getattr(gg, "geoms", []) if p.geom_type == "Polygon"
        ]
    return max(polys, key=lambda p: p.area) if polys else Polygon()
