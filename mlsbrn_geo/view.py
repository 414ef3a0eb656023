"""View geometry: the one place for the off-nadir conventions and eq. (1) of MLS-BRN.

Conventions (image space, pixels):

* x to the right (columns), y down (rows).
* ``offset = roof - footprint``: the vector from a building's footprint to its roof, in pixels.
* ``offset_angle`` (phi): direction of that vector, degrees, 0 = +x (right), 90 = +y (down),
  always reported in ``[0, 360)``.
* ``off_nadir`` (theta): the viewing angle from the vertical *at the ground* (the incidence angle),
  degrees. The roof of a building of height ``h`` metres is displaced on the ground by
  ``h * tan(theta)`` metres, i.e. ``|offset| = h * tan(theta) / gsd`` pixels (paper eq. 1 with
  ``s = 1 / gsd``).
* In an orthorectified (not true-ortho) image a roof leans **away** from the sensor: the offset points
  from the satellite's ground azimuth toward the opposite side.

Map space: a sensor azimuth is a bearing in degrees clockwise from grid north, pointing from the
ground toward the sensor. Map vectors are (east, north). An affine geotransform (rasterio /
``affine.Affine`` order ``a, b, c, d, e, f``) maps pixel (col, row) to map ``x = a*col + b*row + c``,
``y = d*col + e*row + f``; only its linear part (a, b, d, e) matters for directions. Its map units
must be metres for the magnitude functions (use a local projected CRS for geographic rasters).

All functions accept scalars or numpy arrays and broadcast.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence, Tuple, Union

import numpy as np

from .options import ANGLE_MODES as _ANGLE_MODES

ArrayLike = Union[float, Sequence[float], np.ndarray]

#: Mean Earth radius, metres (used for the satellite off-nadir -> ground incidence conversion).
EARTH_RADIUS_M = 6_371_008.8


def wrap_deg(angle_deg: ArrayLike) -> np.ndarray:
    """Wrap angles to ``[0, 360)`` degrees."""
    a = np.mod(np.asarray(angle_deg, dtype=np.float64), 360.0)
    # np.mod can return 360.0 for tiny negative inputs due to rounding.
    return np.where(a >= 360.0, a - 360.0, a)


def angle_diff_deg(a_deg: ArrayLike, b_deg: ArrayLike) -> np.ndarray:
    """Absolute wrap-aware difference between two directions, degrees in ``[0, 180]``."""
    d = np.abs(wrap_deg(np.asarray(a_deg, dtype=np.float64) - np.asarray(b_deg, dtype=np.float64)))
    return np.minimum(d, 360.0 - d)


# --------------------------------------------------------------------------------------------------
# Eq. (1): offset <-> height
# --------------------------------------------------------------------------------------------------


def offset_from_height(
    height_m: ArrayLike, gsd_m: ArrayLike, off_nadir_deg: ArrayLike, offset_angle_deg: ArrayLike
) -> np.ndarray:
    """Roof-minus-footprint offset ``[..., 2]`` (dx, dy) in pixels for buildings of ``height_m``."""
    mag = (
        np.asarray(height_m, dtype=np.float64)
        * np.tan(np.radians(off_nadir_deg))
        / np.asarray(gsd_m, dtype=np.float64)
    )
    phi = np.radians(np.asarray(offset_angle_deg, dtype=np.float64))
    return np.stack(np.broadcast_arrays(mag * np.cos(phi), mag * np.sin(phi)), axis=-1)


def project_offsets(offset_px: ArrayLike, direction: Sequence[float], min_length_px: float = 0.0) -> np.ndarray:
    """Offsets ``[n, 2]`` px projected onto the image's unit offset ``direction`` ``(dx, dy)``.

    Eq. (1): every roof of an image leans the same way, only the length is a building's own. Lengths
    below ``min_length_px`` (0: a roof that would lean against the view) become ``min_length_px``.
    """
    off = np.asarray(offset_px, dtype=np.float64).reshape(-1, 2)
    d = np.asarray(direction, dtype=np.float64).reshape(2)
    d = d / max(float(np.hypot(*d)), 1e-12)
    return np.clip(off @ d, max(0.0, float(min_length_px)), None)[:, None] * d[None, :]


def offset_magnitude_px(height_m: ArrayLike, gsd_m: ArrayLike, off_nadir_deg: ArrayLike) -> np.ndarray:
    """``|offset|`` in pixels: ``h * tan(theta) / gsd``."""
    return (
        np.asarray(height_m, dtype=np.float64)
        * np.tan(np.radians(off_nadir_deg))
        / np.asarray(gsd_m, dtype=np.float64)
    )


def height_from_offset(offset_px: ArrayLike, gsd_m: ArrayLike, off_nadir_deg: ArrayLike) -> np.ndarray:
    """Height in metres from an offset ``[..., 2]`` (or its magnitude ``[...]``) in pixels.

    Undefined at nadir (returns ``nan`` where ``tan(theta) == 0``).
    """
    v = np.asarray(offset_px, dtype=np.float64)
    mag = np.hypot(v[..., 0], v[..., 1]) if v.ndim >= 1 and v.shape[-1] == 2 else np.abs(v)
    t = np.tan(np.radians(np.asarray(off_nadir_deg, dtype=np.float64)))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(t > 0, mag * np.asarray(gsd_m, dtype=np.float64) / np.where(t > 0, t, 1.0), np.nan)


def offset_angle_deg(offset_px: ArrayLike) -> np.ndarray:
    """Direction of offsets ``[..., 2]`` in degrees ``[0, 360)`` (0 = +x, 90 = +y)."""
    v = np.asarray(offset_px, dtype=np.float64)
    return wrap_deg(np.degrees(np.arctan2(v[..., 1], v[..., 0])))


def image_angles_from_offsets(
    offsets_px: ArrayLike, heights_m: ArrayLike, gsd_m: float, min_height_m: float = 1.0
) -> Tuple[float, float]:
    """Image-level (off_nadir_deg, offset_angle_deg) from per-building offsets and heights.

    The off-nadir tangent is the mean over buildings of ``|v| * gsd / h`` (the PBC target of the
    reference code); the offset angle is the direction of the mean unit offset vector. Buildings lower
    than ``min_height_m`` or with a zero offset are ignored. Returns ``(nan, nan)`` when none is left.
    """
    v = np.asarray(offsets_px, dtype=np.float64).reshape(-1, 2)
    h = np.asarray(heights_m, dtype=np.float64).reshape(-1)
    mag = np.hypot(v[:, 0], v[:, 1])
    ok = (h >= min_height_m) & (mag > 1e-9) & np.isfinite(h)
    if not ok.any():
        return float("nan"), float("nan")
    tan_theta = float(np.mean(mag[ok] * gsd_m / h[ok]))
    unit = v[ok] / mag[ok, None]
    mean = unit.mean(axis=0)
    return float(np.degrees(np.arctan(tan_theta))), float(offset_angle_deg(mean))


# --------------------------------------------------------------------------------------------------
# Sensor view <-> image offset direction
# --------------------------------------------------------------------------------------------------


def _linear_part(transform: Sequence[float]) -> np.ndarray:
    """2x2 matrix mapping a pixel vector (dcol, drow) to a map vector (dx_east, dy_north)."""
    a, b, _c, d, e, _f = (float(t) for t in tuple(transform)[:6])
    return np.array([[a, b], [d, e]], dtype=np.float64)


def ground_incidence_from_elevation(sat_elevation_deg: ArrayLike) -> np.ndarray:
    """Viewing angle from the vertical at the ground, degrees: ``90 - elevation``."""
    return 90.0 - np.asarray(sat_elevation_deg, dtype=np.float64)


def ground_incidence_from_satellite_off_nadir(
    sat_off_nadir_deg: ArrayLike, sat_altitude_m: float = 617_000.0
) -> np.ndarray:
    """Ground incidence angle (degrees) from the off-nadir angle measured at the satellite.

    Earth curvature makes the ground angle larger: ``sin(inc) = (R + H) / R * sin(off_nadir)``.
    ``sat_altitude_m`` defaults to WorldView-3's orbit. Use this for Maxar ``meanOffNadirViewAngle``;
    prefer :func:`ground_incidence_from_elevation` when the elevation is known.
    """
    s = (EARTH_RADIUS_M + sat_altitude_m) / EARTH_RADIUS_M * np.sin(np.radians(sat_off_nadir_deg))
    return np.degrees(np.arcsin(np.clip(s, -1.0, 1.0)))


def map_vector_to_pixel(vec_map: ArrayLike, transform: Sequence[float]) -> np.ndarray:
    """Map vectors ``[..., 2]`` (east, north, map units) -> pixel vectors (dx, dy)."""
    inv = np.linalg.inv(_linear_part(transform))
    v = np.asarray(vec_map, dtype=np.float64)
    return v @ inv.T


def pixel_vector_to_map(vec_px: ArrayLike, transform: Sequence[float]) -> np.ndarray:
    """Pixel vectors ``[..., 2]`` (dx, dy) -> map vectors (east, north, map units)."""
    return np.asarray(vec_px, dtype=np.float64) @ _linear_part(transform).T


def offset_angle_from_sensor_azimuth(sensor_azimuth_deg: ArrayLike, transform: Sequence[float]) -> np.ndarray:
    """Image offset angle (degrees) from the sensor azimuth (bearing from ground to sensor).

    Roofs lean away from the sensor, so the ground displacement has bearing ``azimuth + 180``; it is
    mapped to image space through the geotransform (north-up, rotated or flipped alike).
    """
    bearing = np.radians(np.asarray(sensor_azimuth_deg, dtype=np.float64) + 180.0)
    ground = np.stack([np.sin(bearing), np.cos(bearing)], axis=-1)  # (east, north)
    return offset_angle_deg(map_vector_to_pixel(ground, transform))


def sensor_azimuth_from_offset_angle(offset_angle: ArrayLike, transform: Sequence[float]) -> np.ndarray:
    """Sensor azimuth (bearing from ground to sensor, degrees ``[0, 360)``) from an image offset angle."""
    phi = np.radians(np.asarray(offset_angle, dtype=np.float64))
    px = np.stack([np.cos(phi), np.sin(phi)], axis=-1)
    east, north = np.moveaxis(pixel_vector_to_map(px, transform), -1, 0)
    lean_bearing = np.degrees(np.arctan2(east, north))
    return wrap_deg(lean_bearing + 180.0)


def offset_from_view(
    height_m: ArrayLike,
    off_nadir_deg: ArrayLike,
    sensor_azimuth_deg: ArrayLike,
    transform: Sequence[float],
) -> np.ndarray:
    """Offset ``[..., 2]`` in pixels from heights and the sensor view, exact for any affine transform.

    ``transform`` must be in metres. The displacement is computed on the ground (metres) and mapped
    to pixels through the inverse linear part, so non-square and rotated pixels are handled.
    """
    mag_m = np.asarray(height_m, dtype=np.float64) * np.tan(np.radians(off_nadir_deg))
    bearing = np.radians(np.asarray(sensor_azimuth_deg, dtype=np.float64) + 180.0)
    ground = np.stack(np.broadcast_arrays(mag_m * np.sin(bearing), mag_m * np.cos(bearing)), axis=-1)
    return map_vector_to_pixel(ground, transform)


def gsd_from_transform(transform: Sequence[float]) -> float:
    """Ground sampling distance (map units per pixel): the square root of the pixel area."""
    return float(np.sqrt(abs(np.linalg.det(_linear_part(transform)))))


#: Where the image angles come from (their one home is :mod:`mlsbrn_geo.options`).
ANGLE_MODES = _ANGLE_MODES


# --------------------------------------------------------------------------------------------------
# Records
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ViewGeometry:
    """Image-level view of an off-nadir image.

    Attributes:
        off_nadir_deg: ground incidence angle, degrees (0 = nadir).
        offset_angle_deg: image direction of roof-minus-footprint offsets, degrees (0 = +x, 90 = +y).
        gsd_m: ground sampling distance, metres per pixel.
    """

    off_nadir_deg: float
    offset_angle_deg: float
    gsd_m: float

    def offset_px(self, height_m: ArrayLike) -> np.ndarray:
        """Offsets ``[..., 2]`` in pixels for buildings of ``height_m`` metres."""
        return offset_from_height(height_m, self.gsd_m, self.off_nadir_deg, self.offset_angle_deg)

    def height_m(self, offset_px: ArrayLike) -> np.ndarray:
        """Heights in metres from offsets in pixels (``nan`` at nadir)."""
        return height_from_offset(offset_px, self.gsd_m, self.off_nadir_deg)

    @property
    def tan_off_nadir(self) -> float:
        return float(np.tan(np.radians(self.off_nadir_deg)))

    @property
    def offset_unit(self) -> Tuple[float, float]:
        """Unit offset direction (cos phi, sin phi) in image axes."""
        phi = np.radians(self.offset_angle_deg)
        return float(np.cos(phi)), float(np.sin(phi))

    def sensor_azimuth_deg(self, transform: Sequence[float]) -> float:
        """Sensor azimuth (bearing from ground to sensor) for a geotransform."""
        return float(sensor_azimuth_from_offset_angle(self.offset_angle_deg, transform))

    @classmethod
    def from_sensor(
        cls, off_nadir_deg: float, sensor_azimuth_deg: float, transform: Sequence[float]
    ) -> ViewGeometry:
        """From a sensor view (ground incidence and azimuth) and a metric geotransform."""
        return cls(
            off_nadir_deg=float(off_nadir_deg),
            offset_angle_deg=float(offset_angle_from_sensor_azimuth(sensor_azimuth_deg, transform)),
            gsd_m=gsd_from_transform(transform),
        )
