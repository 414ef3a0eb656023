"""RasterSource: a thin, explicit reader of any GDAL raster by windows.

What it adds to rasterio:

* band selection (RGB by colour interpretation, one band replicated, or ``bands=``) and a scene-wide
  stretch to the 8-bit 0..255 scale for 16-bit and float imagery (statistics from one decimated read,
  never from a tile);
* the validity mask (nodata, per-dataset masks, alpha) per window;
* metric geometry: the CRS the pipeline works in (the raster's own projected metric CRS, or a local UTM
  zone for geographic / non-metric CRSs), a metric affine transform and the GSD in metres;
* the view geometry found in the file's metadata (Maxar IMD domain, DIMAP, generator tags) or a JSON
  sidecar ``IMAGE.view.json``.

Pixel axes: x = columns to the right, y = rows down; windows are rasterio windows in source pixels.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import rasterio
from affine import Affine
from rasterio.enums import ColorInterp, Resampling
from rasterio.errors import RasterioError
from rasterio.windows import Window

from . import view as view_geometry
from .errors import InputError

PathLike = Union[str, "os.PathLike[str]"]

#: Side (pixels) of the decimated read used for the scene-wide stretch statistics.
STATS_READ_SIDE = 1024


@dataclass
class Stretch:
    """Linear stretch of one band: ``(v - low) / (high - low) * 255``, clipped to 0..255."""

    low: float
    high: float

    def apply(self, values: np.ndarray) -> np.ndarray:
        span = self.high - self.low if self.high > self.low else 1.0
        return np.clip((values.astype(np.float32) - self.low) * (255.0 / span), 0.0, 255.0)


@dataclass
class ViewMetadata:
    """View angles found for an image (any field may be ``None``).

    ``off_nadir_deg`` is the ground incidence angle; ``sensor_azimuth_deg`` the bearing from the ground
    to the sensor (clockwise from grid north); ``offset_angle_deg`` an image-axes offset direction
    (used only when no azimuth is given); ``source`` says where they came from.
    """

    off_nadir_deg: Optional[float] = None
    sensor_azimuth_deg: Optional[float] = None
    offset_angle_deg: Optional[float] = None
    source: str = "none"

    @property
    def complete(self) -> bool:
        return self.off_nadir_deg is not None and (
            self.sensor_azimuth_deg is not None or self.offset_angle_deg is not None
        )


@dataclass
class RasterInfo:
    """A JSON-friendly summary of a raster (``mlsbrn info``)."""

    path: str
    width: int
    height: int
    count: int
    dtype: str
    crs: Optional[str]
    work_crs: Optional[str]
    gsd_m: Optional[float]
    bands: List[int]
    stretch: Optional[List[Dict[str, float]]]
    has_mask: bool
    view: Dict[str, Any] = field(default_factory=dict)


def is_gdal_virtual(path: PathLike) -> bool:
    """A GDAL virtual path (``/vsizip/``, ``/vsicurl/``, ...) or a URL: not checked as a local file."""
    s = os.fspath(path)
    return s.startswith("/vsi") or "://" in s


def _open(path: PathLike) -> rasterio.io.DatasetReader:
    name = os.fspath(path)
    virtual = is_gdal_virtual(name)
    p = Path(name)
    if not virtual:
        if not p.exists():
            raise InputError(f"{p}: no such file")
        if p.is_dir():
            raise InputError(f"{p} is a folder, not a raster file")
        if not p.is_file():
            raise InputError(f"{p} is not a regular file (a device, pipe or socket); give a raster file")
    try:
        return rasterio.open(name)
    except RasterioError as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        if virtual:
            raise InputError(
                f"{name}: GDAL cannot open this path ({first}); check the archive / URL and the file inside it"
            ) from None
        raise InputError(
            f"{p} is not a raster GDAL can read ({first}); give a GeoTIFF or another GDAL raster"
        ) from None


def _transform_problem(t: Affine) -> Optional[str]:
    """What is wrong with a geotransform (non-finite values, zero pixel size), or ``None``."""
    coeffs = tuple(t)[:6]
    if not all(math.isfinite(c) for c in coeffs):
        return f"has non-finite values ({', '.join(f'{c:g}' for c in coeffs)})"
    det = t.a * t.e - t.b * t.d
    if not det or not math.isfinite(det):
        return f"has a zero pixel size ({t.a:g} x {t.e:g})"
    return None


def _is_metric_projected(crs: rasterio.crs.CRS) -> bool:
    from pyproj import CRS

    c = CRS.from_user_input(crs.to_wkt())
    if not c.is_projected:
        return False
    units = {a.unit_name.lower() for a in c.axis_info[:2]}
    return units <= {"metre", "meter", "m"}


def _apply(t: Affine, x: float, y: float) -> Tuple[float, float]:
    return (t.a * x + t.b * y + t.c, t.d * x + t.e * y + t.f)


def local_utm_crs(lon: float, lat: float) -> rasterio.crs.CRS:
    """The UTM zone (WGS 84) holding a point: the metric working CRS for geographic rasters."""
    from rasterio.crs import CRS

    zone = int(math.floor((lon + 180.0) / 6.0)) % 60 + 1
    return CRS.from_epsg((32600 if lat >= 0 else 32700) + zone)


class RasterSource:
    """An opened raster with band selection, stretch, masks, metric geometry and view metadata.

    Args:
        path: any GDAL raster.
        bands: 1-based band indexes: three (R, G, B) or one (replicated). ``None`` picks by colour
            interpretation.
        pixel_coords: accept a raster without georeference (outputs then stay in pixel coordinates).
        stretch_percentiles: low/high percentiles of the scene-wide stretch for non-8-bit data.
    """

    def __init__(
        self,
        path: PathLike,
        bands: Optional[Sequence[int]] = None,
        pixel_coords: bool = False,
        stretch_percentiles: Tuple[float, float] = (2.0, 98.0),
    ) -> None:
        self.path = Path(path)
        self.name = os.fspath(path)  # as given: GDAL /vsi paths keep their double slashes
        self.ds = _open(path)
        try:
            self._init(bands, pixel_coords, stretch_percentiles)
        except BaseException:
            self.ds.close()
            raise

    # ------------------------------------------------------------------------------------------------
    def _init(self, bands: Optional[Sequence[int]], pixel_coords: bool, pct: Tuple[float, float]) -> None:
        ds = self.ds
        self.width, self.height, self.count = ds.width, ds.height, ds.count
        self.dtype = np.dtype(ds.dtypes[0])
        self.palette: Optional[np.ndarray] = None  # colour-map lookup table of a palette raster
        if self.dtype.kind == "c":
            raise InputError(
                f"{self.path}: complex-valued bands ({self.dtype}) are not imagery; give an RGB image"
            )
        self.bands = self._select_bands(bands)
        self._probe()
        self.pixel_coords = bool(pixel_coords)
        georef = ds.crs is not None and not ds.transform.is_identity
        if not georef and not pixel_coords:
            raise InputError(
                f"{self.path} has no CRS / georeference; georeference it (e.g. gdal_translate -a_srs -a_ullr) "
                "or pass pixel_coords=True (CLI: --pixel-coords) to get outputs in pixel coordinates"
            )
        problem = _transform_problem(ds.transform) if georef else None
        if problem and not pixel_coords:
            raise InputError(
                f"{self.path}: its geotransform {problem}; fix the georeference (e.g. gdal_edit.py -a_ullr) "
                "or pass pixel_coords=True (CLI: --pixel-coords) to work in pixel coordinates"
            )
        georef = georef and not problem
        self.crs = ds.crs if georef else None
        self.transform: Affine = ds.transform if georef else Affine.identity()
        self._setup_metric()
        if self.gsd_m is not None and not (math.isfinite(self.gsd_m) and self.gsd_m > 0):
            raise InputError(
                f"{self.path}: its coordinates do not fit its CRS {self.crs.to_string()[:40]} (e.g. metres "
                "labelled as degrees), so no pixel size follows; fix the CRS (gdal_edit.py -a_srs)"
            )
        self.stretch: Optional[List[Stretch]] = None
        if self.dtype != np.uint8 and self.palette is None:
            self.stretch = self._scene_stretch(pct)
        flags = [ds.mask_flag_enums[b - 1] for b in sorted(set(self.bands))]
        self.has_mask = (
            any(any(f.name in ("nodata", "per_dataset", "alpha") for f in fl) for fl in flags)
            or ds.nodata is not None
        )

    def _select_bands(self, bands: Optional[Sequence[int]]) -> List[int]:
        ds = self.ds
        if bands is not None:
            sel = [int(b) for b in bands]
            if len(sel) not in (1, 3):
                raise InputError(f"bands={list(bands)}: give three band numbers (R, G, B) or one")
            bad = [b for b in sel if not 1 <= b <= ds.count]
            if bad:
                raise InputError(f"bands={list(bands)}: {self.path} has bands 1..{ds.count} only")
            return sel * 3 if len(sel) == 1 else sel
        ci = list(ds.colorinterp)
        if all(c in ci for c in (ColorInterp.red, ColorInterp.green, ColorInterp.blue)):
            return [
                ci.index(ColorInterp.red) + 1,
                ci.index(ColorInterp.green) + 1,
                ci.index(ColorInterp.blue) + 1,
            ]
        data = [i + 1 for i, c in enumerate(ci) if c not in (ColorInterp.alpha,)]
        if len(data) == 1 and ci[data[0] - 1] == ColorInterp.palette:
            self.palette = self._palette_lut(data[0])
            return [data[0]] * 3
        if len(data) == 1:
            return [data[0]] * 3
        if len(data) == 3 and ds.count <= 4:
            return data
        if ColorInterp.palette in ci:
            raise InputError(
                f"{self.path}: palette (colour-map) rasters are not supported; expand to RGB first"
            )
        raise InputError(
            f"{self.path} has {ds.count} bands ({', '.join(c.name for c in ci)}) and no red/green/blue colour "
            "interpretation: pass bands=R,G,B (CLI: --bands 3,2,1) to say which are red, green and blue"
        )

    def _palette_lut(self, band: int) -> np.ndarray:
        """The colour map of a palette band as a ``[N, 3]`` lookup table (index -> R, G, B)."""
        try:
            cmap = self.ds.colormap(band)
        except (ValueError, RasterioError):
            raise InputError(
                f"{self.path}: band {band} is a palette band without a colour map; expand it to RGB "
                "(gdal_translate -expand rgb) or pass bands=... (CLI: --bands 1)"
            ) from None
        n = max(256, max(cmap) + 1 if cmap else 0)
        lut = np.zeros((n, 3), dtype=np.float32)
        for k, rgba in cmap.items():
            lut[int(k)] = rgba[:3]
        return lut

    def _probe(self) -> None:
        """Read the first and last blocks so that truncated or corrupt files fail now, clearly."""
        ds = self.ds
        try:
            bh, bw = ds.block_shapes[0]
            last = Window(
                max(0, ds.width - bw), max(0, ds.height - bh), min(bw, ds.width), min(bh, ds.height)
            )
            ds.read(self.bands[0], window=Window(0, 0, min(bw, ds.width), min(bh, ds.height)))
            ds.read(self.bands[0], window=last)
        except RasterioError as exc:
            raise InputError(
                f"{self.path} cannot be read ({str(exc).splitlines()[0]}); the file is truncated or corrupt"
            ) from None

    def _setup_metric(self) -> None:
        """Work CRS (metric) and the metric affine of the source pixels, linearised at the centre."""
        if self.crs is None:
            self.work_crs = None
            self.metric_transform = self.transform
            self.gsd_xy_m = (1.0, 1.0)
            self.gsd_m: Optional[float] = None
            return
        if _is_metric_projected(self.crs):
            self.work_crs = self.crs
            self.metric_transform = self.transform
        else:
            from pyproj import Transformer

            cx, cy = self.width / 2.0, self.height / 2.0
            to_ll = Transformer.from_crs(self.crs.to_wkt(), "EPSG:4326", always_xy=True)
            lon, lat = to_ll.transform(*_apply(self.transform, cx, cy))
            self.work_crs = local_utm_crs(lon, lat)
            tr = Transformer.from_crs(self.crs.to_wkt(), self.work_crs.to_wkt(), always_xy=True)
            pts = [_apply(self.transform, *p) for p in ((cx, cy), (cx + 1, cy), (cx, cy + 1))]
            xs, ys = tr.transform([p[0] for p in pts], [p[1] for p in pts])
            a, d = xs[1] - xs[0], ys[1] - ys[0]
            b, e = xs[2] - xs[0], ys[2] - ys[0]
            c, f = xs[0] - a * cx - b * cy, ys[0] - d * cx - e * cy
            self.metric_transform = Affine(a, b, c, d, e, f)
        m = self.metric_transform
        self.gsd_xy_m = (math.hypot(m.a, m.d), math.hypot(m.b, m.e))
        self.gsd_m = view_geometry.gsd_from_transform(m)

    def _scene_stretch(self, pct: Tuple[float, float]) -> List[Stretch]:
        ds = self.ds
        scale = max(1.0, max(ds.width, ds.height) / STATS_READ_SIDE)
        shape = (max(1, int(round(ds.height / scale))), max(1, int(round(ds.width / scale))))
        out = []
        uniq = sorted(set(self.bands))
        try:
            data = ds.read(uniq, out_shape=(len(uniq),) + shape, masked=True, resampling=Resampling.nearest)
        except RasterioError as exc:
            raise InputError(f"{self.path} cannot be read ({str(exc).splitlines()[0]})") from None
        per_band = {}
        for i, b in enumerate(uniq):
            band = data[i]
            vals = band.compressed() if np.ma.isMaskedArray(band) else band.ravel()
            vals = vals[np.isfinite(vals)] if vals.dtype.kind == "f" else vals
            if vals.size == 0:
                per_band[b] = Stretch(0.0, 255.0)
                continue
            lo, hi = np.percentile(vals, pct)
            per_band[b] = Stretch(float(lo), float(hi if hi > lo else lo + 1.0))
        for b in self.bands:
            out.append(per_band[b])
        return out

    # ------------------------------------------------------------------------------------------------
    def read(
        self, window: Window, out_shape: Optional[Tuple[int, int]] = None
    ) -> Tuple[np.ndarray, np.ndarray]:
        """Read a window as RGB float32 ``[3, h, w]`` on the 0..255 scale and a validity mask ``[h, w]``.

        ``out_shape = (h, w)`` resamples (bilinear for the image, nearest for the mask).
        """
        h, w = out_shape if out_shape is not None else (int(window.height), int(window.width))
        uniq = sorted(set(self.bands))
        try:
            data = self.ds.read(
                uniq,
                window=window,
                out_shape=(len(uniq), h, w),
                # colour indices are not numbers: a palette raster is resampled by nearest neighbour
                resampling=Resampling.bilinear if self.palette is None else Resampling.nearest,
            )
            valid = self.ds.dataset_mask(window=window, out_shape=(h, w)) > 0
        except RasterioError as exc:
            raise InputError(
                f"{self.path}: reading window {window} failed ({str(exc).splitlines()[0]}); "
                "the file is truncated or corrupt"
            ) from None
        if self.palette is not None:
            lut = self.palette
            rgb = lut[np.clip(data[0].astype(np.int64), 0, len(lut) - 1)].transpose(2, 0, 1)
            return np.ascontiguousarray(rgb, dtype=np.float32), valid
        idx = {b: i for i, b in enumerate(uniq)}
        rgb = np.empty((3, h, w), dtype=np.float32)
        for k, b in enumerate(self.bands):
            band = data[idx[b]]
            if self.stretch is not None:
                rgb[k] = self.stretch[k].apply(band)
            else:
                rgb[k] = band
        if data.dtype.kind == "f":
            finite = np.isfinite(data).all(axis=0)
            valid &= finite
            rgb[:, ~finite] = 0.0
        return rgb, valid

    def view_metadata(self) -> ViewMetadata:
        """View angles from the JSON sidecar, the generator's tags, IMD or DIMAP metadata (first found)."""
        return read_view_metadata(self.ds, self.path)

    def info(self) -> RasterInfo:
        return RasterInfo(
            path=str(self.path),
            width=self.width,
            height=self.height,
            count=self.count,
            dtype=str(self.dtype),
            crs=self.crs.to_string() if self.crs else None,
            work_crs=self.work_crs.to_string() if self.work_crs else None,
            gsd_m=self.gsd_m,
            bands=list(self.bands),
            stretch=[asdict(s) for s in self.stretch] if self.stretch else None,
            has_mask=self.has_mask,
            view=asdict(self.view_metadata()),
        )

    def close(self) -> None:
        self.ds.close()

    def __enter__(self) -> RasterSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ----------------------------------------------------------------------------------------------------
# View metadata
# ----------------------------------------------------------------------------------------------------

_OFF_NADIR_KEYS = ("off_nadir_deg", "mlsbrn_off_nadir_deg", "off_nadir", "incidence_angle")
_AZIMUTH_KEYS = ("sensor_azimuth_deg", "mlsbrn_sensor_azimuth_deg", "sensor_azimuth", "satellite_azimuth_deg")
_OFFSET_ANGLE_KEYS = ("offset_angle_deg", "mlsbrn_offset_angle_deg", "offset_angle")


def sidecar_path(image_path: PathLike) -> Path:
    """``IMAGE.view.json``: the JSON sidecar with ``off_nadir_deg`` and ``sensor_azimuth_deg``."""
    p = Path(image_path)
    return p.with_name(p.name + ".view.json")


def _float(v: Any) -> Optional[float]:
    try:
        f = float(str(v).strip().strip('";'))
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _lookup(tags: Dict[str, Any], names: Sequence[str]) -> Optional[float]:
    low = {str(k).lower(): v for k, v in tags.items()}
    for n in names:
        for k, v in low.items():
            if k == n or k.endswith("." + n) or k.endswith(":" + n):
                f = _float(v)
                if f is not None:
                    return f
    return None


def view_from_mapping(tags: Dict[str, Any], source: str) -> ViewMetadata:
    """Generic keys: ``off_nadir_deg``, ``sensor_azimuth_deg``, ``offset_angle_deg`` (any case/prefix)."""
    return ViewMetadata(
        off_nadir_deg=_lookup(tags, _OFF_NADIR_KEYS),
        sensor_azimuth_deg=_lookup(tags, _AZIMUTH_KEYS),
        offset_angle_deg=_lookup(tags, _OFFSET_ANGLE_KEYS),
        source=source,
    )


def _imd_view(tags: Dict[str, Any]) -> ViewMetadata:
    """Maxar / DigitalGlobe IMD: meanSatEl (or meanOffNadirViewAngle) and meanSatAz."""
    low = {str(k).lower().split(".")[-1]: v for k, v in tags.items()}
    el = _float(low.get("meansatel"))
    onv = _float(low.get("meanoffnadirviewangle"))
    az = _float(low.get("meansataz"))
    off = None
    if el is not None:
        off = float(view_geometry.ground_incidence_from_elevation(el))
    elif onv is not None:
        off = float(view_geometry.ground_incidence_from_satellite_off_nadir(onv))
    return ViewMetadata(off_nadir_deg=off, sensor_azimuth_deg=az, source="IMD")


def _dimap_view(tags: Dict[str, Any]) -> ViewMetadata:
    """DIMAP (SPOT / Pleiades): INCIDENCE_ANGLE and AZIMUTH_ANGLE, or VIEWING_ANGLE."""
    low = {str(k).lower(): v for k, v in tags.items()}

    def find(name: str) -> Optional[float]:
        for k, v in low.items():
            if k.endswith(name):
                f = _float(v)
                if f is not None:
                    return f
        return None

    off = find("incidence_angle")
    if off is None:
        va = find("viewing_angle")
        off = (
            float(view_geometry.ground_incidence_from_satellite_off_nadir(va, 694_000.0))
            if va is not None
            else None
        )
    return ViewMetadata(off_nadir_deg=off, sensor_azimuth_deg=find("azimuth_angle"), source="DIMAP")


def read_view_metadata(ds: rasterio.io.DatasetReader, path: PathLike) -> ViewMetadata:
    """Look for view angles in: the JSON sidecar, default-domain tags (generator), IMD, DIMAP domains."""
    side = sidecar_path(path)
    if side.exists():
        try:
            raw = json.loads(side.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise InputError(f"{side}: view sidecar is not valid JSON ({exc}); fix or remove it") from None
        if not isinstance(raw, dict):
            raise InputError(
                f"{side}: view sidecar must be a JSON object with off_nadir_deg, sensor_azimuth_deg"
            )
        vm = view_from_mapping(raw, f"sidecar {side.name}")
        if vm.off_nadir_deg is not None:
            return vm
    try:
        namespaces = ds.tag_namespaces() or []
    except RasterioError:
        namespaces = []
    vm = view_from_mapping(ds.tags(), "tags")
    if vm.off_nadir_deg is not None:
        return vm
    for ns in namespaces:
        if ns.upper() == "IMD":
            vm = _imd_view(ds.tags(ns=ns))
            if vm.off_nadir_deg is not None:
                return vm
    for ns in namespaces:
        tags = ds.tags(ns=ns)
        if any("incidence_angle" in str(k).lower() or "viewing_angle" in str(k).lower() for k in tags):
            vm = _dimap_view(tags)
            if vm.off_nadir_deg is not None:
                return vm
    return ViewMetadata()


def write_rgb_geotiff(
    path: Union[str, Path],
    rgb: np.ndarray,
    crs: Any,
    transform: Affine,
    tags: Optional[Dict[str, str]] = None,
    **creation: Any,
) -> Path:
    """Write ``rgb`` ``[3, H, W]`` (0..255; rounded and clipped to uint8) as an RGB GeoTIFF at ``path``.

    ``crs`` and ``transform`` (pixel -> map) georeference it, ``tags`` become dataset tags, ``creation``
    are GDAL creation options (``compress="deflate"``, ``tiled=True``, ``blockxsize=256``, ...). Writes
    in place: wrap it in :func:`mlsbrn_geo.io_atomic.atomic_path` for an all-or-nothing file.
    """
    data = np.asarray(rgb)
    if data.dtype != np.uint8:
        data = np.clip(np.round(data), 0, 255).astype(np.uint8)
    profile = dict(
        driver="GTiff",
        width=data.shape[2],
        height=data.shape[1],
        count=3,
        dtype="uint8",
        crs=crs,
        transform=transform,
        photometric="RGB",
        **creation,
    )
    with rasterio.open(path, "w", **profile) as dst:
        dst.write(data)
        dst.colorinterp = [ColorInterp.red, ColorInterp.green, ColorInterp.blue]
        if tags:
            dst.update_tags(**tags)
    return Path(path)
