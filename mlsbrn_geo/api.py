"""Python API: ``reconstruct(image, model)`` -> :class:`ReconstructionResult` (buildings in the map CRS).

Example (a notebook)::

    from mlsbrn_geo.api import reconstruct
    res = reconstruct("scene.tif", "model.onnx", regularise="right_angles", tolerance_m=1.0)
    res.buildings.plot(column="height_m")
    res.to_gpkg("scene_buildings.gpkg")
    res.to_cityjson("scene_buildings.city.json")

The options are those of :class:`mlsbrn_geo.options.ReconstructOptions` (keyword arguments, or a record
as ``options=``); the steps of a run are in :mod:`mlsbrn_geo.pipeline`.
"""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path
from typing import Any, Dict, Optional, Sequence, Union

import numpy as np
import rasterio

from .errors import InputError
from .model import OnnxModel, Predictor
from .options import DEFAULT_MAX_TILES, ReconstructOptions, check_number
from .pipeline import estimate_work, reconstruct_source
from .progress import CancelToken, ProgressCallback
from .raster import RasterSource
from .result import PathLike, ReconstructionResult, record_relative_to

__all__ = [
    "DEFAULT_MAX_TILES",
    "DEFAULT_MODEL",
    "ReconstructOptions",
    "ReconstructionResult",
    "check_number",
    "check_parameters",
    "default_model_path",
    "estimate_work",
    "load_model",
    "reconstruct",
    "record_relative_to",
]

DATA_DIR = Path(__file__).resolve().parent / "data"
DEFAULT_MODEL = DATA_DIR / "models" / "default.onnx"
SAMPLE_DIR = DATA_DIR / "sample"


def default_model_path() -> Path:
    """The embedded default model; :class:`InputError` when none is embedded in this install."""
    if DEFAULT_MODEL.is_file():
        return DEFAULT_MODEL
    raise InputError(
        f"no default model is embedded in this mlsbrn-geo install (expected {DEFAULT_MODEL}); "
        "pass a model exported by `mlsbrn-train export` with --model PATH.onnx (API: model=PATH)"
    )


def load_model(
    model: Union[None, PathLike, Predictor],
    providers: Optional[Sequence[str]] = None,
    threads: Optional[int] = None,
) -> Predictor:
    """An :class:`OnnxModel` from a path (default model for ``None``); predictor objects pass through."""
    if model is None:
        return OnnxModel(default_model_path(), providers=providers, threads=threads)
    if hasattr(model, "predict") and hasattr(model, "metadata"):
        return model  # type: ignore[return-value]
    return OnnxModel(model, providers=providers, threads=threads)


def check_parameters(**options: Any) -> None:
    """Check :func:`reconstruct`'s values (before any file is opened); :class:`InputError` names the bad one."""
    ReconstructOptions.from_kwargs(**options).validate()


def parse_crs(value: Any, name: str = "crs") -> Any:
    """A :class:`rasterio.crs.CRS` from a user value (``EPSG:4326``, WKT, PROJ); ``None`` stays ``None``."""
    if value is None:
        return None
    from rasterio.crs import CRS
    from rasterio.errors import CRSError

    try:
        crs = CRS.from_user_input(value)
    except (CRSError, ValueError, TypeError) as exc:
        raise InputError(
            f"{name} {str(value)[:60]!r} is not a CRS ({str(exc).splitlines()[0][:80]}); give e.g. EPSG:4326"
        ) from None
    return crs


def out_crs_pyproj(crs: Any) -> Any:
    """The pyproj CRS of a rasterio CRS (``None`` when pyproj cannot read it)."""
    from pyproj import CRS

    try:
        epsg = crs.to_epsg()
        return CRS.from_epsg(epsg) if epsg else CRS.from_wkt(crs.to_wkt())
    except Exception:  # pyproj's CRSError and friends
        return None


def _check_out_crs(source: RasterSource, out_crs: Any) -> None:
    """The image's corners must map to finite coordinates in ``out_crs`` (inside its area of use)."""
    if out_crs is None:
        return
    if source.crs is None:
        raise InputError("an output CRS needs a georeferenced image: leave --out-crs out with --pixel-coords")
    from pyproj import Transformer

    t = source.transform
    corners = ((0, 0), (source.width, 0), (0, source.height), (source.width, source.height))
    xs = [t.a * c + t.b * r + t.c for c, r in corners]
    ys = [t.d * c + t.e * r + t.f for c, r in corners]
    try:
        tx = Transformer.from_crs(source.crs.to_wkt(), out_crs.to_wkt(), always_xy=True)
        ox, oy = tx.transform(xs, ys, errcheck=True)
        ok = bool(np.all(np.isfinite(ox)) and np.all(np.isfinite(oy)))
    except Exception:  # pyproj raises ProjError and friends
        ok = False
    area = getattr(out_crs_pyproj(out_crs), "area_of_use", None)
    if ok and area is not None and source.work_crs is not None:
        lon, lat = Transformer.from_crs(source.crs.to_wkt(), "EPSG:4326", always_xy=True).transform(
            float(np.mean(xs)), float(np.mean(ys))
        )
        west, east = area.west - 1.0, area.east + 1.0
        in_lon = west <= lon <= east if west <= east else (lon >= west or lon <= east)
        ok = in_lon and area.south - 1.0 <= lat <= area.north + 1.0
    if not ok:
        raise InputError(
            f"the image cannot be expressed in the output CRS {out_crs.to_string()[:60]} (outside its area "
            "of use); choose another --out-crs"
        )


def _gdal_options(source: RasterSource) -> Dict[str, Any]:
    """Bound GDAL's block cache (default 5 % of RAM) so that memory does not grow with the image.

    Two rows of blocks are enough for the overlapping windows; ``GDAL_CACHEMAX`` set by the user wins.
    """
    if "GDAL_CACHEMAX" in os.environ:
        return {}
    bh = source.ds.block_shapes[0][0]
    row = source.width * bh * len(set(source.bands)) * np.dtype(source.dtype).itemsize
    # rasterio passes an integer GDAL_CACHEMAX to GDALSetCacheMax: bytes, not megabytes.
    return {"GDAL_CACHEMAX": int(min(512, max(64, 2 * row / 2**20)) * 2**20)}


def reconstruct(
    image: Union[PathLike, RasterSource],
    model: Union[None, PathLike, Predictor] = None,
    *,
    options: Optional[ReconstructOptions] = None,
    progress: Optional[ProgressCallback] = None,
    cancel: Optional[CancelToken] = None,
    **kwargs: Any,
) -> ReconstructionResult:
    """Reconstruct LoD1 buildings (footprint, roof, offset, height) from one georeferenced image.

    Args:
        image: any GDAL raster path (or an open :class:`RasterSource`).
        model: ``.onnx`` path, ``None`` for the embedded default, or a predictor object.
        options: a :class:`~mlsbrn_geo.options.ReconstructOptions` (default: its defaults); keyword
            arguments replace its fields:

            * score_threshold: detection threshold (default: the model's).
            * regularise: one of ``right_angles``, ``right_angles_diagonals``, ``any_angle``, ``none``.
            * tolerance_m: simplification tolerance, metres. min_area_m2: smallest footprint kept, m2.
            * footprint_source: ``rofe`` (footprint mask), ``roof_offset`` (roof shifted back by the
              predicted offset) or ``roof_height`` (roof shifted back by the offset that the predicted
              height and the image's view imply, eq. 1: uses the view of ``angle_mode``, best with
              metadata angles); ``None``: the one the model's metadata names.
            * angle_mode: ``predicted`` (PBC), ``metadata`` (image metadata / overrides) or ``auto``
              (metadata when complete, else predicted).
            * off_nadir_deg, sensor_azimuth_deg: view overrides (ground incidence; bearing ground->sensor).
            * bands: 1-based band numbers (three, or one replicated). pixel_coords: accept no georeference.
            * out_crs: output CRS (default: the image's). dem: DEM raster for CityJSON base elevations.
            * providers, threads: onnxruntime execution providers and thread count.
            * tile_overlap_px: tile overlap in model pixels (default: the model's ``max_building_px``).
            * tta: test-time augmentation, the number of mirrored/turned copies of each tile the model
              runs on and whose answers are fused (1 = off, 2, 4, 8; see :mod:`mlsbrn_geo.tta`);
              ``None``: the model's ``tta`` (the embedded default model names 4).
            * max_tiles: the most tiles a run may plan (:data:`DEFAULT_MAX_TILES`); a bigger plan stops
              before the first tile with its estimate (:func:`estimate_work`); ``None``: no limit.
        progress, cancel: per-tile progress callback and cancellation token.

    Every value is checked before the first tile: a bad one raises :class:`InputError` naming it.
    """
    t_start = time.perf_counter()
    opts = ReconstructOptions.from_kwargs(options, **kwargs).validate()
    opts = dataclasses.replace(opts, out_crs=parse_crs(opts.out_crs, "out_crs (CLI: --out-crs)"))
    if hasattr(image, "name") and hasattr(image, "read") and not isinstance(image, RasterSource):
        image = image.name  # an open rasterio dataset: reopen it by name (windows, masks, tags)
    # the image first: a missing or bad image is reported before anything about the model
    own_source = not isinstance(image, RasterSource)
    source = RasterSource(image, bands=opts.bands, pixel_coords=opts.pixel_coords) if own_source else image
    try:
        _check_out_crs(source, opts.out_crs)
        predictor = load_model(model, opts.providers, opts.threads)
        with rasterio.Env(**_gdal_options(source)):
            done = reconstruct_source(source, predictor, opts, t_start, progress, cancel)
    finally:
        if own_source:
            source.close()
    choice = done.choice
    return ReconstructionResult(
        done.buildings,
        done.roofs,
        choice.view,
        choice.source,
        done.run,
        metric_crs=source.work_crs,
        dem=opts.dem,
        tiles=done.tiles,
    )
