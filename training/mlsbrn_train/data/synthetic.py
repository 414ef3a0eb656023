"""On-the-fly synthetic scenes from the core generator (:mod:`mlsbrn_geo.synthetic`).

Sample ``i`` is rendered from ``SceneSpec(seed=hash(seed, i), ...)`` with a style and an off-nadir angle
drawn from the same seed, so the stream is infinite, reproducible and resumable (see
:mod:`mlsbrn_train.data.stream`).
"""

from __future__ import annotations

from typing import Sequence, Tuple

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


class SyntheticSource:
    """Callable ``i -> Sample`` rendering scene ``i`` of an infinite seeded sequence."""

    def __init__(
        self,
        tile_size: int,
        seed: int,
        styles: Sequence[str] = ("suburb", "midrise"),
        gsd_m: float = 0.6,
        off_nadir_deg: Tuple[float, float] = (10.0, 35.0),
    ) -> None:
        from mlsbrn_geo.synthetic import SceneSpec, render_scene  # imported lazily: generator is optional

        self._spec, self._render = SceneSpec, render_scene
        self.tile_size, self.seed = int(tile_size), int(seed)
        self.styles, self.gsd_m, self.off_nadir = tuple(styles), float(gsd_m), tuple(off_nadir_deg)

    def spec(self, i: int):
        rng = sample_rng(self.seed, i, 3)
        return self._spec(
            size=(self.tile_size, self.tile_size),
            seed=int(rng.integers(0, 2**31 - 1)),
            style=str(self.styles[int(rng.integers(0, len(self.styles)))]),
            gsd_m=self.gsd_m,
            off_nadir_deg=float(rng.uniform(*self.off_nadir)),
            offset_angle_deg=float(rng.uniform(0.0, 360.0)),
        )

    def __call__(self, i: int) -> Sample:
        return scene_to_sample(self._render(self.spec(i)), name=f"synthetic-{self.seed}-{i}")
