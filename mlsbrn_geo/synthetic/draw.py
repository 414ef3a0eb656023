"""Per-building draw lists: view- and sun-dependent geometry and colours, prepared once per scene.

Coordinates are kept in *global OpenCV fixed point* (``round(16 * x - 8)``, i.e. pixel centres at
integers, 4 fractional bits) as int32; a window only subtracts its integer origin. This keeps the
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
    """Scene px -> global fixed point int32 (pixel centres at multiples of 16; fits scenes up to 2^26 px)."""
    return np.rint(np.asarray(pts, dtype=np.float64) * ONE - HALF).astype(np.int32)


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


_NEXT: dict = {}


def _next_index(lengths: List[int]) -> np.ndarray:
    key = tuple(lengths)
    idx = _NEXT.get(key)
    if idx is None:
        idx = np.arange(sum(lengths)) + 1
        end = np.cumsum(lengths)
        idx[end - 1] = end - np.asarray(lengths)
        if len(_NEXT) < 256:
            _NEXT[key] = idx
    return idx


def _is_convex(r: np.ndarray) -> bool:
    d = np.roll(r, -1, axis=0) - r
    cross = d[:, 0] * np.roll(d[:, 1], -1) - d[:, 1] * np.roll(d[:, 0], -1)
    return bool((cross >= -1e-9).all() or (cross <= 1e-9).all())


class DrawContext:
    """View and light quantities shared by all buildings of a scene (plain floats for speed)."""

    def __init__(self, model) -> None:
        look = model.look
        self.amb = np.asarray(look.ambient_rgb, dtype=np.float64)
        el = math.radians(model.sun_elevation_deg)
        az = math.radians(model.sun_azimuth_deg)
        self.cos_el = math.cos(el)
        self.sun_h = np.array([math.sin(az), math.cos(az)])
        self.sun3 = np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])
        self.lin = model.transform_linear
        self.u = np.asarray(model.view.offset_unit, dtype=np.float64)
        self.shadow_per_m = np.asarray(model.shadow_per_m, dtype=np.float64)
        self.per_m = np.asarray(model.px_per_m_height, dtype=np.float64)
        self.flat_light = self.amb + (1.0 - self.amb) * math.sin(el)
        self.detail = not model.spec.clean
        self.facade_gain = look.facade_gain
        self.window_contrast = look.window_contrast
        pitch = math.radians(30.0)
        self.sin_pitch, self.cos_pitch = math.sin(pitch), math.cos(pitch)


def _fixed_vec(v: np.ndarray) -> np.ndarray:
    return np.array([int(round(float(v[0]) * ONE)), int(round(float(v[1]) * ONE))], dtype=np.int32)


def prepare_building(model, b, v: np.ndarray) -> BuildingDraw:
    """The draw list of layout building ``b`` with offset ``v`` (px) in ``model``'s view and light."""
    return prepare_buildings(model, [b], np.asarray(v, dtype=np.float64).reshape(1, 2))[0]


def prepare_buildings(model, blds: List, offsets: np.ndarray) -> List[BuildingDraw]:
    """Draw lists of many buildings at once (vectorised over all their vertices)."""
    if not blds:
        return []
    ctx: DrawContext = model.draw_context
    amb = ctx.amb
    nb = len(blds)
    ring_len = [len(r) for b in blds for r in b.rings]
    ring_bld = np.array([k for k, b in enumerate(blds) for _ in b.rings])
    ring_hole = np.array([j > 0 for b in blds for j in range(len(b.rings))])
    bld_nv = np.bincount(ring_bld, weights=ring_len, minlength=nb).astype(np.int64)
    bld_start = np.concatenate([[0], np.cumsum(bld_nv)[:-1]])
    verts = np.concatenate([r for b in blds for r in b.rings])
    n_rings = len(ring_len)
    ring_start = np.concatenate([[0], np.cumsum(ring_len)[:-1]])
    vert_ring = np.repeat(np.arange(n_rings), ring_len)
    vert_bld = ring_bld[vert_ring]
    nxt = np.arange(len(verts)) + 1
    ends = ring_start + np.asarray(ring_len)
    nxt[ends - 1] = ring_start
    fixed = np.rint(verts * ONE - HALF).astype(np.int32)
    fixed_n = fixed[nxt]
    heights = np.array([b.height_m for b in blds])
    dv_b = np.rint(offsets * ONE).astype(np.int32)
    ds_b = np.rint(ctx.shadow_per_m[None, :] * heights[:, None] * ONE).astype(np.int32)
    mag_b = np.hypot(offsets[:, 0], offsets[:, 1])

    # outward normals (away from the solid; holes point into the hole), visible = facing the sensor
    vn = verts[nxt]
    d = vn - verts
    cross = verts[:, 0] * vn[:, 1] - vn[:, 0] * verts[:, 1]
    ring_sgn = np.sign(np.add.reduceat(cross, ring_start)) * np.where(ring_hole, -1.0, 1.0)
    n = np.stack([d[:, 1], -d[:, 0]], axis=1) * ring_sgn[vert_ring][:, None]
    ln = np.hypot(n[:, 0], n[:, 1])
    vis = (n @ ctx.u < -1e-9 * ln) & (mag_b[vert_bld] * ONE >= 1.0)
    wi = np.flatnonzero(vis)
    depth = (verts[wi] + vn[wi]) @ ctx.u
    wi = wi[np.lexsort((-depth, vert_bld[wi]))]
    wb = vert_bld[wi]
    quads_all = np.stack([fixed[wi], fixed_n[wi], fixed_n[wi] + dv_b[wb], fixed[wi] + dv_b[wb]], axis=1)
    n_map = (n[wi] / ln[wi, None]) @ ctx.lin.T
    n_map /= np.hypot(n_map[:, 0], n_map[:, 1])[:, None] + 1e-12
    cos_inc = np.maximum(0.0, (n_map @ ctx.sun_h) * ctx.cos_el)
    facade = np.array([b.facade_rgb for b in blds]).reshape(nb, 3)
    rgb_all = facade[wb] * ctx.facade_gain * (amb + (1.0 - amb) * cos_inc[:, None])
    w_lo = np.searchsorted(wb, np.arange(nb), "left")
    w_hi = np.searchsorted(wb, np.arange(nb), "right")
    glass = np.array([b.glass for b in blds])
    if glass.any():
        rank = np.arange(len(wi)) - w_lo[wb]
        ids = np.array([b.id for b in blds])
        tone = 0.85 + 0.3 * ((ids[wb] * 7 + rank) % 5) / 4.0
        rgb_all = rgb_all * np.where(glass[wb], tone, 1.0)[:, None]
    roof_fx = fixed + dv_b[vert_bld]
    roof_rgb_all = np.array([b.roof_rgb for b in blds]).reshape(nb, 3)
    roof_lit = roof_rgb_all * ctx.flat_light

    out: List[BuildingDraw] = []
    for k, b in enumerate(blds):
        s0, s1 = int(bld_start[k]), int(bld_start[k] + bld_nv[k])
        lens = [len(r) for r in b.rings]
        cuts = np.cumsum(lens)[:-1]
        f_b = fixed[s0:s1]
        rings_fx = [f_b] if len(lens) == 1 else np.split(f_b, cuts)
        roof_b = roof_fx[s0:s1]
        roof_rings = [roof_b] if len(lens) == 1 else np.split(roof_b, cuts)
        ds = ds_b[k]
        hull = None
        ends_b: List[np.ndarray] = []
        squads = np.zeros((0, 4, 2), dtype=np.int32)
        convex = b.shape in ("rect", "round") or (
            b.shape == "custom" and len(lens) == 1 and _is_convex(b.rings[0])
        )
        if convex:
            hull = cv2.convexHull(np.concatenate([f_b, f_b + ds])).reshape(-1, 2)
        else:
            fn_b = fixed_n[s0:s1]
            ends_b = [r + ds for r in rings_fx]
            squads = np.stack([f_b, fn_b, fn_b + ds, f_b + ds], axis=1)
        a, z = int(w_lo[k]), int(w_hi[k])
        walls = quads_all[a:z]
        wall_rgb = rgb_all[a:z]
        lines: List[Tuple[np.ndarray, Tuple[float, float, float]]] = []
        v = offsets[k]
        if ctx.detail and z > a:
            spacing = b.floor_m * float(mag_b[k]) / b.height_m
            if spacing >= 3.0:
                lines = _wall_lines(b, verts, vn, wi[a:z], ln, v, spacing, wall_rgb * ctx.window_contrast)
        roof_rgb = roof_lit[k]
        gable: List[Tuple[np.ndarray, np.ndarray]] = []
        ridge = None
        if b.roof_type == "gable" and b.gable_planes:
            for quad, nd in b.gable_planes:
                n_h = ctx.lin @ nd
                n_h = n_h / (math.hypot(float(n_h[0]), float(n_h[1])) + 1e-12)
                cos_i = (
                    n_h[0] * ctx.sun3[0] + n_h[1] * ctx.sun3[1]
                ) * ctx.sin_pitch + ctx.cos_pitch * ctx.sun3[2]
                rgb = roof_rgb_all[k] * (amb + (1.0 - amb) * max(0.0, float(cos_i)))
                gable.append((np.rint((quad + v) * ONE - HALF).astype(np.int32), rgb))
            if b.ridge_axis is not None:
                ridge = np.rint((b.ridge_axis + v) * ONE - HALF).astype(np.int32)
        clutter = _clutter(ctx, b, v, roof_rings[0], roof_rgb) if b.clutter else []
        out.append(
            BuildingDraw(
                rings=rings_fx,
                shadow_hull=hull,
                shadow_rings_end=ends_b,
                shadow_quads=squads,
                walls=walls,
                wall_rgb=wall_rgb,
                lines=lines,
                roof_rings=roof_rings,
                roof_rgb=roof_rgb,
                gable=gable,
                ridge=ridge,
                outline=ctx.detail and b.height_m > 8.0 and (b.id % 3) != 0 and not gable,
                clutter=clutter,
                clutter_shadow_rgb=roof_rgb_all[k] * amb,
            )
        )
    return out


def _clutter(ctx: DrawContext, b, v: np.ndarray, roof_ring: np.ndarray, roof_rgb: np.ndarray) -> list:
    ext = (roof_ring.astype(np.float32) / ONE).reshape(-1, 1, 2)
    out = []
    for box in b.clutter:
        base = np.rint((box.quad + v) * ONE - HALF).astype(np.int32)
        tip = base + _fixed_vec(ctx.shadow_per_m * box.height_m)
        sh = None
        if all(cv2.pointPolygonTest(ext, (float(p[0]) / ONE, float(p[1]) / ONE), False) >= 0 for p in tip):
            sh = cv2.convexHull(np.concatenate([base, tip])).reshape(-1, 2)
        top = base + _fixed_vec(ctx.per_m * box.height_m)
        sides = cv2.convexHull(np.concatenate([base, top])).reshape(-1, 2)
        out.append((sh, sides, top, roof_rgb * box.tone))
    return out


def _wall_lines(
    b, verts, vn, vis, ln, v, spacing, rgbs
) -> List[Tuple[np.ndarray, Tuple[float, float, float]]]:
    """Floor bands and window columns of the visible walls, as fixed-point segments per wall."""
    ts = (np.arange(1, int(b.height_m / b.floor_m)) * b.floor_m / b.height_m)[:80]
    out = []
    for k, e in enumerate(vis):
        a0, e0 = verts[e], vn[e]
        segs = []
        if len(ts):
            segs.append(np.stack([a0 + ts[:, None] * v, e0 + ts[:, None] * v], axis=1))
        n_cols = int(ln[e] / max(spacing, 3.0))
        if 2 <= n_cols <= 120:
            s = (np.arange(1, n_cols) / n_cols)[:, None]
            p0 = a0 + s * (e0 - a0)
            segs.append(np.stack([p0, p0 + v], axis=1))
        if segs:
            rgb = rgbs[k]
            out.append(
                (
                    np.rint(np.concatenate(segs) * ONE - HALF).astype(np.int32),
                    (float(rgb[0]), float(rgb[1]), float(rgb[2])),
                )
            )
    return out


def _c(rgb) -> Tuple[float, float, float]:
    return (float(rgb[0]), float(rgb[1]), float(rgb[2]))


def fill_swept(mask: np.ndarray, bd: BuildingDraw, ds: np.ndarray, off: np.ndarray) -> None:
    """Fill (255) the building's footprint swept by the fixed-point vector ``ds``, shifted by ``-off``."""
    if bd.shadow_hull is not None:
        f = bd.rings[0] - off
        cv2.fillConvexPoly(mask, cv2.convexHull(np.concatenate([f, f + ds])), 255, cv2.LINE_8, SHIFT)
        return
    rings = [r - off for r in bd.rings]
    cv2.fillPoly(mask, rings, 255, cv2.LINE_8, shift=SHIFT)
    cv2.fillPoly(mask, [r + ds for r in rings], 255, cv2.LINE_8, shift=SHIFT)
    for r in rings:
        rn = np.roll(r, -1, axis=0)
        for q in np.stack([r, rn, rn + ds, r + ds], axis=1):
            cv2.fillConvexPoly(mask, q, 255, cv2.LINE_8, SHIFT)


def draw_shadow(mask: np.ndarray, bd: BuildingDraw, off: np.ndarray) -> None:
    """Fill the building's cast shadow into the uint8 ``mask`` (255); ``off``: window origin in fixed point."""
    if bd.shadow_hull is not None:
        cv2.fillConvexPoly(mask, bd.shadow_hull - off, 255, cv2.LINE_8, SHIFT)
        return
    cv2.fillPoly(mask, [r - off for r in bd.rings], 255, cv2.LINE_8, shift=SHIFT)
    cv2.fillPoly(mask, [r - off for r in bd.shadow_rings_end], 255, cv2.LINE_8, shift=SHIFT)
    for q in bd.shadow_quads - off:
        cv2.fillConvexPoly(mask, q, 255, cv2.LINE_8, SHIFT)


def draw_building(
    canvas, bd: BuildingDraw, bid: int, off: np.ndarray, class_facade: int, class_roof: int
) -> None:
    """Draw walls (far to near), the roof and rooftop clutter of one building."""
    img, cls, ids, roof_ids = canvas.img, canvas.cls, canvas.ids, canvas.roof_ids
    for q, rgb in zip(bd.walls - off, bd.wall_rgb):
        cv2.fillConvexPoly(img, q, _c(rgb), cv2.LINE_8, SHIFT)
        cv2.fillConvexPoly(roof_ids, q, 0, cv2.LINE_8, SHIFT)
        if cls is not None:
            cv2.fillConvexPoly(cls, q, class_facade, cv2.LINE_8, SHIFT)
            cv2.fillConvexPoly(ids, q, int(bid), cv2.LINE_8, SHIFT)
    for segs, rgb in bd.lines:
        cv2.polylines(img, list(segs - off), False, rgb, 1, cv2.LINE_8, SHIFT)
    if bd.gable:
        for quad, rgb in bd.gable:
            q = quad - off
            cv2.fillConvexPoly(img, q, _c(rgb), cv2.LINE_8, SHIFT)
            cv2.fillConvexPoly(roof_ids, q, int(bid), cv2.LINE_8, SHIFT)
            if cls is not None:
                cv2.fillConvexPoly(cls, q, class_roof, cv2.LINE_8, SHIFT)
                cv2.fillConvexPoly(ids, q, int(bid), cv2.LINE_8, SHIFT)
        if bd.ridge is not None:
            cv2.polylines(img, [bd.ridge - off], False, _c(bd.roof_rgb * 0.85), 1, cv2.LINE_8, SHIFT)
    else:
        rr = [r - off for r in bd.roof_rings]
        cv2.fillPoly(img, rr, _c(bd.roof_rgb), cv2.LINE_8, shift=SHIFT)
        cv2.fillPoly(roof_ids, rr, int(bid), cv2.LINE_8, shift=SHIFT)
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
                cv2.fillConvexPoly(img, sh - off, shadow_rgb, cv2.LINE_8, SHIFT)
            cv2.fillConvexPoly(img, sides - off, side_rgb, cv2.LINE_8, SHIFT)
            cv2.fillConvexPoly(img, top - off, _c(top_rgb), cv2.LINE_8, SHIFT)
