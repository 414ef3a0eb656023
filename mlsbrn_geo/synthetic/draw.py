"""Per-building draw lists: view- and sun-dependent geometry and colours, prepared once per scene.

Coordinates are kept in *global OpenCV fixed point* (``round(16 * x - 8)``, i.e. pixel centres at
integers, 4 fractional bits) as int64; a window only subtracts its integer origin. This keeps the
per-window work to a few array subtractions and OpenCV fill calls per building.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Optional, Tuple

import cv2
import numpy as np

SHIFT = 4
ONE = 1 << SHIFT
HALF = ONE // 2


def to_fixed(pts: np.ndarray) -> np.ndarray:
    """Scene px -> global fixed point int64 (pixel centres at multiples of 16)."""
    return np.round(np.asarray(pts, dtype=np.float64) * ONE - HALF).astype(np.int64)


@dataclass
class BuildingDraw:
    """Everything needed to draw one building, in global fixed point."""

    rings: List[np.ndarray]  # footprint rings [n, 2]
    shadow_hull: Optional[np.ndarray]  # convex footprints: one hull of the swept shadow
    shadow_rings_end: List[np.ndarray]  # non-convex: the translated footprint rings
    shadow_quads: np.ndarray  # non-convex: [E, 4, 2] swept edge quads
    walls: np.ndarray  # [W, 4, 2] sensor-facing wall quads, far to near
    wall_rgb: np.ndarray  # [W, 3]
    lines: List[Tuple[np.ndarray, Tuple[float, float, float]]]  # floor / window lines: [L, 2, 2], colour
    roof_rings: List[np.ndarray]
    roof_rgb: np.ndarray  # flat roof colour (sunlit)
    gable: List[Tuple[np.ndarray, np.ndarray]]  # (quad [4, 2], rgb) per roof plane
    ridge: Optional[np.ndarray]
    outline: bool
    clutter: List[
        Tuple[Optional[np.ndarray], np.ndarray, np.ndarray, np.ndarray]
    ]  # shadow, sides, top, top rgb
    clutter_shadow_rgb: np.ndarray


def _next_index(lengths: List[int]) -> np.ndarray:
    idx = np.arange(sum(lengths)) + 1
    end = np.cumsum(lengths)
    idx[end - 1] = end - np.asarray(lengths)
    return idx


def _is_convex(r: np.ndarray) -> bool:
    d = np.roll(r, -1, axis=0) - r
    cross = d[:, 0] * np.roll(d[:, 1], -1) - d[:, 1] * np.roll(d[:, 0], -1)
    return bool((cross >= -1e-9).all() or (cross <= 1e-9).all())


def prepare_building(model, b, v: np.ndarray) -> BuildingDraw:
    """The draw list of layout building ``b`` with offset ``v`` (px) in ``model``'s view and light."""
    look = model.look
    amb = np.asarray(look.ambient_rgb)
    sun_el = math.radians(model.sun_elevation_deg)
    sun_az = math.radians(model.sun_azimuth_deg)
    sun_h = np.array([math.sin(sun_az), math.cos(sun_az)])  # (east, north)
    lin = model.transform_linear
    u = np.asarray(model.view.offset_unit)
    sh_vec = np.asarray(model.shadow_per_m) * b.height_m
    detail = not model.spec.clean

    lengths = [len(r) for r in b.rings]
    verts = np.concatenate(b.rings)
    nxt = _next_index(lengths)
    fixed = to_fixed(verts)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    rings_fx = [fixed[s : s + n] for s, n in zip(starts, lengths)]
    dv = np.round(v * ONE).astype(np.int64)
    ds = np.round(sh_vec * ONE).astype(np.int64)

    # shadow: the footprint swept along the shadow vector
    hull = None
    ends: List[np.ndarray] = []
    quads = np.zeros((0, 4, 2), dtype=np.int64)
    convex = b.shape in ("rect", "round") or (
        b.shape == "custom" and len(b.rings) == 1 and _is_convex(b.rings[0])
    )
    if convex:
        hull = cv2.convexHull(np.vstack([fixed, fixed + ds]).astype(np.int32)).reshape(-1, 2).astype(np.int64)
    else:
        ends = [r + ds for r in rings_fx]
        quads = np.stack([fixed, fixed[nxt], fixed[nxt] + ds, fixed + ds], axis=1)

    # walls facing the sensor (outward normal against the offset), far ones first
    d = verts[nxt] - verts
    cross = verts[:, 0] * verts[nxt, 1] - verts[nxt, 0] * verts[:, 1]
    area = np.add.reduceat(cross, starts)
    sgn = np.repeat(np.sign(area) * np.where(np.arange(len(lengths)) == 0, 1.0, -1.0), lengths)
    n = np.stack([d[:, 1], -d[:, 0]], axis=1) * sgn[:, None]
    ln = np.hypot(n[:, 0], n[:, 1])
    n = n / np.maximum(ln, 1e-12)[:, None]
    mag = float(np.hypot(*v))
    walls = np.zeros((0, 4, 2), dtype=np.int64)
    wall_rgb = np.zeros((0, 3))
    lines: List[Tuple[np.ndarray, Tuple[float, float, float]]] = []
    if mag * ONE >= 1.0:
        vis = np.flatnonzero(n @ u < -1e-9)
        depth = 0.5 * (verts[vis] + verts[nxt[vis]]) @ u
        vis = vis[np.argsort(-depth, kind="stable")]
        walls = np.stack([fixed[vis], fixed[nxt[vis]], fixed[nxt[vis]] + dv, fixed[vis] + dv], axis=1)
        n_map = n[vis] @ lin.T
        n_map /= np.hypot(n_map[:, 0], n_map[:, 1])[:, None] + 1e-12
        cos_inc = np.maximum(0.0, (n_map @ sun_h) * math.cos(sun_el))
        wall_rgb = (
            np.asarray(b.facade_rgb)[None, :] * look.facade_gain * (amb + (1.0 - amb) * cos_inc[:, None])
        )
        if b.glass:
            wall_rgb = wall_rgb * (0.85 + 0.3 * ((b.id * 7 + np.arange(len(vis))) % 5) / 4.0)[:, None]
        spacing = b.floor_m * mag / b.height_m
        if detail and spacing >= 3.0:
            ts = (np.arange(1, int(b.height_m / b.floor_m)) * b.floor_m / b.height_m)[:80]
            for k, e in enumerate(vis):
                a0, e0 = verts[e], verts[nxt[e]]
                segs = []
                if len(ts):
                    segs.append(np.stack([a0 + ts[:, None] * v, e0 + ts[:, None] * v], axis=1))
                n_cols = int(ln[e] / max(spacing, 3.0))
                if 2 <= n_cols <= 120:
                    s = (np.arange(1, n_cols) / n_cols)[:, None]
                    p0 = a0 + s * (e0 - a0)
                    segs.append(np.stack([p0, p0 + v], axis=1))
                if segs:
                    rgb = wall_rgb[k] * look.window_contrast
                    lines.append(
                        (to_fixed(np.concatenate(segs)), (float(rgb[0]), float(rgb[1]), float(rgb[2])))
                    )

    # roof
    roof_rgb = model.horizontal_rgb(b.roof_rgb)
    roof_rings = [r + dv for r in rings_fx]
    gable: List[Tuple[np.ndarray, np.ndarray]] = []
    ridge = None
    if b.roof_type == "gable" and b.ridge_axis is not None:
        rd = b.ridge_axis[1] - b.ridge_axis[0]
        rd = rd / (np.hypot(*rd) + 1e-12)
        perp = np.array([-rd[1], rd[0]])
        side = (b.rings[0] - b.ridge_axis[0]) @ perp
        pitch = math.radians(30.0)
        sun = np.array([sun_h[0] * math.cos(sun_el), sun_h[1] * math.cos(sun_el), math.sin(sun_el)])
        for sg in (1.0, -1.0):
            corners = b.rings[0][side * sg > 0]
            if len(corners) < 2:
                continue
            pts = np.vstack([corners, b.ridge_axis])
            cen = pts.mean(axis=0)
            quad = pts[np.argsort(np.arctan2(pts[:, 1] - cen[1], pts[:, 0] - cen[0]))]
            n_h = lin @ (perp * sg)
            n_h = n_h / (np.hypot(*n_h) + 1e-12)
            normal = np.array([n_h[0] * math.sin(pitch), n_h[1] * math.sin(pitch), math.cos(pitch)])
            rgb = np.asarray(b.roof_rgb) * (amb + (1.0 - amb) * max(0.0, float(normal @ sun)))
            gable.append((to_fixed(quad + v), rgb))
        ridge = to_fixed(b.ridge_axis + v)

    clutter = []
    if b.clutter:
        per_m = np.asarray(model.px_per_m_height)
        ext = (roof_rings[0].astype(np.float32) / ONE).reshape(-1, 1, 2)
        for box in b.clutter:
            base = to_fixed(box.quad + v)
            tip = base + np.round(np.asarray(model.shadow_per_m) * box.height_m * ONE).astype(np.int64)
            sh = None
            if all(
                cv2.pointPolygonTest(ext, (float(p[0]) / ONE, float(p[1]) / ONE), False) >= 0 for p in tip
            ):
                sh = cv2.convexHull(np.vstack([base, tip]).astype(np.int32)).reshape(-1, 2).astype(np.int64)
            top = base + np.round(per_m * box.height_m * ONE).astype(np.int64)
            sides = cv2.convexHull(np.vstack([base, top]).astype(np.int32)).reshape(-1, 2).astype(np.int64)
            clutter.append((sh, sides, top, roof_rgb * box.tone))
    return BuildingDraw(
        rings=rings_fx,
        shadow_hull=hull,
        shadow_rings_end=ends,
        shadow_quads=quads,
        walls=walls,
        wall_rgb=wall_rgb,
        lines=lines,
        roof_rings=roof_rings,
        roof_rgb=roof_rgb,
        gable=gable,
        ridge=ridge,
        outline=detail and b.height_m > 8.0 and (b.id % 3) != 0 and not gable,
        clutter=clutter,
        clutter_shadow_rgb=np.asarray(b.roof_rgb) * amb,
    )


def _c(rgb) -> Tuple[float, float, float]:
    return (float(rgb[0]), float(rgb[1]), float(rgb[2]))


def draw_shadow(mask: np.ndarray, bd: BuildingDraw, off: np.ndarray) -> None:
    """Fill the building's cast shadow into ``mask`` (1.0); ``off`` is the window origin in fixed point."""
    if bd.shadow_hull is not None:
        cv2.fillConvexPoly(mask, (bd.shadow_hull - off).astype(np.int32), 1.0, cv2.LINE_8, SHIFT)
        return
    cv2.fillPoly(mask, [(r - off).astype(np.int32) for r in bd.rings], 1.0, cv2.LINE_8, shift=SHIFT)
    cv2.fillPoly(
        mask, [(r - off).astype(np.int32) for r in bd.shadow_rings_end], 1.0, cv2.LINE_8, shift=SHIFT
    )
    for q in (bd.shadow_quads - off).astype(np.int32):
        cv2.fillConvexPoly(mask, q, 1.0, cv2.LINE_8, SHIFT)


def draw_building(
    canvas, bd: BuildingDraw, bid: int, off: np.ndarray, class_facade: int, class_roof: int
) -> None:
    """Draw walls (far to near), the roof and rooftop clutter of one building."""
    img, cls, ids = canvas.img, canvas.cls, canvas.ids
    for q, rgb in zip((bd.walls - off).astype(np.int32), bd.wall_rgb):
        cv2.fillConvexPoly(img, q, _c(rgb), cv2.LINE_8, SHIFT)
        if cls is not None:
            cv2.fillConvexPoly(cls, q, class_facade, cv2.LINE_8, SHIFT)
            cv2.fillConvexPoly(ids, q, int(bid), cv2.LINE_8, SHIFT)
    for segs, rgb in bd.lines:
        cv2.polylines(img, list((segs - off).astype(np.int32)), False, rgb, 1, cv2.LINE_8, SHIFT)
    if bd.gable:
        for quad, rgb in bd.gable:
            q = (quad - off).astype(np.int32)
            cv2.fillConvexPoly(img, q, _c(rgb), cv2.LINE_8, SHIFT)
            if cls is not None:
                cv2.fillConvexPoly(cls, q, class_roof, cv2.LINE_8, SHIFT)
                cv2.fillConvexPoly(ids, q, int(bid), cv2.LINE_8, SHIFT)
        if bd.ridge is not None:
            cv2.polylines(
                img, [(bd.ridge - off).astype(np.int32)], False, _c(bd.roof_rgb * 0.85), 1, cv2.LINE_8, SHIFT
            )
    else:
        rr = [(r - off).astype(np.int32) for r in bd.roof_rings]
        cv2.fillPoly(img, rr, _c(bd.roof_rgb), cv2.LINE_8, shift=SHIFT)
        if cls is not None:
            cv2.fillPoly(cls, rr, class_roof, cv2.LINE_8, shift=SHIFT)
            cv2.fillPoly(ids, rr, int(bid), cv2.LINE_8, shift=SHIFT)
        if bd.outline:
            cv2.polylines(img, rr, True, _c(bd.roof_rgb * 0.78), 1, cv2.LINE_8, SHIFT)
    if bd.clutter:
        shadow_rgb = _c(bd.clutter_shadow_rgb)
        side_rgb = _c(bd.roof_rgb * 0.8)
        for sh, sides, top, top_rgb in bd.clutter:
            if sh is not None:
                cv2.fillConvexPoly(img, (sh - off).astype(np.int32), shadow_rgb, cv2.LINE_8, SHIFT)
            cv2.fillConvexPoly(img, (sides - off).astype(np.int32), side_rgb, cv2.LINE_8, SHIFT)
            cv2.fillConvexPoly(img, (top - off).astype(np.int32), _c(top_rgb), cv2.LINE_8, SHIFT)
