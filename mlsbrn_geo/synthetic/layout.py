"""City layout: streets, blocks, lots, building footprints and heights, trees and cars.

Everything here is in *scene pixel coordinates* (continuous, (0, 0) = top-left corner of the image,
x right, y down), computed once per scene. A rotated street grid (the "grid frame", metres converted
to pixels) is cut into blocks; building blocks into lots; each lot holds at most one building whose
footprint lies inside the lot minus a setback, so footprints never overlap by construction.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional, Tuple

import numpy as np

from .spec import STYLE_PARAMS, StyleParams

Rect = Tuple[float, float, float, float]  # x0, y0, x1, y1


@dataclass
class Box3D:
    """A small rooftop box (AC unit, stair house): quad in scene px, height above the roof (m)."""

    quad: np.ndarray  # [4, 2]
    height_m: float
    tone: float  # brightness factor relative to the roof


@dataclass
class LayoutBuilding:
    """One building of the layout (scene px). ``rings[0]`` is the exterior, the rest are holes."""

    id: int
    rings: List[np.ndarray]
    height_m: float
    style: str
    shape: str
    roof_type: str  # "flat" or "gable"
    ridge_axis: Optional[np.ndarray]  # for gable roofs: [2, 2] ridge end points (footprint px)
    roof_rgb: Tuple[float, float, float]
    facade_rgb: Tuple[float, float, float]
    clutter: List[Box3D] = field(default_factory=list)
    gable_planes: Optional[List[Tuple[np.ndarray, np.ndarray]]] = None  # (quad [4, 2], outward dir [2]) x 2
    floor_m: float = 3.3
    glass: bool = False


@dataclass
class Trees:
    """Tree crowns: base position (scene px), crown radius (px), height (m), colour, as arrays."""

    xy: np.ndarray  # [N, 2]
    radius_px: np.ndarray  # [N]
    height_m: np.ndarray  # [N]
    rgb: np.ndarray  # [N, 3]

    @classmethod
    def concat(cls, parts: List[Trees]) -> Trees:
        parts = [p for p in parts if len(p.xy)]
        if not parts:
            return cls(np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros((0, 3)))
        return cls(
            *(np.concatenate([getattr(p, f) for p in parts]) for f in ("xy", "radius_px", "height_m", "rgb"))
        )

    def subset(self, ok: np.ndarray) -> Trees:
        return Trees(self.xy[ok], self.radius_px[ok], self.height_m[ok], self.rgb[ok])


@dataclass
class Cars:
    """Cars as quads (scene px) and colours."""

    quads: np.ndarray  # [N, 4, 2]
    rgb: np.ndarray  # [N, 3]

    @classmethod
    def concat(cls, parts: List[Cars]) -> Cars:
        parts = [p for p in parts if len(p.quads)]
        if not parts:
            return cls(np.zeros((0, 4, 2)), np.zeros((0, 3)))
        return cls(np.concatenate([p.quads for p in parts]), np.concatenate([p.rgb for p in parts]))


@dataclass
class Patch:
    """A flat ground patch (road, sidewalk, park, parking, yard) drawn as a polygon."""

    quad: np.ndarray
    kind: str
    rgb: Tuple[float, float, float]


@dataclass
class Layout:
    buildings: List[LayoutBuilding]
    patches: List[Patch]
    trees: Trees
    cars: Cars
    grid_angle_deg: float


# -------------------------------------------------------------------------------------------------
# footprint shapes in a local frame (metres-as-pixels, centred on the origin)
# -------------------------------------------------------------------------------------------------


def _shape_points(kind: str, w: float, d: float, rng) -> Tuple[List[List[Tuple[float, float]]], List[Rect]]:
    """Rings (exterior first, holes after; lists of (x, y), centred) and solid parts (axis-aligned
    rects) of a footprint shape of size ``w`` x ``d``."""
    if kind == "rect":  # the most common shape: centred directly
        hw, hd = w / 2, d / 2
        x0, y0, x1, y1 = 0 - hw, 0 - hd, w - hw, d - hd
        return [[(x0, y0), (x1, y0), (x1, y1), (x0, y1)]], [(x0, y0, x1, y1)]
    if kind == "L":
        t1 = d * rng.uniform(0.35, 0.6)
        t2 = w * rng.uniform(0.35, 0.6)
        ext = [(0, 0), (w, 0), (w, t1), (t2, t1), (t2, d), (0, d)]
        parts = [(0, 0, w, t1), (0, t1, t2, d)]
        holes: List[list] = []
    elif kind == "T":
        t1 = d * rng.uniform(0.3, 0.55)
        s = w * rng.uniform(0.3, 0.55)
        c = w * rng.uniform(0.35, 0.65)
        c = min(max(c, s / 2 + 1e-3), w - s / 2 - 1e-3)
        ext = [
            (0, 0),
            (w, 0),
            (w, t1),
            (c + s / 2, t1),
            (c + s / 2, d),
            (c - s / 2, d),
            (c - s / 2, t1),
            (0, t1),
        ]
        parts = [(0, 0, w, t1), (c - s / 2, t1, c + s / 2, d)]
        holes = []
    elif kind == "U":
        t = w * rng.uniform(0.22, 0.35)
        b = d * rng.uniform(0.3, 0.5)
        ext = [(0, 0), (w, 0), (w, d), (w - t, d), (w - t, b), (t, b), (t, d), (0, d)]
        parts = [(0, 0, w, b), (0, b, t, d), (w - t, b, w, d)]
        holes = []
    elif kind == "courtyard":
        t = min(w, d) * rng.uniform(0.2, 0.3)
        ext = [(0, 0), (w, 0), (w, d), (0, d)]
        holes = [[(t, t), (t, d - t), (w - t, d - t), (w - t, t)]]
        parts = [(0, 0, w, t), (0, d - t, w, d), (0, t, t, d - t), (w - t, t, w, d - t)]
    elif kind == "round":
        n = (8, 12, 16, 24)[int(rng.integers(4))]
        a0 = rng.uniform(0, math.pi / n)
        ext = [
            (
                w / 2 + w / 2 * math.cos(a0 + 2 * math.pi * k / n),
                d / 2 + d / 2 * math.sin(a0 + 2 * math.pi * k / n),
            )
            for k in range(n)
        ]
        holes = []
        parts = [(w * 0.25, d * 0.25, w * 0.75, d * 0.75)]
    else:  # rect
        ext = [(0, 0), (w, 0), (w, d), (0, d)]
        holes = []
        parts = [(0, 0, w, d)]
    hw, hd = w / 2, d / 2
    lists = [[(x - hw, y - hd) for x, y in ring] for ring in [ext, *holes]]
    return lists, [(p[0] - hw, p[1] - hd, p[2] - hw, p[3] - hd) for p in parts]


def _rot(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def _rect_quad(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    return np.array([(x0, y0), (x1, y0), (x1, y1), (x0, y1)], dtype=np.float64)


# -------------------------------------------------------------------------------------------------
# palettes (linear reflectance-like 0..1)
# -------------------------------------------------------------------------------------------------

_ROOF_FAMILIES = {
    "concrete": ((0.55, 0.55, 0.53), 0.08),
    "dark": ((0.28, 0.29, 0.30), 0.06),
    "white": ((0.82, 0.82, 0.80), 0.06),
    "tile": ((0.62, 0.33, 0.24), 0.08),
    "brown": ((0.45, 0.36, 0.28), 0.07),
    "blue": ((0.30, 0.45, 0.62), 0.08),
    "green": ((0.35, 0.52, 0.44), 0.07),
    "tar": ((0.20, 0.20, 0.21), 0.04),
}

_FACADE_FAMILIES = {
    "plaster": ((0.75, 0.72, 0.66), 0.08),
    "concrete": ((0.60, 0.60, 0.58), 0.08),
    "brick": ((0.58, 0.38, 0.30), 0.06),
    "glass": ((0.32, 0.42, 0.50), 0.08),
}


def _jitter_rgb(
    rng: np.random.Generator, base: Tuple[float, float, float], amp: float
) -> Tuple[float, float, float]:
    r0, r1, r2, r3 = rng.random(4)
    k = 0.8 + 0.4 * r0
    a = amp * 0.6
    c0, c1, c2 = base[0] * k + a * (r1 - 0.5), base[1] * k + a * (r2 - 0.5), base[2] * k + a * (r3 - 0.5)
    # clamped to [0.03, 0.97] (conditional expressions: no min / max calls)
    return (
        c0 if 0.03 <= c0 <= 0.97 else (0.03 if c0 < 0.03 else 0.97),
        c1 if 0.03 <= c1 <= 0.97 else (0.03 if c1 < 0.03 else 0.97),
        c2 if 0.03 <= c2 <= 0.97 else (0.03 if c2 < 0.03 else 0.97),
    )


class FastUniform:
    """Scalar draws (``random``, ``uniform``, ``integers``, ``normal``, ``poisson``) from buffered
    uniforms of a numpy Generator: the same interface for scalars, far less call overhead."""

    def __init__(self, rng: np.random.Generator, chunk: int = 1024) -> None:
        self._rng = rng
        self._chunk = chunk
        self._buf: List[float] = []
        self._i = 0
        self._n = 0

    def _refill(self) -> None:
        self._buf = self._rng.random(self._chunk).tolist()
        self._i = 0
        self._n = self._chunk

    def random(self, n: Optional[int] = None):
        i = self._i
        if n is None:
            if i >= self._n:
                self._refill()
                i = 0
            self._i = i + 1
            return self._buf[i]
        if i + n > self._n:  # a run of n never straddles two chunks
            self._refill()
            i = 0
        self._i = i + n
        return self._buf[i : i + n]

    def uniform(self, lo: float = 0.0, hi: float = 1.0) -> float:
        i = self._i
        if i >= self._n:
            self._refill()
            i = 0
        self._i = i + 1
        return lo + (hi - lo) * self._buf[i]

    def integers(self, n: int) -> int:
        return min(int(self.random() * n), n - 1)

    def normal(self, mu: float = 0.0, sigma: float = 1.0) -> float:
        u1 = max(self.random(), 1e-300)
        return mu + sigma * math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * self.random())

    def poisson(self, lam: float) -> int:
        limit, k, prod = math.exp(-lam), 0, self.random()
        while prod > limit and k < 1000:
            k += 1
            prod *= self.random()
        return k


def _pick(rng: np.random.Generator, cum: List[float]) -> int:
    """Index drawn with cumulative weights ``cum`` (last = 1); much faster than ``rng.choice``."""
    return min(bisect.bisect_right(cum, rng.random()), len(cum) - 1)


def _cum(weights) -> List[float]:
    total = float(sum(weights))
    out, acc = [], 0.0
    for w in weights:
        acc += float(w) / total
        out.append(acc)
    out[-1] = 1.0
    return out


@dataclass
class Palette:
    roof_families: List[str]
    roof_weights: np.ndarray
    facade_families: List[str]
    facade_weights: np.ndarray
    road_rgb: Tuple[float, float, float]
    sidewalk_rgb: Tuple[float, float, float]
    yard_rgbs: List[Tuple[float, float, float]]
    park_rgb: Tuple[float, float, float]
    tree_rgb: Tuple[float, float, float]
    car_rgbs: List[Tuple[float, float, float]]

    def __post_init__(self) -> None:
        self._roof_cum = _cum(self.roof_weights)
        self._facade_cum = _cum(self.facade_weights)

    @classmethod
    def random(cls, rng: np.random.Generator, style: str) -> Palette:
        names = list(_ROOF_FAMILIES)
        k = int(rng.integers(3, len(names) + 1))
        roof = list(rng.choice(names, size=k, replace=False))
        if style == "suburb" and "tile" not in roof and rng.random() < 0.6:
            roof.append("tile")
        rw = rng.dirichlet(np.ones(len(roof)) * 1.5)
        fac = list(_FACADE_FAMILIES)
        fw = rng.dirichlet(np.ones(len(fac)) * 2.0)
        if style == "highrise":
            fw[fac.index("glass")] += 0.6
            fw /= fw.sum()
        road = _jitter_rgb(rng, (0.30, 0.30, 0.31), 0.03)
        return cls(
            roof_families=roof,
            roof_weights=rw,
            facade_families=fac,
            facade_weights=fw,
            road_rgb=road,
            sidewalk_rgb=_jitter_rgb(rng, (0.58, 0.57, 0.54), 0.04),
            yard_rgbs=[
                _jitter_rgb(rng, c, 0.04)
                for c in ((0.50, 0.49, 0.45), (0.30, 0.42, 0.22), (0.55, 0.50, 0.42))
            ],
            park_rgb=_jitter_rgb(rng, (0.26, 0.40, 0.18), 0.04),
            tree_rgb=_jitter_rgb(rng, (0.14, 0.27, 0.11), 0.03),
            car_rgbs=[
                _jitter_rgb(rng, c, 0.03)
                for c in (
                    (0.9, 0.9, 0.9),
                    (0.1, 0.1, 0.1),
                    (0.6, 0.1, 0.1),
                    (0.2, 0.3, 0.6),
                    (0.55, 0.55, 0.57),
                )
            ],
        )

    def roof(self, rng: np.random.Generator, style: str) -> Tuple[float, float, float]:
        fam = self.roof_families[_pick(rng, self._roof_cum)]
        base, amp = _ROOF_FAMILIES[fam]
        return _jitter_rgb(rng, base, amp)

    def facade(self, rng: np.random.Generator) -> Tuple[Tuple[float, float, float], bool]:
        fam = self.facade_families[_pick(rng, self._facade_cum)]
        base, amp = _FACADE_FAMILIES[fam]
        return _jitter_rgb(rng, base, amp), fam == "glass"


# -------------------------------------------------------------------------------------------------
# layout generation
# -------------------------------------------------------------------------------------------------


def _breaks(lo: float, hi: float, step: Tuple[float, float], rng: np.random.Generator) -> np.ndarray:
    """Street positions covering [lo, hi] with random spacings in ``step``."""
    xs = [lo - rng.uniform(0.0, step[1])]
    while xs[-1] < hi:
        xs.append(xs[-1] + rng.uniform(*step))
    return np.asarray(xs)


def _split(length: float, lot: Tuple[float, float], rng: np.random.Generator) -> np.ndarray:
    """Cut a block side into lots with sides in ``lot`` (as near as the length allows)."""
    n = max(1, int(round(length / rng.uniform(*lot))))
    w = rng.uniform(0.75, 1.25, n)
    cuts = np.concatenate([[0.0], np.cumsum(w) / w.sum() * length])
    return cuts


def _height(rng: np.random.Generator, p: StyleParams) -> float:
    h = p.height_median_m * math.exp(float(rng.normal(0.0, p.height_sigma)))
    if rng.random() < 0.04:  # a few outliers: very low annexes or landmark towers
        h *= 0.4 if rng.random() < 0.5 else 2.0
    return min(max(h, p.height_m[0]), p.height_m[1])


def generate_layout(
    rng: np.random.Generator,
    style: str,
    gsd_m: float,
    region: Rect,
    keep: Callable[[float], Rect],
    detail: bool = True,
) -> Layout:
    """Generate the city layout covering ``region`` (scene px); only objects that touch ``keep`` are kept.

    ``keep(height_m)`` is the area in which an object of that height can affect the image (the caller
    grows the image by the building lean and shadow of that height, on the sides they come from).
    """
    px = 1.0 / gsd_m  # pixels per metre
    if style == "suburb" or rng.random() < 0.4:
        grid_angle = float(rng.uniform(0.0, 90.0))
    else:
        grid_angle = float(rng.normal(0.0, 4.0))
    rot = _rot(grid_angle)
    cx, cy = (region[0] + region[2]) / 2, (region[1] + region[3]) / 2
    corners = np.array(
        [(region[0], region[1]), (region[2], region[1]), (region[2], region[3]), (region[0], region[3])]
    )
    q = (corners - (cx, cy)) @ rot  # world -> grid frame (rot^T applied to row vectors)
    qx0, qy0 = q.min(axis=0)
    qx1, qy1 = q.max(axis=0)

    fast = FastUniform(rng)  # scalar draws of the lots and buildings
    r00, r01, r10, r11 = (float(v) for v in rot.ravel())
    rot_t = rot.T.copy()
    centre = np.array([cx, cy])

    def to_world(pts: np.ndarray) -> np.ndarray:
        return pts @ rot_t + centre

    base = STYLE_PARAMS["midrise" if style == "mixed" else style]
    palette = Palette.random(rng, style)
    xs = _breaks(qx0, qx1, (base.block_m[0] * px, base.block_m[1] * px), rng)
    ys = _breaks(qy0, qy1, (base.block_m[0] * px * 0.7, base.block_m[1] * px * 0.9), rng)
    wx = rng.uniform(*base.road_m, len(xs)) * px
    wy = rng.uniform(*base.road_m, len(ys)) * px
    sidewalk = rng.uniform(1.0, 3.0) * px

    low = keep(20.0)  # ground objects, trees, cars

    def touches(pts: np.ndarray, grow: float = 0.0, rect: Rect = low) -> bool:
        kx0, ky0, kx1, ky1 = rect
        return bool(
            pts[:, 0].max() + grow >= kx0
            and pts[:, 0].min() - grow <= kx1
            and pts[:, 1].max() + grow >= ky0
            and pts[:, 1].min() - grow <= ky1
        )

    patches: List[Patch] = []
    cars: List[Cars] = []
    # streets (sidewalk first, asphalt on top), as long quads in the grid frame
    for positions, widths, vertical in ((xs, wx, True), (ys, wy, False)):
        for s, w in zip(positions, widths):
            for extra, kind, rgb in (
                (sidewalk, "sidewalk", palette.sidewalk_rgb),
                (0.0, "road", palette.road_rgb),
            ):
                hw = w / 2 + extra
                quad = (
                    _rect_quad(s - hw, qy0, s + hw, qy1) if vertical else _rect_quad(qx0, s - hw, qx1, s + hw)
                )
                wq = to_world(quad)
                if touches(wq):
                    patches.append(Patch(wq, kind, rgb))
            if detail:
                cars.append(
                    _street_cars(
                        rng,
                        s,
                        w,
                        (qy0, qy1) if vertical else (qx0, qx1),
                        vertical,
                        px,
                        palette,
                        to_world,
                        low,
                    )
                )

    buildings: List[LayoutBuilding] = []
    trees: List[Trees] = []
    gable_dirs: Dict[Tuple[float, float, float], List[np.ndarray]] = {}
    reaches: Dict[float, Rect] = {}
    for i in range(len(xs) - 1):
        for j in range(len(ys) - 1):
            bx0 = xs[i] + wx[i] / 2 + sidewalk
            bx1 = xs[i + 1] - wx[i + 1] / 2 - sidewalk
            by0 = ys[j] + wy[j] / 2 + sidewalk
            by1 = ys[j + 1] - wy[j + 1] / 2 - sidewalk
            if bx1 - bx0 < 4 * px or by1 - by0 < 4 * px:
                continue
            block_q = _rect_quad(bx0, by0, bx1, by1)
            block_w = to_world(block_q)
            # a block's buildings can lean/shadow up to `keep`'s margin, which the caller included
            if not touches(block_w):
                continue
            bstyle = (
                style if style != "mixed" else ("suburb", "midrise", "highrise")[_pick(rng, [0.35, 0.8, 1.0])]
            )
            p = STYLE_PARAMS[bstyle]
            r = rng.random()
            if r < p.park:
                patches.append(Patch(block_w, "park", palette.park_rgb))
                if detail:
                    trees.append(_scatter_trees(rng, (bx0, by0, bx1, by1), [], 1.2, px, palette, to_world))
                continue
            if r < p.park + p.parking:
                patches.append(Patch(block_w, "parking", palette.road_rgb))
                if detail:
                    cars.append(_parking_cars(rng, (bx0, by0, bx1, by1), px, palette, to_world))
                continue
            patches.append(
                Patch(block_w, "yard", palette.yard_rgbs[int(rng.integers(len(palette.yard_rgbs)))])
            )
            if bstyle == "terraced":  # attached rows along the streets (synthetic/terraced.py)
                from .terraced import terrace_block

                block_pts: List[Tuple[float, float]] = []
                pending, lot_boxes = terrace_block(
                    rng, (bx0, by0, bx1, by1), p, px, palette, rot, block_pts, len(buildings)
                )
                buildings.extend(q.building for q in pending)
            else:
                pending, lot_boxes, block_pts = _lot_buildings(
                    fast,
                    rng,
                    (bx0, by0, bx1, by1),
                    p,
                    bstyle,
                    px,
                    palette,
                    rot,
                    r00,
                    r01,
                    r10,
                    r11,
                    cx,
                    cy,
                    reaches,
                    keep,
                    buildings,
                    detail,
                    gable_dirs,
                )
            if pending:
                _place(pending, to_world(np.asarray(block_pts, dtype=np.float64)))
            if detail and p.trees > 0:
                trees.append(
                    _scatter_trees(rng, (bx0, by0, bx1, by1), lot_boxes, p.trees, px, palette, to_world)
                )
    tr = Trees.concat(trees)
    kx0, ky0, kx1, ky1 = low
    x, y, r = tr.xy[:, 0], tr.xy[:, 1], tr.radius_px
    tr = tr.subset((x + r >= kx0) & (x - r <= kx1) & (y + r >= ky0) & (y - r <= ky1))
    return Layout(
        buildings=buildings, patches=patches, trees=tr, cars=Cars.concat(cars), grid_angle_deg=grid_angle
    )


_SHAPE_CUM = {name: _cum(list(p.shapes.values())) for name, p in STYLE_PARAMS.items()}
_SHAPE_NAMES = {name: list(p.shapes) for name, p in STYLE_PARAMS.items()}


def _lots_touch(
    cut_x: np.ndarray,
    cut_y: np.ndarray,
    r00: float,
    r01: float,
    r10: float,
    r11: float,
    cx: float,
    cy: float,
    k: Rect,
) -> List[List[bool]]:
    """``[a][b]``: whether grid-frame lot ``[cut_x[a], cut_x[a + 1]] x [cut_y[b], cut_y[b + 1]]``, rotated
    by [[r00, r01], [r10, r11]] about (cx, cy) to scene px, meets the rectangle ``k`` (all lots at once)."""
    x0, x1 = cut_x[:-1, None], cut_x[1:, None]
    y0, y1 = cut_y[None, :-1], cut_y[None, 1:]
    corners = ((x0, y0), (x1, y0), (x1, y1), (x0, y1))
    xs = [r00 * x + r01 * y + cx for x, y in corners]
    ys = [r10 * x + r11 * y + cy for x, y in corners]
    ok = (
        (np.maximum(np.maximum(xs[0], xs[1]), np.maximum(xs[2], xs[3])) >= k[0])
        & (np.minimum(np.minimum(xs[0], xs[1]), np.minimum(xs[2], xs[3])) <= k[2])
        & (np.maximum(np.maximum(ys[0], ys[1]), np.maximum(ys[2], ys[3])) >= k[1])
        & (np.minimum(np.minimum(ys[0], ys[1]), np.minimum(ys[2], ys[3])) <= k[3])
    )
    return ok.tolist()


def _lot_buildings(
    fast: FastUniform,
    rng: np.random.Generator,
    block: Rect,
    p: StyleParams,
    style: str,
    px: float,
    palette: Palette,
    rot: np.ndarray,
    r00: float,
    r01: float,
    r10: float,
    r11: float,
    cx: float,
    cy: float,
    reaches: Dict[float, Rect],
    keep: Callable[[float], Rect],
    buildings: List[LayoutBuilding],
    detail: bool,
    gable_dirs: Dict[Tuple[float, float, float], List[np.ndarray]],
) -> Tuple[List[_Pending], List[Rect], List[Tuple[float, float]]]:
    """The buildings of one block cut into lots (grid frame ``block``), appended to ``buildings``:
    ``(pending buildings, their lot-frame boxes, the block's grid-frame points)``."""
    bx0, by0, bx1, by1 = block
    cut_x = _split(bx1 - bx0, (p.lot_m[0] * px, p.lot_m[1] * px), rng) + bx0
    cut_y = _split(by1 - by0, (p.lot_m[0] * px, p.lot_m[1] * px), rng) + by0
    lot_boxes: List[Rect] = []
    reach = reaches.get(p.height_m[1]) or reaches.setdefault(p.height_m[1], keep(p.height_m[1]))
    lot_touches = _lots_touch(cut_x, cut_y, r00, r01, r10, r11, cx, cy, reach)
    pending: List[_Pending] = []
    block_pts: List[Tuple[float, float]] = []  # grid-frame points of the block's buildings
    for a in range(len(cut_x) - 1):
        for b in range(len(cut_y) - 1):
            if fast.random() > p.occupancy or not lot_touches[a][b]:
                continue
            lot = (cut_x[a], cut_y[b], cut_x[a + 1], cut_y[b + 1])
            made = _lot_building(
                fast, lot, p, style, px, palette, rot, block_pts, len(buildings), detail, gable_dirs
            )
            if made is None:
                continue
            lot_boxes.append(made[1])
            buildings.append(made[0].building)
            pending.append(made[0])
    return pending, lot_boxes, block_pts


def _lot_building(
    rng: FastUniform,
    lot: Rect,
    p: StyleParams,
    style: str,
    px: float,
    palette: Palette,
    rot: np.ndarray,
    pts: List[Tuple[float, float]],
    next_id: int,
    detail: bool,
    gable_dirs: Dict[Tuple[float, float, float], List[np.ndarray]],
) -> Optional[Tuple[_Pending, Rect]]:
    """A building in ``lot`` (grid frame) with its lot-frame box, or ``None`` where none fits.

    Its points in the grid frame (rings, gable ridge and planes, rooftop boxes) are appended to
    ``pts``; :func:`_place` later sets its scene-px geometry from their transform. ``gable_dirs``
    caches the scene-px directions of gable planes per lot-frame rotation."""
    setback = rng.uniform(1.0, 3.0) * px
    lw = lot[2] - lot[0] - 2 * setback
    lh = lot[3] - lot[1] - 2 * setback
    if lw < 4 * px or lh < 4 * px or lw < 5 or lh < 5:
        return None
    kind = _SHAPE_NAMES[style][_pick(rng, _SHAPE_CUM[style])]
    if kind in ("U", "courtyard") and min(lw, lh) < 24 * px:
        kind = "rect"
    w = lw * rng.uniform(*p.fill)
    d = lh * rng.uniform(*p.fill)
    if kind == "round":
        w = d = min(w, d)
    beta = 0.0 if rng.random() < 0.75 else float(rng.uniform(-25.0, 25.0))
    if rng.random() < 0.5:
        beta += 90.0
        w, d = d, w
    rings, parts = _shape_points(kind, w, d, rng)
    # rotate in the lot frame (plain Python: the rings are short)
    ca, sa = math.cos(math.radians(beta)), math.sin(math.radians(beta))
    if beta != 0.0:
        rings = [[(ca * x - sa * y, sa * x + ca * y) for x, y in ring] for ring in rings]
    xs = [q[0] for q in rings[0]]
    ys = [q[1] for q in rings[0]]
    lo_x, lo_y, hi_x, hi_y = min(xs), min(ys), max(xs), max(ys)
    scale = min(1.0, lw / (hi_x - lo_x), lh / (hi_y - lo_y))
    if scale < 1.0:
        rings = [[(x * scale, y * scale) for x, y in ring] for ring in rings]
        lo_x, lo_y, hi_x, hi_y = lo_x * scale, lo_y * scale, hi_x * scale, hi_y * scale
        parts = [tuple(v * scale for v in pt) for pt in parts]
    if min(hi_x - lo_x, hi_y - lo_y) < 4:
        return None
    # position inside the lot (grid frame)
    ox = lot[0] + setback - lo_x + rng.uniform(0.0, max(0.0, lw - (hi_x - lo_x)))
    oy = lot[1] + setback - lo_y + rng.uniform(0.0, max(0.0, lh - (hi_y - lo_y)))
    lbox = (ox + lo_x, oy + lo_y, ox + hi_x, oy + hi_y)

    height = _height(rng, p)
    if kind in ("U", "courtyard", "T", "L"):
        height = min(height, max(p.height_m[0], 0.6 * p.height_m[1]))
    roof_type = "gable" if kind == "rect" and rng.random() < p.gable else "flat"
    extra: List[Tuple[float, float]] = []  # ridge (2) + plane quads (2 x 4) for gable roofs, in the lot frame
    dirs: List[Tuple[float, float]] = []
    if roof_type == "gable":
        a, c = w / 2 * scale, d / 2 * scale
        if w >= d:
            extra = [
                (-a, 0.0),
                (a, 0.0),
                (-a, -c),
                (a, -c),
                (a, 0.0),
                (-a, 0.0),
                (-a, 0.0),
                (a, 0.0),
                (a, c),
                (-a, c),
            ]
            dirs = [(0.0, -1.0), (0.0, 1.0)]
        else:
            extra = [
                (0.0, -c),
                (0.0, c),
                (-a, -c),
                (0.0, -c),
                (0.0, c),
                (-a, c),
                (0.0, -c),
                (a, -c),
                (a, c),
                (0.0, c),
            ]
            dirs = [(-1.0, 0.0), (1.0, 0.0)]
    facade, glass = palette.facade(rng)
    roof_rgb = palette.roof(rng, style)
    if roof_type == "gable" and rng.random() < 0.7:
        roof_rgb = _jitter_rgb(rng, _ROOF_FAMILIES["tile" if rng.random() < 0.6 else "dark"][0], 0.05)
    boxes: List[Tuple[float, float, float, float]] = []
    box_props: List[Tuple[float, float]] = []
    if detail and roof_type == "flat":
        n_box = int(rng.poisson(min(12.0, 0.004 * w * d / (px * px) + 0.6)))
        uniform, n_parts = rng.uniform, len(parts)
        for _ in range(n_box):
            part = parts[rng.integers(n_parts)]
            bw = uniform(1.0, 4.0) * px
            bd = uniform(1.0, 4.0) * px
            if min(bw, bd) < 2.0 or part[2] - part[0] < bw + 2 * px or part[3] - part[1] < bd + 2 * px:
                continue  # too small to see, or no room
            x = uniform(part[0] + px + bw / 2, part[2] - px - bw / 2)
            y = uniform(part[1] + px + bd / 2, part[3] - px - bd / 2)
            boxes.append((x - bw / 2, y - bd / 2, x + bw / 2, y + bd / 2))
            box_props.append((float(uniform(0.8, 3.0)), float(uniform(0.75, 1.3))))
    floor_m = float(rng.uniform(2.9, 4.0))
    # the rings are rotated already: translate only
    n0 = len(pts)
    for ring in rings:
        pts.extend([(x + ox, y + oy) for x, y in ring])
    # gable lines and rooftop boxes are in the unrotated local frame
    local = list(extra)
    for x0, y0, x1, y1 in boxes:
        local.extend(((x0, y0), (x1, y0), (x1, y1), (x0, y1)))
    pts.extend([(ca * x - sa * y + ox, sa * x + ca * y + oy) for x, y in local])
    dirs_px: List[np.ndarray] = []
    if extra:
        key = (ca, sa, dirs[0][0])
        dirs_px = gable_dirs.get(key, [])
        if not dirs_px:  # most buildings are at 0 or 90 degrees in their lot: computed once per layout
            lin = rot @ np.array([[ca, -sa], [sa, ca]])
            dirs_px = [lin @ np.asarray(dirs[0]), lin @ np.asarray(dirs[1])]
            gable_dirs[key] = dirs_px
    bld = LayoutBuilding(
        id=next_id,
        rings=[],
        height_m=height,
        style=style,
        shape=kind,
        roof_type=roof_type,
        ridge_axis=None,
        roof_rgb=roof_rgb,
        facade_rgb=facade,
        floor_m=floor_m,
        glass=glass,
    )
    return _Pending(bld, n0, [len(r) for r in rings], dirs_px, box_props), lbox


@dataclass
class _Pending:
    """A building whose scene-px geometry is still to be set from its block's transformed points."""

    building: LayoutBuilding
    start: int  # first point of the building in the block's point list
    ring_lens: List[int]
    plane_dirs: List[np.ndarray]  # gable roofs: outward direction of each plane (scene px)
    box_props: List[Tuple[float, float]]  # rooftop boxes: (height m, tone)


def _place(pending: List[_Pending], world: np.ndarray) -> None:
    """Set rings, gable ridge / planes and rooftop boxes of ``pending`` from ``world`` [N, 2] (scene px),
    the transformed points of their block (per building: rings, ridge (2) + planes (2 x 4), boxes (4 each))."""
    for q in pending:
        bld, k = q.building, q.start
        for n in q.ring_lens:
            bld.rings.append(world[k : k + n])
            k += n
        if q.plane_dirs:
            bld.ridge_axis = world[k : k + 2]
            bld.gable_planes = [
                (world[k + 2 : k + 6], q.plane_dirs[0]),
                (world[k + 6 : k + 10], q.plane_dirs[1]),
            ]
            k += 10
        for hb, tone in q.box_props:
            bld.clutter.append(Box3D(world[k : k + 4], hb, tone))
            k += 4


def _scatter_trees(
    rng: np.random.Generator,
    block: Rect,
    avoid: List[Rect],
    density: float,
    px: float,
    palette: Palette,
    to_world,
) -> Trees:
    area_m2 = (block[2] - block[0]) * (block[3] - block[1]) / (px * px)
    n = int(rng.poisson(area_m2 / 100.0 * density * 0.25))
    if n == 0:
        return Trees.concat([])
    radius = rng.uniform(1.5, 5.0, n) * px
    xy = np.stack([rng.uniform(block[0], block[2], n), rng.uniform(block[1], block[3], n)], axis=1)
    ok = np.ones(n, dtype=bool)
    if avoid:
        a = np.asarray(avoid)  # [B, 4] lot boxes of the buildings
        r = radius[:, None]
        inside = (
            (xy[:, :1] > a[None, :, 0] - r)
            & (xy[:, :1] < a[None, :, 2] + r)
            & (xy[:, 1:] > a[None, :, 1] - r)
            & (xy[:, 1:] < a[None, :, 3] + r)
        )
        ok = ~inside.any(axis=1)
    heights = rng.uniform(4.0, 14.0, n)
    tones = rng.uniform(0.75, 1.25, n)
    rgb = np.clip(np.asarray(palette.tree_rgb)[None, :] * tones[:, None], 0.0, 1.0)
    return Trees(to_world(xy)[ok], radius[ok], heights[ok], rgb[ok])


def _cars(
    rng: np.random.Generator,
    x: np.ndarray,
    y: np.ndarray,
    along_x: bool,
    px: float,
    palette: Palette,
    to_world,
) -> Cars:
    n = len(x)
    ln = rng.uniform(4.0, 5.2, n) * px / 2
    wd = rng.uniform(1.7, 2.0, n) * px / 2
    hx, hy = (ln, wd) if along_x else (wd, ln)
    quads = np.stack(
        [
            np.stack([x - hx, y - hy], 1),
            np.stack([x + hx, y - hy], 1),
            np.stack([x + hx, y + hy], 1),
            np.stack([x - hx, y + hy], 1),
        ],
        axis=1,
    )
    colours = np.asarray(palette.car_rgbs)[rng.integers(len(palette.car_rgbs), size=n)]
    return Cars(to_world(quads.reshape(-1, 2)).reshape(n, 4, 2), colours)


def _street_cars(rng, s, w, span, vertical, px, palette, to_world, rect: Rect) -> Cars:
    n = int(rng.poisson((span[1] - span[0]) / (35.0 * px)))
    t = rng.uniform(span[0], span[1], n)
    lane = (w / 4) * np.where(rng.random(n) < 0.5, 1.0, -1.0)
    cars = (
        _cars(rng, s + lane, t, False, px, palette, to_world)
        if vertical
        else _cars(rng, t, s + lane, True, px, palette, to_world)
    )
    q = cars.quads
    ok = (
        (q[:, :, 0].max(1) >= rect[0])
        & (q[:, :, 0].min(1) <= rect[2])
        & (q[:, :, 1].max(1) >= rect[1])
        & (q[:, :, 1].min(1) <= rect[3])
    )
    return Cars(q[ok], cars.rgb[ok])


def _parking_cars(rng, block: Rect, px: float, palette: Palette, to_world) -> Cars:
    fill = rng.uniform(0.3, 0.9)
    ys = np.arange(block[1] + 3.5 * px, block[3] - 3.5 * px, 7.0 * px)
    xs = np.arange(block[0] + 2.0 * px, block[2] - 2.0 * px, 2.6 * px)
    gx, gy = np.meshgrid(xs, ys)
    take = rng.random(gx.shape) < fill
    return _cars(rng, gx[take], gy[take], False, px, palette, to_world)
