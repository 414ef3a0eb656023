"""The in-memory record of one training image, before it becomes tensors.

Geometry is kept as polygons (continuous pixel coordinates, (0, 0) = top-left corner of the top-left
pixel) so that augmentations transform vertices, offsets and angles exactly; masks are rasterised last.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import List, Optional

import numpy as np

from mlsbrn_geo import view as view_geometry

from ..levels import level_of


@dataclass
class BuildingSample:
    """One building: polygons ``[V, 2]`` (x, y) px; ``offset_px`` roof - footprint; ``height_m``."""

    footprint: np.ndarray
    roof: Optional[np.ndarray] = None
    offset_px: Optional[np.ndarray] = None
    height_m: Optional[float] = None


@dataclass
class Sample:
    """One image ``[H, W, 3]`` uint8 RGB with its buildings.

    ``has_offsets`` / ``has_heights`` say what the annotation holds (they fix the supervision level);
    ``off_nadir_deg`` / ``offset_angle_deg`` are the image angles when the source states them.
    ``ignore_regions`` are polygons ``[V, 2]`` px (boxes, as the annotations give them) where detections
    are neither rewarded nor penalised: buildings whose roof is unknown (``ignore_flag``).
    """

    image: np.ndarray
    buildings: List[BuildingSample]
    gsd_m: float
    has_offsets: bool
    has_heights: bool
    off_nadir_deg: Optional[float] = None
    offset_angle_deg: Optional[float] = None
    name: str = ""
    ignore_regions: List[np.ndarray] = field(default_factory=list)
    extras: dict = field(default_factory=dict)

    @property
    def level(self) -> str:
        return level_of(self.has_offsets, self.has_heights)

    def copy(self, **changes) -> Sample:
        return replace(self, **changes)

    def image_angles(self):
        """(off_nadir_deg, offset_angle_deg) or (None, None): the stated angles when the source gives
        them (exact, synthetic), else derived from offsets + heights (the reference PBC target)."""
        if self.off_nadir_deg is not None and self.offset_angle_deg is not None:
            return float(self.off_nadir_deg), float(self.offset_angle_deg)
        if self.has_offsets and self.has_heights and self.buildings:
            offs = np.array([b.offset_px for b in self.buildings], dtype=np.float64).reshape(-1, 2)
            hs = np.array([b.height_m for b in self.buildings], dtype=np.float64)
            theta, phi = view_geometry.image_angles_from_offsets(offs, hs, self.gsd_m)
            if np.isfinite(theta) and np.isfinite(phi):
                return theta, phi
        return None, None
