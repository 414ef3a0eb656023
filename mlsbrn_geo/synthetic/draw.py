"""Per-building draw lists: view- and sun-dependent geometry and colours, prepared once per scene.

Coordinates are kept in *global OpenCV fixed point* (``round(16 * x - 8)``, i.e. pixel centres at
integers, 4 fractional bits) as int32; a window only subtracts its integer origin. This keeps the
per-window work to a few array subtractions and OpenCV fill calls per building.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, List, Optional, Tuple

import cv2
import numpy as np

SHIFT = 4
ONE = 1 << SHIFT
HALF = ONE // 2

Color = Tuple[float, float, float]


@dataclass
class BuildingDraw:
    """Everything needed to draw one building, in global fixed point."""

    rings: List[np.ndarray]  # footprint rings [n, 2]
    shadow_hull: Optional[np.ndarray]  # convex footprints: one hull of the swept shadow
    shadow_rings_end: List[np.ndarray]  # non-convex: the translated footprint rings
    shadow_quads: np.ndarray  # non-convex: [E, 4, 2] swept edge quads
    walls: np.ndarray  # [W, 4, 2] sensor-facing wall quads, far to near
    wall_rgb: np.ndarray  # [W, 3]
    wall_colors: List[Color]  # wall_rgb as OpenCV colours
    lines: List[Tuple[np.ndarray, Color]]  # floor / window lines: [L, 2, 2], colour
    roof_rings: List[np.ndarray]
    roof_rgb: np.ndarray  # flat roof colour (sunlit)
    gable: List[Tuple[np.ndarray, Color]]  # (quad [4, 2], colour) per roof plane
    ridge: Optional[np.ndarray]
    outline: bool
    clutter: List[
        Tuple[Optional[np.ndarray], np.ndarray, np.ndarray, Color]
    ]  # shadow, sides, top, top colour
    clutter_shadow_rgb: np.ndarray


_NO_QUADS = np.zeros((0, 4, 2), dtype=np.int32)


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
    wall_colors_all = list(map(tuple, rgb_all.tolist()))
    roof_fx = fixed + dv_b[vert_bld]
    roof_rgb_all = np.array([b.roof_rgb for b in blds]).reshape(nb, 3)
    roof_lit = roof_rgb_all * ctx.flat_light
    shadow_end = fixed + ds_b[vert_bld]  # footprint vertices at the end of the shadow sweep
    swept = np.stack([fixed, fixed_n, fixed_n + ds_b[vert_bld], shadow_end], axis=1)  # [V, 4, 2] edge sweeps
    gable_shade: Dict[Tuple[float, float], np.ndarray] = {}
    lines_b = (
        _wall_lines(blds, verts, vn, wi, wb, ln, offsets, mag_b, rgb_all * ctx.window_contrast)
        if ctx.detail and len(wi)
        else [[] for _ in blds]
    )
    n_ext = [len(b.rings[0]) for b in blds]
    clutter_b = _clutter(ctx, blds, offsets, roof_fx, bld_start.tolist(), n_ext, roof_lit)
    spans = zip(bld_start.tolist(), (bld_start + bld_nv).tolist(), w_lo.tolist(), w_hi.tolist())

    out: List[BuildingDraw] = []
    for k, (b, (s0, s1, a, z)) in enumerate(zip(blds, spans)):
        f_b = fixed[s0:s1]
        roof_b = roof_fx[s0:s1]
        if len(b.rings) == 1:
            rings_fx, roof_rings = [f_b], [roof_b]
        else:
            cuts = np.cumsum([len(r) for r in b.rings])[:-1]
            rings_fx, roof_rings = np.split(f_b, cuts), np.split(roof_b, cuts)
        hull = None
        ends_b: List[np.ndarray] = []
        squads = _NO_QUADS
        convex = b.shape in ("rect", "round") or (
            b.shape == "custom" and len(b.rings) == 1 and _is_convex(b.rings[0])
        )
        if convex:
            hull = cv2.convexHull(np.concatenate([f_b, shadow_end[s0:s1]])).reshape(-1, 2)
        else:
            e_b = shadow_end[s0:s1]
            ends_b = [e_b] if len(b.rings) == 1 else np.split(e_b, cuts)
            squads = swept[s0:s1]
        v = offsets[k]
        roof_rgb = roof_lit[k]
        gable: List[Tuple[np.ndarray, Color]] = []
        ridge = None
        if b.roof_type == "gable" and b.gable_planes:
            for quad, nd in b.gable_planes:
                key = (float(nd[0]), float(nd[1]))
                shade = gable_shade.get(key)
                if shade is None:  # most planes share a few directions (lot frames at 0 / 90 degrees)
                    shade = gable_shade[key] = _gable_shade(ctx, nd)
                rgb = roof_rgb_all[k] * shade
                gable.append((np.rint((quad + v) * ONE - HALF).astype(np.int32), _c(rgb)))
            if b.ridge_axis is not None:
                ridge = np.rint((b.ridge_axis + v) * ONE - HALF).astype(np.int32)
        out.append(
            BuildingDraw(
                rings=rings_fx,
                shadow_hull=hull,
                shadow_rings_end=ends_b,
                shadow_quads=squads,
                walls=quads_all[a:z],
                wall_rgb=rgb_all[a:z],
                wall_colors=wall_colors_all[a:z],
                lines=lines_b[k],
                roof_rings=roof_rings,
                roof_rgb=roof_rgb,
                gable=gable,
                ridge=ridge,
                outline=ctx.detail and b.height_m > 8.0 and (b.id % 3) != 0 and not gable,
                clutter=clutter_b[k],
                clutter_shadow_rgb=roof_rgb_all[k] * amb,
            )
        )
    return out


def _gable_shade(ctx: DrawContext, nd: np.ndarray) -> np.ndarray:
    """Light factor [3] of a 30-degree roof plane facing ``nd`` (outward horizontal direction, px)."""
    n_h = ctx.lin @ nd
    n_h = n_h / (math.hypot(float(n_h[0]), float(n_h[1])) + 1e-12)
    cos_i = (n_h[0] * ctx.sun3[0] + n_h[1] * ctx.sun3[1]) * ctx.sin_pitch + ctx.cos_pitch * ctx.sun3[2]
    return ctx.amb + (1.0 - ctx.amb) * max(0.0, float(cos_i))


def _clutter(
    ctx: DrawContext,
    blds: List,
    offsets: np.ndarray,
    roof_fx: np.ndarray,
    starts: List[int],
    n_ext: List[int],
    roof_lit: np.ndarray,
) -> List[list]:
    """Per building, each rooftop box as (fixed-point shadow or ``None`` where the shadow leaves the
    roof, sides, top, top colour); ``roof_fx``: all roof vertices, building ``k``'s exterior at
    ``starts[k]`` (``n_ext[k]`` vertices)."""
    out: List[list] = [[] for _ in blds]
    owner = [k for k, b in enumerate(blds) for _ in b.clutter]
    if not owner:
        return out
    boxes = [box for b in blds for box in b.clutter]
    kk = np.asarray(owner)
    base_all = np.rint((np.array([box.quad for box in boxes]) + offsets[kk][:, None, :]) * ONE - HALF)
    base_all = base_all.astype(np.int32)
    hb = np.array([box.height_m for box in boxes])[:, None]
    tip_all = base_all + np.rint(ctx.shadow_per_m * hb * ONE).astype(np.int32)[:, None, :]
    top_all = base_all + np.rint(ctx.per_m * hb * ONE).astype(np.int32)[:, None, :]
    colors = (roof_lit[kk] * np.array([box.tone for box in boxes])[:, None]).tolist()
    ext = None
    for j, k in enumerate(owner):
        if j == 0 or owner[j - 1] != k:
            ext = (roof_fx[starts[k] : starts[k] + n_ext[k]].astype(np.float32) / ONE).reshape(-1, 1, 2)
        base, tip, top = base_all[j], tip_all[j], top_all[j]
        sh = None
        if all(cv2.pointPolygonTest(ext, (x / ONE, y / ONE), False) >= 0 for x, y in tip.tolist()):
            sh = cv2.convexHull(np.concatenate([base, tip])).reshape(-1, 2)
        sides = cv2.convexHull(np.concatenate([base, top])).reshape(-1, 2)
        out[k].append((sh, sides, top, tuple(colors[j])))
    return out


def _wall_lines(
    blds: List,
    verts: np.ndarray,
    vn: np.ndarray,
    wi: np.ndarray,
    wb: np.ndarray,
    ln: np.ndarray,
    offsets: np.ndarray,
    mag_b: np.ndarray,
    rgbs: np.ndarray,
) -> List[List[Tuple[np.ndarray, Color]]]:
    """Per building, the floor bands and window columns of its visible walls, as (fixed-point segments
    ``[L, 2, 2]``, floors first, then columns; line colour) per wall, vectorised over all walls.

    ``wi``: vertex index of each visible wall's start, ``wb`` its building (sorted), ``rgbs`` [W, 3]
    the line colours; ``verts`` / ``vn`` wall start / end points and ``ln`` wall lengths (px).
    """
    out: List[List[Tuple[np.ndarray, Color]]] = [[] for _ in blds]
    heights = np.array([b.height_m for b in blds])
    floor = np.array([b.floor_m for b in blds])
    spacing = floor * mag_b / heights  # px between window columns
    sel = np.flatnonzero((spacing >= 3.0)[wb])
    if not len(sel):
        return out
    e, k = wi[sel], wb[sel]
    a0, e0, v = verts[e], vn[e], offsets[k]
    n_t = np.minimum(np.maximum((heights / floor).astype(np.int64) - 1, 0), 80)[k]  # floor lines per wall
    n_cols = (ln[e] / np.maximum(spacing, 3.0)[k]).astype(np.int64)
    n_c = np.where((n_cols >= 2) & (n_cols <= 120), n_cols - 1, 0)  # window column lines per wall
    n_seg = n_t + n_c
    ends = np.cumsum(n_seg)
    start = ends - n_seg
    segs = np.empty((int(ends[-1]), 2, 2))
    for count, first in ((n_t, start), (n_c, start + n_t)):
        total = int(count.sum())
        if not total:
            continue
        w = np.repeat(np.arange(len(sel)), count)
        j = np.arange(1, total + 1) - np.repeat(np.cumsum(count) - count, count)  # 1 .. count per wall
        if count is n_t:  # floor t at height fraction t * floor / height, from the wall base upwards
            tv = (j * floor[k[w]] / heights[k[w]])[:, None] * v[w]
            p0, p1 = a0[w] + tv, e0[w] + tv
        else:  # column j of n at j / n along the wall, base to top
            p0 = a0[w] + (j / n_cols[w])[:, None] * (e0 - a0)[w]
            p1 = p0 + v[w]
        rows = first[w] + j - 1
        segs[rows, 0] = p0
        segs[rows, 1] = p1
    fx = np.rint(segs * ONE - HALF).astype(np.int32)
    colors = rgbs[sel].tolist()
    for q, (s0, s1, kq) in enumerate(zip(start.tolist(), ends.tolist(), k.tolist())):
        if s1 > s0:
            out[kq].append((fx[s0:s1], tuple(colors[q])))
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
    for q, rgb in zip(bd.walls - off, bd.wall_colors):
        cv2.fillConvexPoly(img, q, rgb, cv2.LINE_8, SHIFT)
        cv2.fillConvexPoly(roof_ids, q, 0, cv2.LINE_8, SHIFT)
        if cls is not None:
            cv2.fillConvexPoly(cls, q, class_facade, cv2.LINE_8, SHIFT)
            cv2.fillConvexPoly(ids, q, int(bid), cv2.LINE_8, SHIFT)
    for segs, rgb in bd.lines:
        cv2.polylines(img, list(segs - off), False, rgb, 1, cv2.LINE_8, SHIFT)
    if bd.gable:
        for quad, rgb in bd.gable:
            q = quad - off
            cv2.fillConvexPoly(img, q, rgb, cv2.LINE_8, SHIFT)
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
            cv2.fillConvexPoly(img, top - off, top_rgb, cv2.LINE_8, SHIFT)
