"""Augmentations on :class:`Sample` that keep offsets and image angles right.

Each transform maps the image, every polygon vertex and every offset vector with the same map; the
stated image offset angle is re-derived from the transformed unit vector with
:func:`mlsbrn_geo.view.offset_angle_deg`, and scale changes update the GSD (metres per pixel), so
heights (metres) and the off-nadir angle are unchanged.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Callable, List, Optional

import cv2
import numpy as np
from shapely.geometry import Polygon, box

from mlsbrn_geo import view as view_geometry

from ..config import AugmentConfig
from .sample import BuildingSample, Sample
from .sensor import is_grey, sensor_look

PointMap = Callable[[np.ndarray], np.ndarray]


def _map_sample(
    s: Sample, image: np.ndarray, pts: PointMap, vec: PointMap, gsd_m: Optional[float] = None
) -> Sample:
    buildings = [
        BuildingSample(
            footprint=pts(b.footprint),
            roof=None if b.roof is None else pts(b.roof),
            offset_px=None if b.offset_px is None else vec(np.asarray(b.offset_px, np.float64)[None])[0],
            height_m=b.height_m,
        )
        for b in s.buildings
    ]
    angle = s.offset_angle_deg
    if angle is not None:
        phi = np.radians(angle)
        angle = float(view_geometry.offset_angle_deg(vec(np.array([[np.cos(phi), np.sin(phi)]]))[0]))
    regions = [pts(np.asarray(r, np.float64)) for r in s.ignore_regions]
    return s.copy(
        image=image,
        buildings=buildings,
        offset_angle_deg=angle,
        gsd_m=gsd_m or s.gsd_m,
        ignore_regions=regions,
    )


def hflip(s: Sample) -> Sample:
    """Mirror left-right: x -> W - x, dx -> -dx."""
    w = s.image.shape[1]
    return _map_sample(
        s,
        np.ascontiguousarray(s.image[:, ::-1]),
        lambda p: np.stack([w - p[:, 0], p[:, 1]], 1),
        lambda v: np.stack([-v[:, 0], v[:, 1]], 1),
    )


def vflip(s: Sample) -> Sample:
    """Mirror top-bottom: y -> H - y, dy -> -dy."""
    h = s.image.shape[0]
    return _map_sample(
        s,
        np.ascontiguousarray(s.image[::-1]),
        lambda p: np.stack([p[:, 0], h - p[:, 1]], 1),
        lambda v: np.stack([v[:, 0], -v[:, 1]], 1),
    )


def rot90(s: Sample, k: int = 1) -> Sample:
    """Rotate by ``k`` x 90 deg like ``np.rot90`` (counter-clockwise on screen): (x, y) -> (y, W - x)."""
    out = s
    for _ in range(k % 4):
        w = out.image.shape[1]
        out = _map_sample(
            out,
            np.ascontiguousarray(np.rot90(out.image)),
            lambda p, w=w: np.stack([p[:, 1], w - p[:, 0]], 1),
            lambda v: np.stack([v[:, 1], -v[:, 0]], 1),
        )
    return out


def _clip_poly(p: np.ndarray, window) -> Optional[np.ndarray]:
    g = Polygon(p).buffer(0).intersection(window)
    if g.is_empty or g.area < 1.0:
        return None
    if g.geom_type != "Polygon":
        g = max(getattr(g, "geoms", [g]), key=lambda q: getattr(q, "area", 0.0))
        if g.geom_type != "Polygon":
            return None
    return np.asarray(g.exterior.coords)[:-1]


def scale(s: Sample, factor: float, rng: np.random.Generator, min_keep: float = 0.5) -> Sample:
    """Resize by ``factor`` (GSD / factor), then crop or zero-pad back to the tile size at a random place.

    Buildings keeping less than ``min_keep`` of their footprint area in the tile are dropped; the rest
    are clipped to the tile (their offsets and heights unchanged).
    """
    h, w = s.image.shape[:2]
    nh, nw = max(1, int(round(h * factor))), max(1, int(round(w * factor)))
    fx, fy = nw / w, nh / h
    img = cv2.resize(s.image, (nw, nh), interpolation=cv2.INTER_LINEAR if factor > 1 else cv2.INTER_AREA)
    ox = int(rng.integers(0, nw - w + 1)) if nw > w else -int(rng.integers(0, w - nw + 1))
    oy = int(rng.integers(0, nh - h + 1)) if nh > h else -int(rng.integers(0, h - nh + 1))
    canvas = np.zeros((h, w) + s.image.shape[2:], s.image.dtype)
    sx0, sy0 = max(ox, 0), max(oy, 0)
    dx0, dy0 = max(-ox, 0), max(-oy, 0)
    cw, ch = min(nw - sx0, w - dx0), min(nh - sy0, h - dy0)
    canvas[dy0 : dy0 + ch, dx0 : dx0 + cw] = img[sy0 : sy0 + ch, sx0 : sx0 + cw]
    mapped = _map_sample(
        s,
        canvas,
        lambda p: np.stack([p[:, 0] * fx - ox, p[:, 1] * fy - oy], 1),
        lambda v: np.stack([v[:, 0] * fx, v[:, 1] * fy], 1),
        gsd_m=s.gsd_m / np.sqrt(fx * fy),
    )
    window = box(0, 0, w, h)
    kept: List[BuildingSample] = []
    for b in mapped.buildings:
        full = Polygon(b.footprint).area
        fp = _clip_poly(b.footprint, window)
        if fp is None or Polygon(fp).area < min_keep * max(full, 1e-9):
            continue
        roof = _clip_poly(b.roof, window) if b.roof is not None else None
        kept.append(replace(b, footprint=fp, roof=roof if roof is not None else b.roof))
    return mapped.copy(buildings=kept)


def photometric(s: Sample, rng: np.random.Generator) -> Sample:
    """Brightness, contrast, per-channel gain, gamma and Gaussian noise (geometry untouched). A grey
    tile stays grey: one gain and one noise value for all its bands, as a panchromatic image reaches the
    model at inference."""
    x = s.image.astype(np.float32) / 255.0
    bands = 1 if is_grey(x) else x.shape[2]
    x = x * rng.uniform(0.75, 1.25) + rng.uniform(-0.08, 0.08)
    x = x * rng.uniform(0.9, 1.1, size=(1, 1, bands))
    mean = x.mean()
    x = (x - mean) * rng.uniform(0.8, 1.2) + mean
    x = np.clip(x, 0, 1) ** rng.uniform(0.8, 1.25)
    x = x + rng.normal(0, rng.uniform(0, 0.02), size=(*x.shape[:2], bands))
    return s.copy(image=(np.clip(x, 0, 1) * 255 + 0.5).astype(np.uint8))


def augment(s: Sample, cfg: AugmentConfig, rng: np.random.Generator) -> Sample:
    """Random flips, 90 deg rotations (square tiles), scale jitter, the sensor look
    (:func:`~mlsbrn_train.data.sensor.sensor_look`) and photometric changes."""
    lo, hi = cfg.scale_jitter
    if hi > lo or lo != 1.0:
        f = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
        if abs(f - 1.0) > 1e-3:
            s = scale(s, f, rng)
    if rng.random() < cfg.hflip:
        s = hflip(s)
    if rng.random() < cfg.vflip:
        s = vflip(s)
    if s.image.shape[0] == s.image.shape[1] and rng.random() < cfg.rot90:
        s = rot90(s, int(rng.integers(1, 4)))
    s = sensor_look(s, cfg.sensor, rng)
    if rng.random() < cfg.photometric:
        s = photometric(s, rng)
    return s
