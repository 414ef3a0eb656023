"""Scene specification and city styles of the synthetic off-nadir generator.

A :class:`SceneSpec` fully determines a scene: the same spec (same seed) renders identical bytes.
Angles are degrees, lengths metres unless a name says ``_px``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Dict, Optional, Tuple, Union

import numpy as np

from ..errors import InputError

#: City styles: low-rise suburb, mid-rise blocks, dense high-rise up to 250 m, and a per-block mix. The
#: held-out benchmark splits (benchmarks/accuracy.py) are made of these four.
STYLES: Tuple[str, ...] = ("suburb", "midrise", "highrise", "mixed")
#: Styles added after the benchmark splits were fixed: attached terraced rows (synthetic/terraced.py).
EXTRA_STYLES: Tuple[str, ...] = ("terraced",)
#: Every style a scene can have.
ALL_STYLES: Tuple[str, ...] = STYLES + EXTRA_STYLES

BANDS = ("rgb", "pan")
DTYPES = ("uint8", "uint16")

#: Value range of the uint16 output (11-bit, like WorldView / Pleiades products).
UINT16_MAX_VALUE = 2047


@dataclass(frozen=True)
class StyleParams:
    """Layout parameters of one city style (metres)."""

    block_m: Tuple[float, float]  # street spacing range
    road_m: Tuple[float, float]  # road width range
    lot_m: Tuple[float, float]  # lot side range
    height_m: Tuple[float, float]  # (min, max) building height
    height_median_m: float  # median of the log-normal height distribution
    height_sigma: float  # log-normal sigma
    fill: Tuple[float, float]  # fraction of a lot's side the footprint takes
    occupancy: float  # probability that a lot holds a building
    shapes: Dict[str, float]  # footprint shape -> weight
    gable: float  # probability of a gabled roof (rectangular footprints only)
    trees: float  # tree density (trees per 100 m^2 of free ground)
    park: float  # probability that a block is a park
    parking: float  # probability that a block is a parking lot


STYLE_PARAMS: Dict[str, StyleParams] = {
    "suburb": StyleParams(
        block_m=(70.0, 140.0),
        road_m=(7.0, 12.0),
        lot_m=(16.0, 30.0),
        height_m=(3.0, 14.0),
        height_median_m=6.5,
        height_sigma=0.35,
        fill=(0.45, 0.75),
        occupancy=0.85,
        shapes={"rect": 0.6, "L": 0.25, "T": 0.1, "round": 0.05},
        gable=0.6,
        trees=0.35,
        park=0.08,
        parking=0.03,
    ),
    "midrise": StyleParams(
        block_m=(90.0, 180.0),
        road_m=(10.0, 22.0),
        lot_m=(22.0, 60.0),
        height_m=(8.0, 80.0),
        height_median_m=22.0,
        height_sigma=0.45,
        fill=(0.55, 0.85),
        occupancy=0.85,
        shapes={"rect": 0.4, "L": 0.2, "T": 0.12, "U": 0.12, "courtyard": 0.12, "round": 0.04},
        gable=0.08,
        trees=0.12,
        park=0.06,
        parking=0.06,
    ),
    "highrise": StyleParams(
        block_m=(110.0, 200.0),
        road_m=(14.0, 28.0),
        lot_m=(30.0, 65.0),
        height_m=(30.0, 250.0),
        height_median_m=80.0,
        height_sigma=0.5,
        fill=(0.45, 0.75),
        occupancy=0.8,
        shapes={"rect": 0.45, "L": 0.12, "T": 0.08, "U": 0.05, "courtyard": 0.05, "round": 0.25},
        gable=0.0,
        trees=0.06,
        park=0.05,
        parking=0.04,
    ),
    # lot_m: house widths along a row; gable: probability that a row has a gabled roof (else flat);
    # height_m bounds the rows' heights (terraced.py draws them); fill and shapes are not used
    "terraced": StyleParams(
        block_m=(55.0, 110.0),
        road_m=(6.0, 10.0),
        lot_m=(4.5, 7.0),
        height_m=(5.0, 15.0),
        height_median_m=9.0,
        height_sigma=0.2,
        fill=(1.0, 1.0),
        occupancy=0.97,
        shapes={"rect": 1.0},
        gable=0.65,
        trees=0.6,
        park=0.04,
        parking=0.03,
    ),
}


def max_height_m(style: str) -> float:
    """Tallest building a style can hold (metres)."""
    if style == "mixed":
        return max(p.height_m[1] for p in STYLE_PARAMS.values())
    return STYLE_PARAMS[style].height_m[1]


@dataclass(frozen=True)
class SceneSpec:
    """What to render. ``None`` angles are drawn from ``seed``.

    Attributes:
        size: (height, width) in pixels; an int means square.
        seed: random seed; the same spec renders identical bytes.
        style: one of :data:`STYLES`.
        gsd_m: ground sampling distance, metres per pixel (0.3 .. 1.0).
        off_nadir_deg: ground incidence angle of the view, degrees (0 .. 45).
        offset_angle_deg: image direction of roof-minus-footprint offsets (0 = +x, 90 = +y).
        sun_azimuth_deg: bearing from the ground to the sun, clockwise from north.
        sun_elevation_deg: sun elevation above the horizon (25 .. 85).
        bands: ``"rgb"`` (3 bands) or ``"pan"`` (one panchromatic band).
        dtype: ``"uint8"`` (0..255) or ``"uint16"`` (0..2047, 11-bit).
        crs: a projected UTM CRS (``"EPSG:326xx"`` / ``"EPSG:327xx"``); the origin is drawn from ``seed``.
        origin: optional (map x, map y) of the top-left corner; ``None`` draws a plausible one.
        clean: render without texture, noise, blur, clutter and colour jitter (for tests and debugging).
    """

    size: Union[int, Tuple[int, int]] = (1024, 1024)
    seed: int = 0
    style: str = "midrise"
    gsd_m: float = 0.5
    off_nadir_deg: float = 20.0
    offset_angle_deg: Optional[float] = None
    sun_azimuth_deg: Optional[float] = None
    sun_elevation_deg: Optional[float] = None
    bands: str = "rgb"
    dtype: str = "uint8"
    crs: str = "EPSG:32650"
    origin: Optional[Tuple[float, float]] = None
    clean: bool = False

    @property
    def shape(self) -> Tuple[int, int]:
        """(height, width) in pixels."""
        if isinstance(self.size, (int, np.integer)):
            return int(self.size), int(self.size)
        h, w = self.size
        return int(h), int(w)

    def validated(self) -> SceneSpec:
        """Check every field; raise :class:`InputError` naming the field and the allowed values."""
        h, w = self.shape
        if h < 16 or w < 16:
            raise InputError(f"size {self.size} is too small; give at least 16 x 16 pixels")
        if h * w > 65536 * 65536:
            raise InputError(f"size {self.size} is too large; the limit is 65536 x 65536 pixels")
        if self.style not in ALL_STYLES:
            raise InputError(f"unknown style {self.style!r}; choose one of {', '.join(ALL_STYLES)}")
        if not (0.3 - 1e-9 <= float(self.gsd_m) <= 1.0 + 1e-9):
            raise InputError(f"gsd_m={self.gsd_m} is out of range; give 0.3 .. 1.0 metres per pixel")
        if not (0.0 <= float(self.off_nadir_deg) <= 45.0):
            raise InputError(f"off_nadir_deg={self.off_nadir_deg} is out of range; give 0 .. 45 degrees")
        if self.sun_elevation_deg is not None and not (25.0 <= float(self.sun_elevation_deg) <= 85.0):
            raise InputError(
                f"sun_elevation_deg={self.sun_elevation_deg} is out of range; give 25 .. 85 degrees"
            )
        for name in ("offset_angle_deg", "sun_azimuth_deg"):
            v = getattr(self, name)
            if v is not None and not np.isfinite(float(v)):
                raise InputError(f"{name}={v} is not a finite number")
        if self.bands not in BANDS:
            raise InputError(f"bands={self.bands!r}; choose 'rgb' or 'pan'")
        if self.dtype not in DTYPES:
            raise InputError(f"dtype={self.dtype!r}; choose 'uint8' or 'uint16'")
        utm_zone(self.crs)
        return self

    def with_(self, **changes: object) -> SceneSpec:
        """A copy with some fields changed."""
        return replace(self, **changes)


def utm_zone(crs: str) -> Tuple[int, bool]:
    """(zone, north) of a ``EPSG:326xx`` / ``EPSG:327xx`` CRS; raise :class:`InputError` otherwise."""
    s = str(crs).strip().upper()
    code = s.split(":", 1)[1] if s.startswith("EPSG:") else s
    if not code.isdigit() or len(code) != 5 or code[:3] not in ("326", "327") or not 1 <= int(code[3:]) <= 60:
        raise InputError(f"crs={crs!r} is not a UTM zone; give EPSG:326xx (north) or EPSG:327xx (south)")
    return int(code[3:]), code[:3] == "326"
