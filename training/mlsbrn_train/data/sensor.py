"""Domain randomisation toward real sensors, on a :class:`Sample` (the geometry is never changed).

The generator's scenes are clean, saturated RGB at one look; real inputs are often a single
panchromatic band stretched from 11 bits, with dark or bright roofs of any colour, tree canopy next to
and over low houses, haze, sensor blur, noise and compression artefacts. Each part below draws its own
parameters from ``rng``; :func:`sensor_look` applies them with the probabilities of
:class:`~mlsbrn_train.config.SensorConfig`. Labels stay as they are: a roof under a tree is still a roof
(as annotators draw it).

Units: image values 0..255 (uint8 in, uint8 out), lengths in pixels unless a name says ``_m``.
"""

from __future__ import annotations

from typing import Tuple

import cv2
import numpy as np

from ..config import SensorConfig
from .sample import Sample
from .targets import rasterize

#: spectral weights (R, G, B) of a panchromatic band around which draws are made (WorldView-like)
PAN_WEIGHTS = (0.25, 0.55, 0.2)


def is_grey(x: np.ndarray) -> bool:
    """Whether an ``[H, W, C]`` image has one value per pixel in every band (a panchromatic tile as the
    core feeds it to the model: the band repeated)."""
    return x.ndim == 3 and x.shape[2] > 1 and bool((x == x[..., :1]).all())


def _smooth_noise(shape: Tuple[int, int], sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Zero-mean, unit-std Gaussian noise blurred with ``sigma`` pixels, float32 ``[H, W]``."""
    n = rng.standard_normal(shape).astype(np.float32)
    if sigma > 0.3:
        n = cv2.GaussianBlur(n, (0, 0), sigma)
    sd = float(n.std())
    return n / sd if sd > 0 else n


def recolour_roofs(x: np.ndarray, s: Sample, rng: np.random.Generator, fraction: float) -> np.ndarray:
    """Give about ``fraction`` of the roofs another brightness or colour (texture kept): dark, bright
    or any hue. ``x``: float32 ``[H, W, 3]`` 0..255, changed in place and returned."""
    h, w = x.shape[:2]
    for b in s.buildings:
        ring = b.roof if b.roof is not None else b.footprint
        if ring is None or len(ring) < 3 or rng.random() >= fraction:
            continue
        sel = rasterize(np.asarray(ring), (h, w)).astype(bool)
        if not sel.any():
            continue
        px = x[sel]
        lum = px.mean(1, keepdims=True)
        mode = rng.random()
        if mode < 0.4:  # dark roof (bitumen, slate, dark tiles)
            target = rng.uniform(15, 70)
        elif mode < 0.7:  # bright roof (metal, concrete, white membrane)
            target = rng.uniform(170, 250)
        else:  # any colour at the roof's own brightness
            target = float(lum.mean())
        colour = rng.dirichlet((1.5, 1.5, 1.5)) * 3.0
        texture = (lum - lum.mean()) * rng.uniform(0.5, 1.5)
        x[sel] = np.clip(target * colour[None, :] + texture, 0, 255)
    return x


def add_trees(x: np.ndarray, s: Sample, rng: np.random.Generator, density: float) -> np.ndarray:
    """Tree crowns with their shadows, half of them beside or over buildings. ``density``: crowns per
    10,000 px^2. Crowns are 3-8 m across at the sample's GSD."""
    h, w = x.shape[:2]
    n = int(rng.poisson(density * h * w / 1e4))
    if n == 0:
        return x
    centres = rng.uniform(0, 1, (n, 2)) * np.array([w, h])
    rings = [np.asarray(b.footprint) for b in s.buildings if b.footprint is not None and len(b.footprint)]
    if rings:
        near = rng.random(n) < 0.5
        for i in np.where(near)[0]:
            ring = rings[int(rng.integers(0, len(rings)))]
            centres[i] = ring[int(rng.integers(0, len(ring)))] + rng.normal(0, 4, 2)
    radii = rng.uniform(1.5, 4.0, n) / max(s.gsd_m, 1e-3)
    canopy = np.zeros((h, w), np.float32)
    shade = np.zeros((h, w), np.float32)
    sun = rng.uniform(0, 2 * np.pi)
    sdx, sdy = np.cos(sun), np.sin(sun)
    for (cx, cy), r in zip(centres, radii):
        ax = (int(round(r * rng.uniform(0.8, 1.2))), int(round(r * rng.uniform(0.8, 1.2))))
        cv2.ellipse(shade, (int(cx + sdx * r), int(cy + sdy * r)), ax, 0, 0, 360, 1.0, -1)
        cv2.ellipse(canopy, (int(cx), int(cy)), ax, float(rng.uniform(0, 180)), 0, 360, 1.0, -1)
    soft = rng.uniform(0.6, 1.5)
    shade = cv2.GaussianBlur(shade, (0, 0), soft)[..., None]
    canopy = cv2.GaussianBlur(canopy, (0, 0), soft)[..., None]
    x *= 1.0 - 0.55 * shade
    leaf = np.array([rng.uniform(25, 60), rng.uniform(35, 80), rng.uniform(20, 50)], np.float32)
    grain = np.clip(1.0 + 0.4 * _smooth_noise((h, w), rng.uniform(0.6, 1.6), rng)[..., None], 0.2, 2.0)
    crown = leaf[None, None, :] * grain
    return x * (1.0 - canopy) + crown * canopy


def _window(centres, radii, size_hw: Tuple[int, int]):
    """The image window around discs (integer ``(x, y)`` centres, radii, px) clipped to ``size_hw``:
    ``((row slice, col slice), (x0, y0))``, or ``None`` where nothing of them is inside."""
    c = np.asarray(centres, np.int64).reshape(-1, 2)
    r = np.asarray(radii, np.int64).reshape(-1, 1)
    (x0, y0), (x1, y1) = np.maximum((c - r - 1).min(0), 0), np.minimum((c + r + 2).max(0), size_hw[::-1])
    if x0 >= x1 or y0 >= y1:
        return None
    return (slice(int(y0), int(y1)), slice(int(x0), int(x1))), (int(x0), int(y0))


def add_tree_groups(x: np.ndarray, s: Sample, rng: np.random.Generator) -> np.ndarray:
    """Park and avenue trees on open ground: 1-4 groups (a row or a clump) of 2-6 crowns 10-22 m
    across, each crown lumpy (several lobes), lit toward the sun, with a strong leaf texture and its
    shadow. The generator's crowns are 3-10 m; a real sensor's canopy is often far larger, and without it
    a large dark textured blob is never shown as ground. A crown is not drawn where a tenth or more of
    its reach (1.4 x its radius) lies on a building's footprint or roof: these are negatives, never over
    labels.
    ``x``: float32 ``[H, W, 3]`` 0..255."""
    h, w = x.shape[:2]
    built = np.zeros((h, w), np.uint8)
    for b in s.buildings:
        for ring in (b.footprint, b.roof):
            if ring is not None and len(ring) >= 3:
                built |= rasterize(np.asarray(ring), (h, w)).astype(np.uint8)
    gsd = max(s.gsd_m, 1e-3)
    sun = rng.uniform(0, 2 * np.pi)
    sun_v = np.array([np.cos(sun), np.sin(sun)])
    canopy = np.zeros((h, w), np.float32)
    light = np.zeros((h, w), np.float32)
    shade = np.zeros((h, w), np.float32)
    for _ in range(int(rng.integers(1, 5))):
        n, start = int(rng.integers(2, 7)), rng.uniform(0, 1, 2) * np.array([w, h])
        along = rng.uniform(0, 2 * np.pi)
        row = rng.random() < 0.5  # an avenue row, else a clump
        for k in range(n):
            r = rng.uniform(5.0, 11.0) / gsd
            if row:
                c = start + k * 1.6 * r * np.array([np.cos(along), np.sin(along)])
            else:
                c = start + rng.normal(0, 1.2 * r, 2)
            ci = (int(c[0]), int(c[1]))
            reach = _window(ci, [int(1.4 * r)], (h, w))  # the reach of its lobes
            if reach is None:
                continue
            (ys, xs), (ox, oy) = reach
            disc = np.zeros((ys.stop - ys.start, xs.stop - xs.start), np.uint8)
            cv2.circle(disc, (ci[0] - ox, ci[1] - oy), int(1.4 * r), 1, -1)
            area = int(disc.sum())
            if area == 0 or (disc & built[ys, xs]).sum() > 0.1 * area:
                continue
            cv2.circle(shade, (int(c[0] + sun_v[0] * 0.8 * r), int(c[1] + sun_v[1] * 0.8 * r)), int(r), 1.0, -1)
            lobes = []
            for _lobe in range(int(rng.integers(4, 8))):
                lc = c + rng.normal(0, 0.35 * r, 2)
                lobes.append(((int(lc[0]), int(lc[1])), int(r * rng.uniform(0.45, 0.7))))
            win = _window([lc for lc, _ in lobes], [lr for _, lr in lobes], (h, w))
            if win is None:
                continue
            (ys, xs), (ox, oy) = win
            crown = np.zeros((ys.stop - ys.start, xs.stop - xs.start), np.float32)
            for (lx, ly), lr in lobes:
                cv2.circle(crown, (lx - ox, ly - oy), lr, 1.0, -1)
            canopy[ys, xs] = np.maximum(canopy[ys, xs], crown)
            # brighter on the sun's side of the crown, -1..1 across it
            yy, xx = np.mgrid[ys, xs].astype(np.float32)
            tilt = ((xx - c[0]) * -sun_v[0] + (yy - c[1]) * -sun_v[1]) / r
            light[ys, xs] = np.where(crown > 0, np.clip(tilt, -1, 1), light[ys, xs])
    if not canopy.any():
        return x
    soft = rng.uniform(0.8, 2.0)
    shade = cv2.GaussianBlur(shade, (0, 0), 2 * soft)[..., None] * (1.0 - canopy[..., None])
    canopy = cv2.GaussianBlur(canopy, (0, 0), soft)[..., None]
    x *= 1.0 - rng.uniform(0.35, 0.65) * shade
    leaf = np.array([rng.uniform(20, 70), rng.uniform(30, 90), rng.uniform(15, 55)], np.float32)
    grain = 0.6 * _smooth_noise((h, w), rng.uniform(1.0, 2.5), rng) + 0.4 * _smooth_noise((h, w), 0.6, rng)
    tex = np.clip(1.0 + 0.45 * grain + 0.35 * light, 0.15, 2.5)[..., None]
    return x * (1.0 - canopy) + leaf[None, None, :] * tex * canopy


def clutter(x: np.ndarray, rng: np.random.Generator, amplitude: float) -> np.ndarray:
    """Multiplicative texture at two scales (ground clutter, roof detail the generator lacks)."""
    h, w = x.shape[:2]
    n = 0.6 * _smooth_noise((h, w), rng.uniform(0.5, 1.2), rng) + 0.4 * _smooth_noise((h, w), 4.0, rng)
    return x * (1.0 + amplitude * n[..., None])


def to_pan(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A panchromatic band from RGB (random spectral weights, vegetation brightened as the near-infrared
    part of a real pan band does), quantised to 11 bits and stretched to 0..255 with the 2-98 %
    percentiles, as the core stretches a 16-bit scene; replicated to 3 channels."""
    wts = np.asarray(PAN_WEIGHTS) * rng.uniform(0.7, 1.3, 3)
    wts = wts / wts.sum()
    grey = x @ wts.astype(np.float32)
    green = np.maximum(x[..., 1] - np.maximum(x[..., 0], x[..., 2]), 0.0)
    grey = grey + rng.uniform(0.0, 1.5) * green
    dn = np.round(grey / 255.0 * rng.uniform(600, 2047))  # 11-bit digital numbers, a random exposure
    lo, hi = np.percentile(dn, (2.0, 98.0))
    grey = np.clip((dn - lo) * (255.0 / max(hi - lo, 1.0)), 0, 255)
    return np.repeat(grey[..., None], 3, axis=2)


def haze(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    a = rng.uniform(0.05, 0.4)
    return x * (1.0 - a) + a * rng.uniform(150, 230)


def blur(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    return cv2.GaussianBlur(x, (0, 0), rng.uniform(0.4, 1.6))


def noise(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Signal-dependent (shot) plus read noise, in 0..255 units; one draw per pixel for a grey tile
    (a panchromatic band stays one band)."""
    sd = np.sqrt(rng.uniform(0.0, 0.15) * np.maximum(x, 0) + rng.uniform(1.0, 16.0))
    shape = (*x.shape[:2], 1) if is_grey(x) else x.shape
    return x + rng.standard_normal(shape).astype(np.float32) * sd.astype(np.float32)


def jpeg(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """JPEG round trip at quality 30..90 (uint8 in and out)."""
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(30, 91))])
    return cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if ok else img


def sensor_look(s: Sample, cfg: SensorConfig, rng: np.random.Generator) -> Sample:
    """Apply the randomised parts with the probabilities of ``cfg`` (scene content first, then the
    sensor: band, haze, blur, noise, compression)."""
    x = s.image.astype(np.float32)
    if rng.random() < cfg.roofs:
        x = recolour_roofs(x, s, rng, rng.uniform(0.3, 1.0))
    if rng.random() < cfg.trees:
        x = add_trees(x, s, rng, rng.uniform(0.5, 4.0))
    if cfg.tree_groups > 0 and rng.random() < cfg.tree_groups:  # no draw when off: older recipes unchanged
        x = add_tree_groups(x, s, rng)
    if rng.random() < cfg.clutter:
        x = clutter(x, rng, rng.uniform(0.05, 0.25))
    x = np.clip(x, 0, 255)
    if rng.random() < cfg.pan:
        x = to_pan(x, rng)
    if rng.random() < cfg.haze:
        x = haze(x, rng)
    if rng.random() < cfg.blur:
        x = blur(x, rng)
    if rng.random() < cfg.noise:
        x = noise(x, rng)
    img = (np.clip(x, 0, 255) + 0.5).astype(np.uint8)
    if rng.random() < cfg.jpeg:
        img = jpeg(img, rng)
    return s.copy(image=np.ascontiguousarray(img))


__all__ = ["sensor_look", "to_pan", "recolour_roofs", "add_trees", "add_tree_groups"]
