"""On-the-fly synthetic scenes from the core generator (:mod:`mlsbrn_geo.synthetic`).

Sample ``i`` is rendered from ``SceneSpec(seed=hash(seed, i), ...)`` with a style and an off-nadir angle
drawn from the same seed, so the stream is infinite, reproducible and resumable (see
:mod:`mlsbrn_train.data.stream`).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Sequence, Tuple

import cv2
import numpy as np

from .sample import BuildingSample, Sample
from .stream import sample_rng


def _ring(poly) -> np.ndarray:
    return np.asarray(poly.exterior.coords, np.float64)[:-1]


def scene_to_sample(scene, name: str = "") -> Sample:
    """A rendered scene (``image``, ``buildings``, ``view``) -> :class:`Sample` (full X^OH annotation)."""
    img = np.asarray(scene.image)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    if img.dtype != np.uint8:
        img = np.clip(img.astype(np.float64) / max(float(img.max()), 1.0) * 255.0, 0, 255).astype(np.uint8)
    buildings = [
        BuildingSample(
            footprint=_ring(b.footprint),
            roof=_ring(b.roof),
            offset_px=np.asarray(b.offset_px, np.float64).reshape(2),
            height_m=float(b.height_m),
        )
        for b in scene.buildings
    ]
    return Sample(
        image=img[..., :3],
        buildings=buildings,
        gsd_m=float(scene.view.gsd_m),
        has_offsets=True,
        has_heights=True,
        off_nadir_deg=float(scene.view.off_nadir_deg),
        offset_angle_deg=float(scene.view.offset_angle_deg),
        name=name,
    )


def resample(s: Sample, size: int, gsd_m: float) -> Sample:
    """The sample resized to ``size`` x ``size`` pixels at ``gsd_m`` (the core's resampling of an image to
    the model GSD: area averaging when shrinking, linear when enlarging); polygons and offsets scaled."""
    h, w = s.image.shape[:2]
    if (h, w) == (size, size):
        return s.copy(gsd_m=gsd_m)
    f = size / w
    interp = cv2.INTER_AREA if f < 1 else cv2.INTER_LINEAR
    img = cv2.resize(s.image, (size, size), interpolation=interp)
    buildings = [
        replace(
            b,
            footprint=b.footprint * f,
            roof=None if b.roof is None else b.roof * f,
            offset_px=None if b.offset_px is None else b.offset_px * f,
        )
        for b in s.buildings
    ]
    return s.copy(image=img, buildings=buildings, gsd_m=gsd_m)


class SyntheticSource:
    """Callable ``i -> Sample`` rendering scene ``i`` of an infinite seeded sequence.

    ``native_gsd_m`` (min, max): each scene is rendered at a GSD drawn from it (covering the same ground
    as the tile) and resampled to ``gsd_m``, as the core resamples a 0.3 or 1.0 m image for a 0.5 m model.
    """

    def __init__(
        self,
        tile_size: int,
        seed: int,
        styles: Sequence[str] = ("suburb", "midrise"),
        gsd_m: float = 0.6,
        off_nadir_deg: Tuple[float, float] = (10.0, 35.0),
        native_gsd_m: Sequence[float] = (),
    ) -> None:
        from mlsbrn_geo.synthetic import SceneSpec, render_scene  # imported lazily: generator is optional

        self._spec, self._render = SceneSpec, render_scene
        self.tile_size, self.seed = int(tile_size), int(seed)
        self.styles, self.gsd_m, self.off_nadir = tuple(styles), float(gsd_m), tuple(off_nadir_deg)
        self.native_gsd = tuple(float(g) for g in native_gsd_m) or (self.gsd_m, self.gsd_m)

    def spec(self, i: int):
        rng = sample_rng(self.seed, i, 3)
        seed = int(rng.integers(0, 2**31 - 1))
        style = str(self.styles[int(rng.integers(0, len(self.styles)))])
        off_nadir = float(rng.uniform(*self.off_nadir))
        angle = float(rng.uniform(0.0, 360.0))
        gsd = float(rng.uniform(*self.native_gsd)) if self.native_gsd[1] > self.native_gsd[0] else self.gsd_m
        side = max(32, int(round(self.tile_size * self.gsd_m / gsd)))
        return self._spec(
            size=(side, side),
            seed=seed,
            style=style,
            gsd_m=gsd,
            off_nadir_deg=off_nadir,
            offset_angle_deg=angle,
        )

    def __call__(self, i: int) -> Sample:
        s = scene_to_sample(self._render(self.spec(i)), name=f"synthetic-{self.seed}-{i}")
        return resample(s, self.tile_size, self.gsd_m)
