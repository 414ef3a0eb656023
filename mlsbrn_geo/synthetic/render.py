"""Scene model (view, sun, look, layout) and the window renderer.

The renderer draws a window ``(row0, col0, height, width)`` of the scene in scene pixel coordinates;
:func:`render_window` with the full image gives the in-memory scene, blocks of it give large scenes
(the texture noise is a function of global pixel position, so blocks have no seams). Drawing order:
ground (texture, blocks, roads, cars), cast shadows, trees, then buildings far-to-near from the
sensor (painter's order), each as sensor-facing facades, then the roof, then rooftop clutter.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np
from affine import Affine

from ..errors import InputError
from ..view import (
    ViewGeometry,
    map_vector_to_pixel,
    sensor_azimuth_from_offset_angle,
)
from .draw import (
    BuildingDraw,
    DrawContext,
    draw_building,
    draw_shadow,
    fill_swept,
    prepare_building,
    prepare_buildings,
)
from .layout import Layout, generate_layout
from .noise import fractal_noise
from .spec import UINT16_MAX_VALUE, SceneSpec, max_height_m, utm_zone

#: Codes of the optional class buffer (``Scene.class_map``).
CLASS_GROUND, CLASS_ROAD, CLASS_TREE, CLASS_SHADOW, CLASS_FACADE, CLASS_ROOF, CLASS_CAR = range(7)

_SHIFT = 4
_ONE = 1 << _SHIFT
Window = Tuple[int, int, int, int]  # row0, col0, height, width


@dataclass(frozen=True)
class Look:
    """Photometric domain randomisation of one scene (all drawn from the seed)."""

    ambient_rgb: Tuple[float, float, float]  # sky light in shadow, fraction of full light
    exposure: float
    cast_rgb: Tuple[float, float, float]
    haze: float
    haze_rgb: Tuple[float, float, float]
    gamma: float
    blur_sigma_px: float
    noise_dn: float  # sensor noise std, in 1/255 of full scale (added before the gamma curve)
    texture_amp: float
    grain_amp: float
    grass_rgb: Tuple[float, float, float]
    soil_rgb: Tuple[float, float, float]
    vegetation: float  # 0 = bare/urban ground, 1 = lush
    facade_gain: float
    window_contrast: float

    @classmethod
    def random(cls, rng: np.random.Generator, clean: bool) -> Look:
        amb = rng.uniform(0.22, 0.5)
        tint = np.array([0.92, 1.0, 1.12]) * rng.uniform(0.95, 1.05, 3)
        grass = np.array([0.22, 0.36, 0.15]) * rng.uniform(0.8, 1.25) + rng.normal(0, 0.03, 3)
        soil = np.array([0.50, 0.45, 0.36]) * rng.uniform(0.8, 1.2) + rng.normal(0, 0.03, 3)
        look = cls(
            ambient_rgb=tuple(float(v) for v in np.clip(amb * tint, 0.1, 0.7)),
            exposure=float(rng.uniform(0.8, 1.2)),
            cast_rgb=tuple(float(v) for v in rng.uniform(0.9, 1.1, 3)),
            haze=float(rng.uniform(0.0, 0.12)),
            haze_rgb=tuple(
                float(v) for v in np.clip(np.array([0.7, 0.74, 0.8]) + rng.normal(0, 0.03, 3), 0, 1)
            ),
            gamma=float(rng.uniform(0.8, 1.25)),
            blur_sigma_px=float(rng.uniform(0.35, 1.3)),
            noise_dn=float(rng.uniform(0.5, 4.0)),
            texture_amp=float(rng.uniform(0.08, 0.3)),
            grain_amp=float(rng.uniform(0.02, 0.09)),
            grass_rgb=tuple(float(v) for v in np.clip(grass, 0.05, 0.9)),
            soil_rgb=tuple(float(v) for v in np.clip(soil, 0.05, 0.9)),
            vegetation=float(rng.uniform(0.1, 0.9)),
            facade_gain=float(rng.uniform(0.75, 1.15)),
            window_contrast=float(rng.uniform(0.55, 0.85)),
        )
        if clean:
            look = cls(
                **{
                    **look.__dict__,
                    "haze": 0.0,
                    "blur_sigma_px": 0.0,
                    "noise_dn": 0.0,
                    "texture_amp": 0.0,
                    "grain_amp": 0.0,
                    "exposure": 1.0,
                    "cast_rgb": (1.0, 1.0, 1.0),
                    "gamma": 1.0,
                }
            )
        return look


@dataclass
class SceneModel:
    """Everything needed to render any window of a scene, computed once from a :class:`SceneSpec`."""

    spec: SceneSpec
    view: ViewGeometry
    sun_azimuth_deg: float
    sun_elevation_deg: float
    transform: Affine
    crs: str
    look: Look
    layout: Layout
    px_per_m_height: Tuple[float, float]  # offset (dx, dy) px per metre of height
    shadow_per_m: Tuple[float, float]  # shadow (dx, dy) px per metre of height
    offsets: np.ndarray  # [N, 2] offsets px (per layout building)
    influence: np.ndarray  # [N, 4] x0 y0 x1 y1 the building can affect (footprint, roof, shadows), px
    footprint_box: np.ndarray  # [N, 4] x0 y0 x1 y1 of the footprint, px
    order: np.ndarray  # painter's order (far from the sensor first)
    seed_key: int
    _draws: Dict[int, BuildingDraw] = field(default_factory=dict, repr=False)

    @property
    def draw_context(self) -> DrawContext:
        ctx = self._draws.get(-1)
        if ctx is None:
            ctx = DrawContext(self)
            self._draws[-1] = ctx  # type: ignore[assignment]
        return ctx  # type: ignore[return-value]

    def release_draws(self, below_row: float) -> None:
        """Forget the cached draw lists of buildings that cannot reach rows at or below ``below_row``."""
        done = [i for i in self._draws if i >= 0 and self.influence[i, 3] < below_row]
        for i in done:
            del self._draws[i]

    def prepare_draws(self, idx: np.ndarray) -> None:
        """Prepare (in one vectorised batch) the draw lists of layout buildings ``idx`` not cached yet."""
        todo = [int(i) for i in idx if int(i) not in self._draws]
        if todo:
            blds = [self.layout.buildings[i] for i in todo]
            for i, bd in zip(todo, prepare_buildings(self, blds, self.offsets[todo])):
                self._draws[i] = bd

    def draw_list(self, i: int) -> BuildingDraw:
        """The prepared draw list of layout building ``i`` (computed once, then cached)."""
        bd = self._draws.get(i)
        if bd is None:
            bd = prepare_building(self, self.layout.buildings[i], self.offsets[i])
            self._draws[i] = bd
        return bd

    @property
    def shape(self) -> Tuple[int, int]:
        return self.spec.shape

    @property
    def transform_linear(self) -> np.ndarray:
        """2x2 matrix mapping pixel vectors to map vectors (east, north)."""
        t = self.transform
        return np.array([[t.a, t.b], [t.d, t.e]])

    @property
    def sensor_azimuth_deg(self) -> float:
        return float(sensor_azimuth_from_offset_angle(self.view.offset_angle_deg, self.transform))

    # light factors -------------------------------------------------------------------------------
    def sun_light(self) -> float:
        """Direct light on a horizontal surface (fraction), added to the ambient light."""
        return math.sin(math.radians(self.sun_elevation_deg))

    def horizontal_rgb(self, rgb) -> np.ndarray:
        """Linear colour of a sunlit horizontal surface of albedo ``rgb``."""
        amb = np.asarray(self.look.ambient_rgb)
        return np.asarray(rgb) * (amb + (1.0 - amb) * self.sun_light())

    def to_display(self, linear: np.ndarray) -> np.ndarray:
        """Map linear colours ``[..., C]`` through the look (exposure, cast, haze, gamma) to DN of the output dtype.

        Band handling follows ``spec.bands``; the sensor noise is not included. Used by the renderer and
        by tests that check the colour of a rendered surface.
        """
        lin = np.asarray(linear, dtype=np.float32)
        lin = _apply_look_linear(lin, self.look, self.spec.bands)
        return _quantise(lin, self.look.gamma, self.spec.dtype).astype(np.float64)


# -------------------------------------------------------------------------------------------------
# model construction
# -------------------------------------------------------------------------------------------------


def _origin(rng: np.random.Generator, crs: str, gsd: float) -> Tuple[float, float]:
    _zone, north = utm_zone(crs)
    x = rng.uniform(250_000.0, 750_000.0)
    y = rng.uniform(2_300_000.0, 5_500_000.0) if north else rng.uniform(6_000_000.0, 9_500_000.0)
    return float(np.round(x / gsd) * gsd), float(np.round(y / gsd) * gsd)


def build_model(spec: SceneSpec, footprints: Optional[Sequence[Tuple[object, float]]] = None) -> SceneModel:
    """Draw the view, sun, look and city layout of ``spec`` (deterministic for its seed).

    ``footprints``: optional ``[(polygon, height_m), ...]`` (shapely polygons in pixel coordinates)
    that replace the generated buildings (ground, roads and trees stay); for tests and custom scenes.
    Their footprints must not overlap.
    """
    spec = spec.validated()
    h_img, w_img = spec.shape
    ss = np.random.SeedSequence(int(spec.seed))
    rng_view, rng_layout, rng_look = (np.random.default_rng(s) for s in ss.spawn(3))
    offset_angle = (
        float(rng_view.uniform(0, 360)) if spec.offset_angle_deg is None else float(spec.offset_angle_deg)
    )
    sun_az = float(rng_view.uniform(0, 360)) if spec.sun_azimuth_deg is None else float(spec.sun_azimuth_deg)
    sun_el = (
        float(rng_view.uniform(32, 72)) if spec.sun_elevation_deg is None else float(spec.sun_elevation_deg)
    )
    gsd = float(spec.gsd_m)
    origin = spec.origin if spec.origin is not None else _origin(rng_view, spec.crs, gsd)
    transform = Affine(gsd, 0.0, float(origin[0]), 0.0, -gsd, float(origin[1]))
    view = ViewGeometry(float(spec.off_nadir_deg), float(offset_angle % 360.0), gsd)
    per_m = view.offset_px(1.0)
    bearing = math.radians(sun_az + 180.0)
    shadow_map = np.array([math.sin(bearing), math.cos(bearing)]) / math.tan(math.radians(sun_el))
    shadow_per_m = map_vector_to_pixel(shadow_map, transform)

    # layout region: the image grown on the sides from which leaning roofs and shadows reach into it
    def keep(height_m: float) -> Tuple[float, float, float, float]:
        # lean and shadow add up for shadows cast on lower roofs
        lean, shade = per_m * height_m, shadow_per_m * height_m
        lo = np.maximum(0.0, lean) + np.maximum(0.0, shade) + 8.0
        hi = np.maximum(0.0, -lean) + np.maximum(0.0, -shade) + 8.0
        return (-lo[0], -lo[1], w_img + hi[0], h_img + hi[1])

    # heights are clipped to the style's maximum, so nothing taller can lean or cast into the image
    layout = generate_layout(
        rng_layout, spec.style, gsd, keep(max_height_m(spec.style)), keep, detail=not spec.clean
    )
    if footprints is not None:
        layout.buildings = [
            _custom_building(k, poly, hgt, layout, rng_layout, spec.style)
            for k, (poly, hgt) in enumerate(footprints)
        ]

    # per-building view quantities; drop buildings that cannot affect the image
    hs = np.array([b.height_m for b in layout.buildings], dtype=np.float64)
    offsets = view.offset_px(hs).reshape(-1, 2)
    infl = np.zeros((len(hs), 4))
    fbox = np.zeros((len(hs), 4))
    cent = np.zeros((len(hs), 2))
    if len(hs):
        lens = [len(b.rings[0]) for b in layout.buildings]
        coords = np.concatenate([b.rings[0] for b in layout.buildings])
        starts = np.concatenate([[0], np.cumsum(lens)[:-1]])
        lo = np.minimum.reduceat(coords, starts, axis=0)
        hi = np.maximum.reduceat(coords, starts, axis=0)
        cent = np.add.reduceat(coords, starts, axis=0) / np.asarray(lens)[:, None]
        sh = shadow_per_m[None, :] * hs[:, None]
        zero = np.zeros_like(sh)
        # footprint + roof + ground shadow, and the shadow it casts on lower roofs (shadow + their lean)
        infl[:, :2] = lo + np.minimum(zero, offsets) + np.minimum(zero, sh) - 1.0
        infl[:, 2:] = hi + np.maximum(zero, offsets) + np.maximum(zero, sh) + 1.0
        fbox = np.concatenate([lo, hi], axis=1)
    inside = (infl[:, 2] > 0) & (infl[:, 0] < w_img) & (infl[:, 3] > 0) & (infl[:, 1] < h_img)
    idx = np.flatnonzero(inside)
    layout.buildings = [layout.buildings[i] for i in idx]
    for new_id, b in enumerate(layout.buildings, start=1):
        b.id = new_id
    offsets = offsets[idx]
    infl = infl[idx]
    hs = hs[idx]
    cent = cent[idx]
    fbox = fbox[idx]
    # painter's order: a surface point nearer to the sensor sits at a smaller ground position along the
    # offset direction (roofs lean away from the sensor), so draw larger projections first.
    u = np.asarray(view.offset_unit)
    if len(layout.buildings):
        key = cent @ u
        order = np.lexsort((np.arange(len(key)), -key))
    else:
        order = np.zeros(0, dtype=np.int64)
    look = Look.random(rng_look, spec.clean)
    return SceneModel(
        spec=spec,
        view=view,
        sun_azimuth_deg=sun_az % 360.0,
        sun_elevation_deg=sun_el,
        transform=transform,
        crs=str(spec.crs).upper(),
        look=look,
        layout=layout,
        px_per_m_height=(float(per_m[0]), float(per_m[1])),
        shadow_per_m=(float(shadow_per_m[0]), float(shadow_per_m[1])),
        offsets=offsets,
        influence=infl,
        footprint_box=fbox,
        order=order,
        seed_key=int(ss.generate_state(1, dtype=np.uint32)[0]),
    )


def _custom_building(k: int, poly, height_m: float, layout: Layout, rng: np.random.Generator, style: str):
    from .layout import LayoutBuilding, Palette

    if not (float(height_m) > 0.0):
        raise InputError(f"footprint {k}: height_m={height_m}; give a positive height in metres")
    if poly.is_empty or not poly.is_valid or poly.geom_type != "Polygon":
        raise InputError(f"footprint {k} is not a valid polygon; give a shapely Polygon in pixel coordinates")
    pal = Palette.random(rng, style)
    facade, glass = pal.facade(rng)
    rings = [np.asarray(poly.exterior.coords, dtype=np.float64)[:-1]]
    rings += [np.asarray(r.coords, dtype=np.float64)[:-1] for r in poly.interiors]
    return LayoutBuilding(
        id=k + 1,
        rings=rings,
        height_m=float(height_m),
        style=style,
        shape="custom",
        roof_type="flat",
        ridge_axis=None,
        roof_rgb=pal.roof(rng, style),
        facade_rgb=facade,
        glass=glass,
    )


# -------------------------------------------------------------------------------------------------
# drawing helpers
# -------------------------------------------------------------------------------------------------

_POOL_SIZE = 1 << 22
_POOL: List[np.ndarray] = []


def _noise_pool() -> np.ndarray:
    """A fixed pool of standard normal float32 values; windows take seeded slices (fast, deterministic)."""
    if not _POOL:
        _POOL.append(np.random.default_rng(20240613).standard_normal(_POOL_SIZE, dtype=np.float32))
    return _POOL[0]


def _pool_parts(n: int, rng: np.random.Generator) -> List[np.ndarray]:
    """``n`` standard normal values as consecutive seeded slices of the pool (each at most half of it)."""
    pool = _noise_pool()
    parts = []
    left = n
    while left > 0:
        k = min(left, _POOL_SIZE // 2)
        off = int(rng.integers(0, _POOL_SIZE - k))
        parts.append(pool[off : off + k])
        left -= k
    return parts


def _pool_noise(shape: Tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    """Standard normal noise of ``shape`` from seeded slices of the pool."""
    parts = _pool_parts(int(np.prod(shape)), rng)
    flat = parts[0] if len(parts) == 1 else np.concatenate(parts)
    return flat.reshape(shape)


class _Canvas:
    """Float image plus optional class / id buffers for one padded window."""

    def __init__(self, r0: int, c0: int, h: int, w: int, buffers: bool) -> None:
        self.r0, self.c0, self.h, self.w = r0, c0, h, w
        self.img = np.zeros((h, w, 3), dtype=np.float32)
        self.cls = np.zeros((h, w), dtype=np.uint8) if buffers else None
        self.ids = np.zeros((h, w), dtype=np.int32) if buffers else None
        self.roof_ids = np.zeros((h, w), dtype=np.int32)  # building id of each visible roof pixel
        self.origin = np.array([c0 + 0.5, r0 + 0.5])

    def fx(self, pts: np.ndarray) -> np.ndarray:
        """Scene px -> OpenCV fixed-point coordinates (pixel centres at integers)."""
        return np.round((np.asarray(pts, dtype=np.float64) - self.origin) * _ONE).astype(np.int32)

    def fill_fx(
        self, pts: List[np.ndarray], rgb, cls: Optional[int] = None, bid: int = 0, convex: bool = False
    ) -> None:
        """Fill fixed-point polygons (one polygon with holes, even-odd rule) or a convex polygon."""
        color = (float(rgb[0]), float(rgb[1]), float(rgb[2]))
        if convex:
            cv2.fillConvexPoly(self.img, pts[0], color, cv2.LINE_8, _SHIFT)
        else:
            cv2.fillPoly(self.img, pts, color, cv2.LINE_8, shift=_SHIFT)
        if self.cls is not None and cls is not None:
            if convex:
                cv2.fillConvexPoly(self.cls, pts[0], int(cls), cv2.LINE_8, _SHIFT)
                cv2.fillConvexPoly(self.ids, pts[0], int(bid), cv2.LINE_8, _SHIFT)
            else:
                cv2.fillPoly(self.cls, pts, int(cls), cv2.LINE_8, shift=_SHIFT)
                cv2.fillPoly(self.ids, pts, int(bid), cv2.LINE_8, shift=_SHIFT)


def _gray3(a: np.ndarray, dst: Optional[np.ndarray] = None) -> np.ndarray:
    """A one-band float image repeated into 3 bands (into ``dst`` where given)."""
    return cv2.cvtColor(a, cv2.COLOR_GRAY2BGR, dst=dst)


# -------------------------------------------------------------------------------------------------
# the renderer
# -------------------------------------------------------------------------------------------------


def render_window(model: SceneModel, window: Window, buffers: bool = False):
    """Render ``window`` of the scene. Returns ``(image, class_map, id_map)``.

    ``image`` is ``[h, w, C]`` in the spec's dtype and bands; the buffers are ``None`` unless
    ``buffers`` (class codes ``CLASS_*`` and building ids of visible roofs and facades).
    """
    r0, c0, h, w = (int(v) for v in window)
    look = model.look
    spec = model.spec
    pad = 0 if look.blur_sigma_px <= 0 else int(math.ceil(3.0 * look.blur_sigma_px)) + 1
    cv_ = _Canvas(r0 - pad, c0 - pad, h + 2 * pad, w + 2 * pad, buffers)
    win = (cv_.r0, cv_.c0, cv_.h, cv_.w)
    key = model.seed_key
    gsd = model.view.gsd_m
    rng = np.random.default_rng([key, 11, r0 & 0xFFFFFFFF, c0 & 0xFFFFFFFF])

    # ground (sunlit albedo): grass / soil mix, flat patches (yards, parks, roads, parking), cars
    amb = np.asarray(look.ambient_rgb, dtype=np.float64)
    gl = amb + (1.0 - amb) * model.sun_light()
    soil = np.asarray(look.soil_rgb) * gl
    # scratch buffers for the full-size steps below: an image and two planes (noise fields)
    spare = np.empty_like(cv_.img)
    plane, plane_tmp = np.empty((2, cv_.h, cv_.w), dtype=np.float32)
    if spec.clean:
        cv_.img[:] = soil.astype(np.float32)
    else:
        veg = fractal_noise(win, 40.0 / gsd, key + 1, 2, scratch=spare, out=plane, tmp=plane_tmp)
        veg -= np.float32((1.0 - look.vegetation) * 0.7)
        veg *= np.float32(3.0)
        np.clip(veg, 0.0, 1.0, out=veg)
        diff = np.asarray(look.grass_rgb) * gl - soil
        cv2.multiply(_gray3(veg, spare), tuple(float(v) for v in diff) + (0.0,), dst=cv_.img)
        cv2.add(cv_.img, tuple(float(v) for v in soil) + (0.0,), dst=cv_.img)
    for p in model.layout.patches:
        cls = CLASS_ROAD if p.kind in ("road", "sidewalk", "parking") else CLASS_GROUND
        cv_.fill_fx([cv_.fx(p.quad)], np.asarray(p.rgb) * gl, cls, 0, convex=True)
    cars = model.layout.cars
    if len(cars.quads):
        cq = cv_.fx(cars.quads.reshape(-1, 2)).reshape(-1, 4, 2)
        for q, rgb in zip(cq, (cars.rgb * gl).tolist()):
            cv_.fill_fx([q], rgb, CLASS_CAR, 0, convex=True)

    # cast shadows on the ground (sky light only), from buildings and trees
    sel = _select(model, win)
    model.prepare_draws(sel)
    draws = [model.draw_list(int(i)) for i in sel]
    off = np.array([cv_.c0 * _ONE, cv_.r0 * _ONE], dtype=np.int32)
    sh_vec = np.asarray(model.shadow_per_m)
    shadow = np.zeros((cv_.h, cv_.w), dtype=np.uint8)
    for bd in draws:
        draw_shadow(shadow, bd, off)
    trees = _trees_in(model, win)
    radii = np.rint(trees.radius_px * _ONE).astype(np.int64).tolist()  # fixed point (round half to even)
    for c, rr in zip(cv_.fx(trees.xy + sh_vec * trees.height_m[:, None] * 0.6).tolist(), radii):
        cv2.circle(shadow, (c[0], c[1]), rr, 255, -1, cv2.LINE_8, _SHIFT)
    gain = amb / gl  # shadowed ground keeps the sky light only
    dark = cv2.multiply(cv_.img, (float(gain[0]), float(gain[1]), float(gain[2]), 0.0), dst=spare)
    cv2.copyTo(dark, shadow, cv_.img)
    if buffers:
        cv_.cls[shadow > 0] = CLASS_SHADOW

    # trees: crown displaced by its own parallax, a lit highlight toward the sun
    per_m = np.asarray(model.px_per_m_height)
    sun_px = -sh_vec / (np.hypot(*sh_vec) + 1e-12)
    if len(trees.xy):
        crown = trees.xy + per_m * trees.height_m[:, None] * 0.8
        cc_all = cv_.fx(crown).tolist()
        hi_all = cv_.fx(crown + sun_px * trees.radius_px[:, None] * 0.3).tolist()
        rgbs = trees.rgb * gl
        crowns = zip(cc_all, hi_all, radii, (rgbs * 0.8).tolist(), (rgbs * 1.15).tolist())
        for (cx, cy), (hx, hy), rr, rgb_crown, rgb_lit in crowns:
            cv2.circle(cv_.img, (cx, cy), rr, tuple(rgb_crown), -1, cv2.LINE_8, _SHIFT)
            cv2.circle(cv_.img, (hx, hy), int(rr * 0.6), tuple(rgb_lit), -1, cv2.LINE_8, _SHIFT)
            if buffers:
                cv2.circle(cv_.cls, (cx, cy), rr, CLASS_TREE, -1, cv2.LINE_8, _SHIFT)
                cv2.circle(cv_.ids, (cx, cy), rr, 0, -1, cv2.LINE_8, _SHIFT)

    # buildings, far from the sensor first, then the shadows taller buildings cast on lower roofs
    for i, bd in zip(sel, draws):
        draw_building(cv_, bd, model.layout.buildings[i].id, off, CLASS_FACADE, CLASS_ROOF)
    _roof_shadows(cv_, model, sel, off, gain)

    # surface texture and grain (one multiplicative field), optics blur
    img = cv_.img
    if look.texture_amp > 0 or look.grain_amp > 0:
        f = fractal_noise(win, 6.0 / gsd, key + 2, 2, scratch=spare, out=plane, tmp=plane_tmp)
        f *= np.float32(2.0 * look.texture_amp)
        f += np.float32(1.0 - look.texture_amp)
        if look.grain_amp > 0:
            f += np.multiply(_pool_noise(f.shape, rng), np.float32(look.grain_amp), out=plane_tmp)
        cv2.multiply(img, _gray3(f, spare), dst=img)
    free = spare  # the full-size buffer not holding the image
    if look.blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), look.blur_sigma_px, dst=spare, borderType=cv2.BORDER_REFLECT)
        free = cv_.img
    img = img[pad : pad + h, pad : pad + w]

    # sensor: exposure, colour cast, haze, bands, noise, gamma, quantisation
    img = _apply_look_linear(img, look, spec.bands, scratch=free)
    if look.noise_dn > 0:
        # per pool slice (no concatenated copy); the slices are multiples of 16 values long but the
        # last, so every value takes the same (SIMD or scalar) path of scaleAdd as in one call
        flat = img.reshape(-1)
        a = 0
        for part in _pool_parts(flat.size, rng):
            dst = flat[a : a + len(part)]
            cv2.scaleAdd(part, look.noise_dn / 255.0, dst, dst=dst)
            a += len(part)
    out = _quantise(img, look.gamma, spec.dtype, overwrite=True)
    cls = ids = None
    if buffers:
        cls = cv_.cls[pad : pad + h, pad : pad + w].copy()
        ids = cv_.ids[pad : pad + h, pad : pad + w].copy()
    return out, cls, ids


_LUT_SIZE = 4096


def _apply_look_linear(
    lin: np.ndarray, look: Look, bands: str, scratch: Optional[np.ndarray] = None
) -> np.ndarray:
    """Exposure, colour cast and haze (and the panchromatic band sum), as one per-pixel affine map.

    ``scratch``: optional C-contiguous float32 buffer (not overlapping ``lin``) that an ``[H, W, 3]``
    input's result is written to where it is large enough (the result is then a view into it)."""
    gain = np.asarray(look.cast_rgb) * look.exposure * (1.0 - look.haze)
    haze = np.asarray(look.haze_rgb) * look.haze
    if bands == "pan":
        wts = np.array([0.25, 0.6, 0.15])
        mat = np.concatenate([wts * gain, [float(wts @ haze)]])[None, :]
    else:
        mat = np.concatenate([np.diag(gain), haze[:, None]], axis=1)
    lin = np.asarray(lin, dtype=np.float32)
    shape = lin.shape
    x = lin.reshape(-1, 1, 3) if lin.ndim != 3 else lin
    dst = None
    n_out = x.shape[0] * x.shape[1] * mat.shape[0]
    if (
        scratch is not None
        and lin.ndim == 3
        and scratch.dtype == np.float32
        and scratch.flags.c_contiguous
        and scratch.size >= n_out
    ):
        dst = scratch.reshape(-1)[:n_out].reshape(x.shape[:2] + ((mat.shape[0],) if mat.shape[0] > 1 else ()))
    out = cv2.transform(x, mat.astype(np.float32), dst=dst)
    if out.ndim == 2:
        out = out[..., None]
    return out.reshape(shape[:-1] + (out.shape[-1],))


def _quantise(lin: np.ndarray, gamma: float, dtype: str, overwrite: bool = False) -> np.ndarray:
    """Linear values ``[..., C]`` (about 0..1) -> display DN through a gamma curve, in ``dtype``.

    uint8: rounded to 8 bits, then an 8-bit gamma table; uint16: 4096 linear levels, gamma, 0..2047.
    ``overwrite``: a contiguous float32 ``lin`` may be used as scratch (its values are lost).
    """
    shape = lin.shape
    flat = np.ascontiguousarray(lin, dtype=np.float32).reshape(shape[0] if lin.ndim > 1 else 1, -1)
    if dtype == "uint8":
        table = np.round(np.linspace(0.0, 1.0, 256) ** (1.0 / gamma) * 255.0).astype(np.uint8)
        pos = cv2.max(flat, 0.0, dst=flat if overwrite else None)
        q = cv2.convertScaleAbs(pos, alpha=255.0)  # rounds and saturates
        return cv2.LUT(q, table).reshape(shape)
    table16 = np.round(np.linspace(0.0, 1.0, _LUT_SIZE) ** (1.0 / gamma) * UINT16_MAX_VALUE).astype(np.uint16)
    idx = flat * np.float32(_LUT_SIZE - 1)
    idx += np.float32(0.5)
    np.clip(idx, 0, _LUT_SIZE - 1, out=idx)
    return np.take(table16, idx.astype(np.uint16)).reshape(shape)


def _roof_shadows(
    cv_: _Canvas, model: SceneModel, sel: np.ndarray, off: np.ndarray, gain: np.ndarray
) -> None:
    """Darken the visible roof pixels of each building that taller neighbours shade.

    At the level of a roof of height ``h_r`` the shadow of a building of height ``h_b > h_r`` is its
    footprint swept by ``(h_b - h_r)`` times the shadow vector per metre; in the image that level is
    displaced by the roof's offset (so the test whether it meets the roof is done on footprints).
    """
    if len(sel) < 2:
        return
    import shapely

    blds = model.layout.buildings
    hs = np.array([blds[i].height_m for i in sel])
    fb = model.footprint_box[sel]
    s = np.asarray(model.shadow_per_m)
    full = s[None, :] * hs[:, None]
    sb = np.concatenate([fb[:, :2] + np.minimum(0.0, full), fb[:, 2:] + np.maximum(0.0, full)], axis=1)
    tree = shapely.STRtree(shapely.box(sb[:, 0], sb[:, 1], sb[:, 2], sb[:, 3]))
    roofs_k, casters = tree.query(shapely.box(fb[:, 0], fb[:, 1], fb[:, 2], fb[:, 3]), predicate="intersects")
    dz = hs[casters] - hs[roofs_k]
    keep = dz > 0.5
    roofs_k, casters, dz = roofs_k[keep], casters[keep], dz[keep]
    if not len(roofs_k):
        return
    # exact box test at the roof level
    sv = s[None, :] * dz[:, None]
    lo = fb[casters, :2] + np.minimum(0.0, sv)
    hi = fb[casters, 2:] + np.maximum(0.0, sv)
    ok = (
        (hi[:, 0] > fb[roofs_k, 0])
        & (lo[:, 0] < fb[roofs_k, 2])
        & (hi[:, 1] > fb[roofs_k, 1])
        & (lo[:, 1] < fb[roofs_k, 3])
    )
    roofs_k, casters, dz = roofs_k[ok], casters[ok], dz[ok]
    if not len(roofs_k):
        return
    order = np.argsort(roofs_k, kind="stable")
    roofs_k, casters, dz = roofs_k[order], casters[order], dz[order]
    v = model.offsets[sel]
    g = (float(gain[0]), float(gain[1]), float(gain[2]), 0.0)
    starts = np.flatnonzero(np.r_[True, roofs_k[1:] != roofs_k[:-1]])
    ends = np.r_[starts[1:], len(roofs_k)]
    for a, z in zip(starts, ends):
        k = int(roofs_k[a])
        rx0, ry0 = fb[k, 0] + v[k, 0] - cv_.c0, fb[k, 1] + v[k, 1] - cv_.r0
        rx1, ry1 = fb[k, 2] + v[k, 0] - cv_.c0, fb[k, 3] + v[k, 1] - cv_.r0
        c0, r0 = max(0, int(math.floor(rx0))), max(0, int(math.floor(ry0)))
        c1, r1 = min(cv_.w, int(math.ceil(rx1)) + 1), min(cv_.h, int(math.ceil(ry1)) + 1)
        if c1 <= c0 or r1 <= r0:
            continue
        mask = np.zeros((r1 - r0, c1 - c0), dtype=np.uint8)
        local_off = (
            off + np.array([c0 * _ONE, r0 * _ONE], dtype=np.int32) - np.round(v[k] * _ONE).astype(np.int32)
        )
        for j, d in zip(casters[a:z], dz[a:z]):
            ds = np.round(s * d * _ONE).astype(np.int32)
            fill_swept(mask, model.draw_list(int(sel[j])), ds, local_off)
        mask &= (cv_.roof_ids[r0:r1, c0:c1] == blds[sel[k]].id).view(np.uint8) * np.uint8(255)
        if mask.any():
            patch = cv_.img[r0:r1, c0:c1]
            cv2.copyTo(cv2.multiply(patch, g), mask, patch)


def _select(model: SceneModel, win: Window) -> np.ndarray:
    r0, c0, h, w = win
    f = model.influence
    if len(f) == 0:
        return np.zeros(0, dtype=np.int64)
    hit = (f[:, 2] > c0) & (f[:, 0] < c0 + w) & (f[:, 3] > r0) & (f[:, 1] < r0 + h)
    return model.order[hit[model.order]]


def _trees_in(model: SceneModel, win: Window):
    """The trees whose crown or shadow can reach ``win``."""
    r0, c0, h, w = win
    t = model.layout.trees
    grow = max(np.hypot(*model.px_per_m_height), np.hypot(*model.shadow_per_m))
    reach = t.radius_px + t.height_m * grow + 2
    x, y = t.xy[:, 0], t.xy[:, 1]
    return t.subset((x > c0 - reach) & (x < c0 + w + reach) & (y > r0 - reach) & (y < r0 + h + reach))
