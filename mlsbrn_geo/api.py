"""Python API: ``reconstruct(image, model)`` -> :class:`ReconstructionResult` (buildings in the map CRS).

Example (a notebook)::

    from mlsbrn_geo.api import reconstruct
    res = reconstruct("scene.tif", "model.onnx", regularise="right_angles", tolerance_m=1.0)
    res.buildings.plot(column="height_m")
    res.to_gpkg("scene_buildings.gpkg")
    res.to_cityjson("scene_buildings.city.json")
"""

from __future__ import annotations

import datetime as _dt
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Optional, Sequence, Union

import geopandas as gpd
import numpy as np
import rasterio

from . import __version__
from . import view as view_geometry
from .buildings import BuildingOptions, assemble, finalise_tile, shift_roofs_by_height
from .contract import ModelMetadata
from .errors import InputError
from .model import OnnxModel, Predictor
from .progress import CancelToken, ProgressCallback, check, report
from .raster import RasterSource
from .regularise import METHODS
from .tiling import (
    FOOTPRINT_SOURCES,
    PostParams,
    TileBuildings,
    WorkEstimate,
    count_tiles,
    image_angles,
    merge_tiles,
    plan_tiles,
    required_overlap,
    run_tile,
)
from .tta import TTA_CHOICES, with_tta
from .view import ANGLE_MODES, ViewGeometry

PathLike = Union[str, "os.PathLike[str]"]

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


@dataclass
class ReconstructionResult:
    """Output of :func:`reconstruct`.

    Attributes:
        buildings: footprints (GeoDataFrame, output CRS) with the attributes of :mod:`mlsbrn_geo.buildings`.
        roofs: roof polygons, same ids.
        view: the :class:`ViewGeometry` used (source image axes, metric GSD); ``angle_source`` says
            whether it is "predicted" or "metadata".
        run: the run record (model, version, image, angles, parameters, timings).
        metric_crs: the metric CRS used for CityJSON (the work CRS).
    """

    buildings: gpd.GeoDataFrame
    roofs: gpd.GeoDataFrame
    view: ViewGeometry
    angle_source: str
    run: Dict[str, Any]
    metric_crs: Any = None
    dem: Optional[PathLike] = None
    tiles: list = field(default_factory=list, repr=False)

    def __len__(self) -> int:
        return len(self.buildings)

    def to_gpkg(self, path: PathLike, overwrite: bool = False, absolute_paths: bool = False) -> Path:
        """GeoPackage with layers ``buildings``, ``roofs`` and the run record table ``mlsbrn_run``.

        The record names the image and the model by paths relative to the GeoPackage's folder (GDAL
        ``/vsi`` paths by their last part), or by absolute paths with ``absolute_paths``.
        """
        from .writers.gpkg import write_gpkg

        t0 = time.perf_counter()
        run = self.run if absolute_paths else record_relative_to(self.run, Path(path).resolve().parent)
        write_gpkg(self.buildings, self.roofs, path, run=run, overwrite=overwrite)
        self.run.setdefault("timings", {})["write_gpkg"] = time.perf_counter() - t0
        return Path(path)

    def cityjson_document(self, dem: Optional[PathLike] = None) -> Dict[str, Any]:
        from .writers.cityjson import build_cityjson, sample_dem

        b = self.buildings
        if self.metric_crs is not None and b.crs is not None and b.crs != self.metric_crs:
            b = b.to_crs(self.metric_crs)
        dem = dem if dem is not None else self.dem
        base = None
        if dem is not None and len(b):
            pts = np.array([(p.x, p.y) for p in b.geometry.representative_point()])
            base = sample_dem(dem, pts, b.crs)
        attrs = b.drop(columns="geometry").to_dict("records")
        meta = {"title": f"mlsbrn-geo LoD1.2 buildings from {Path(str(self.run.get('image', ''))).name}"}
        return build_cityjson(
            list(b.geometry), b["height_m"].to_numpy(), b.crs, attrs, list(b["id"]), base, meta
        )

    def to_cityjson(
        self, path: PathLike, overwrite: bool = False, dem: Optional[PathLike] = None
    ) -> Dict[str, Any]:
        """CityJSON 2.0 LoD1.2 solids (metric CRS); returns the validation report."""
        from .writers.cityjson import write_cityjson

        t0 = time.perf_counter()
        rep = write_cityjson(self.cityjson_document(dem), path, overwrite=overwrite)
        self.run.setdefault("timings", {})["write_cityjson"] = time.perf_counter() - t0
        return rep

    def to_obj(self, path: PathLike, overwrite: bool = False, dem: Optional[PathLike] = None) -> None:
        from .writers.obj import write_obj

        write_obj(self.cityjson_document(dem), path, overwrite=overwrite)


def record_relative_to(run: Dict[str, Any], folder: Path) -> Dict[str, Any]:
    """A copy of a run record whose ``image`` and ``model`` paths are relative to ``folder``."""
    out = dict(run)
    for key in ("image", "model"):
        v = out.get(key)
        if not v:
            continue
        v = str(v)
        if v.startswith("/vsi") or "://" in v:
            out[key] = v.rstrip("/").rsplit("/", 1)[-1]
            continue
        try:
            out[key] = os.path.relpath(Path(v).resolve(), folder)
        except ValueError:  # another drive (Windows)
            out[key] = Path(v).name
    return out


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


#: The most tiles a run plans without ``max_tiles`` raised (CLI: ``--max-tiles``): about 40 minutes of
#: the default model (one copy per tile) on a 2-core CPU, a 17000 x 17000 px image at the model's GSD.
DEFAULT_MAX_TILES = 5000


def check_number(
    name: str, value: Any, lo: float = -math.inf, hi: float = math.inf, hi_open: bool = False
) -> None:
    """``value`` a finite number in ``[lo, hi]`` (``[lo, hi)`` with ``hi_open``), else :class:`InputError`."""
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    ok = (
        ok
        and math.isfinite(float(value))
        and lo <= float(value)
        and (float(value) < hi if hi_open else float(value) <= hi)
    )
    if not ok:
        bound = f"[{lo:g}, {hi:g}{')' if hi_open else ']'}" if math.isfinite(hi) else f">= {lo:g}"
        raise InputError(f"{name} = {value!r}: give a finite number {bound}")


def check_parameters(
    *,
    regularise: str = "right_angles",
    angle_mode: str = "auto",
    footprint_source: Optional[str] = None,
    tolerance_m: float = 1.0,
    min_area_m2: float = 10.0,
    score_threshold: Optional[float] = None,
    tta: Optional[int] = None,
    off_nadir_deg: Optional[float] = None,
    sensor_azimuth_deg: Optional[float] = None,
    threads: Optional[int] = None,
    tile_overlap_px: Optional[int] = None,
    max_tiles: Optional[int] = None,
) -> None:
    """Check :func:`reconstruct`'s values (before any file is opened); :class:`InputError` names the bad one."""
    if regularise not in METHODS:
        raise InputError(f"regularise={regularise!r}: choose one of {', '.join(METHODS)}")
    if angle_mode not in ANGLE_MODES:
        raise InputError(f"angle_mode={angle_mode!r}: choose one of {', '.join(ANGLE_MODES)}")
    if footprint_source is not None and footprint_source not in FOOTPRINT_SOURCES:
        raise InputError(
            f"footprint_source={footprint_source!r}: choose one of {', '.join(FOOTPRINT_SOURCES)}"
        )
    check_number("tolerance_m (CLI: --tolerance)", tolerance_m, 0.0, 1000.0)
    check_number("min_area_m2 (CLI: --min-area)", min_area_m2, 0.0)
    if score_threshold is not None:
        check_number("score_threshold (CLI: --score-threshold)", score_threshold, 0.0, 1.0)
    if tta is not None and tta not in TTA_CHOICES:
        raise InputError(f"tta={tta!r}: choose one of {', '.join(map(str, TTA_CHOICES))} (1 = off)")
    if off_nadir_deg is not None:
        check_number(
            "off_nadir_deg (CLI: --off-nadir), the angle at the ground in degrees",
            off_nadir_deg,
            0.0,
            90.0,
            True,
        )
    if sensor_azimuth_deg is not None:
        check_number(
            "sensor_azimuth_deg (CLI: --azimuth), degrees clockwise from north",
            sensor_azimuth_deg,
            -360.0,
            360.0,
        )
    if threads is not None:
        check_number("threads (CLI: --threads)", threads, 1, 1024)
    if tile_overlap_px is not None:
        check_number("tile_overlap_px (CLI: --overlap)", tile_overlap_px, 0, 1_000_000)
    if max_tiles is not None:
        check_number("max_tiles (CLI: --max-tiles)", max_tiles, 1)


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


def estimate_work(source: RasterSource, meta: ModelMetadata, overlap: int, tta: int = 1) -> WorkEstimate:
    """Tiles, model runs and time a run of ``meta``'s model on ``source`` would take (nothing is read)."""
    if source.gsd_m is not None:
        scale = (meta.gsd_m / source.gsd_xy_m[0], meta.gsd_m / source.gsd_xy_m[1])
    else:
        scale = (1.0, 1.0)
    if max(scale) > 64 or min(scale) < 1 / 64:
        raise InputError(
            f"image GSD {source.gsd_m:.3g} m is too far from the model's {meta.gsd_m} m "
            "(more than 64x); resample the image or use a model trained at a closer GSD"
        )
    tiles = count_tiles(source.width, source.height, meta.tile_size, overlap, scale)
    return WorkEstimate(tiles, int(tta), meta.tile_size, scale, source.gsd_m, float(meta.gsd_m))


def _angle_to_source_axes(sin_cos: Sequence[float], scale: Sequence[float]) -> float:
    """A tile-axes direction (sin, cos) -> degrees in source image axes (tiles are scaled, not rotated)."""
    s, c = float(sin_cos[0]), float(sin_cos[1])
    return float(view_geometry.offset_angle_deg(np.array([c * scale[0], s * scale[1]])))


def _footprint_source(asked: Optional[str], meta: ModelMetadata) -> str:
    """The caller's source, else the model's; ``rofe`` falls back to ``roof_offset`` without a ROFE head."""
    source = asked or meta.footprint_source
    if source == "rofe" and not meta.module_on("rofe"):
        return "roof_offset"
    return source


def reconstruct(
    image: Union[PathLike, RasterSource],
    model: Union[None, PathLike, Predictor] = None,
    *,
    score_threshold: Optional[float] = None,
    regularise: str = "right_angles",
    tolerance_m: float = 1.0,
    min_area_m2: float = 10.0,
    footprint_source: Optional[str] = None,
    angle_mode: str = "auto",
    off_nadir_deg: Optional[float] = None,
    sensor_azimuth_deg: Optional[float] = None,
    bands: Optional[Sequence[int]] = None,
    pixel_coords: bool = False,
    out_crs: Any = None,
    dem: Optional[PathLike] = None,
    providers: Optional[Sequence[str]] = None,
    threads: Optional[int] = None,
    tile_overlap_px: Optional[int] = None,
    tta: Optional[int] = None,
    max_tiles: Optional[int] = DEFAULT_MAX_TILES,
    progress: Optional[ProgressCallback] = None,
    cancel: Optional[CancelToken] = None,
) -> ReconstructionResult:
    """Reconstruct LoD1 buildings (footprint, roof, offset, height) from one georeferenced image.

    Args:
        image: any GDAL raster path (or an open :class:`RasterSource`).
        model: ``.onnx`` path, ``None`` for the embedded default, or a predictor object.
        score_threshold: detection threshold (default: the model's).
        regularise: one of ``right_angles``, ``right_angles_diagonals``, ``any_angle``, ``none``.
        tolerance_m: simplification tolerance, metres. min_area_m2: smallest footprint kept, m2.
        footprint_source: ``rofe`` (footprint mask), ``roof_offset`` (roof shifted back by the predicted
            offset) or ``roof_height`` (roof shifted back by the offset that the predicted height and the
            image's view imply, eq. 1: uses the view of ``angle_mode``, best with metadata angles);
            ``None``: the one the model's metadata names (``footprint_source``, ``rofe`` if it names none).
        angle_mode: ``predicted`` (PBC), ``metadata`` (image metadata / overrides) or ``auto``
            (metadata when complete, else predicted).
        off_nadir_deg, sensor_azimuth_deg: view overrides (ground incidence; bearing ground->sensor).
        bands: 1-based band numbers (three, or one replicated). pixel_coords: accept no georeference.
        out_crs: output CRS (default: the image's). dem: DEM raster for CityJSON base elevations.
        providers, threads: onnxruntime execution providers and thread count.
        tile_overlap_px: tile overlap in model pixels (default: the model's ``max_building_px``).
        tta: test-time augmentation, the number of mirrored/turned copies of each tile the model runs on
            and whose answers are fused (1 = off, 2, 4, 8; that many model runs per tile; see
            :mod:`mlsbrn_geo.tta`); ``None``: the model's ``tta`` (the embedded default model names 4).
        max_tiles: the most tiles a run may plan (:data:`DEFAULT_MAX_TILES`); a bigger plan stops
            before the first tile with its estimate (:func:`estimate_work`); ``None``: no limit.
        progress, cancel: per-tile progress callback and cancellation token.

    Every value is checked before the first tile: a bad one raises :class:`InputError` naming it.
    """
    t_start = time.perf_counter()
    check_parameters(
        regularise=regularise,
        angle_mode=angle_mode,
        footprint_source=footprint_source,
        tolerance_m=tolerance_m,
        min_area_m2=min_area_m2,
        score_threshold=score_threshold,
        tta=tta,
        off_nadir_deg=off_nadir_deg,
        sensor_azimuth_deg=sensor_azimuth_deg,
        threads=threads,
        tile_overlap_px=tile_overlap_px,
        max_tiles=max_tiles,
    )
    out_crs = parse_crs(out_crs, "out_crs (CLI: --out-crs)")
    if hasattr(image, "name") and hasattr(image, "read") and not isinstance(image, RasterSource):
        image = image.name  # an open rasterio dataset: reopen it by name (windows, masks, tags)
    # the image first: a missing or bad image is reported before anything about the model
    own_source = not isinstance(image, RasterSource)
    source = RasterSource(image, bands=bands, pixel_coords=pixel_coords) if own_source else image
    try:
        _check_out_crs(source, out_crs)
        predictor = load_model(model, providers, threads)
        meta = predictor.metadata
        with rasterio.Env(**_gdal_options(source)):
            return _run(
                source,
                predictor,
                meta,
                t_start,
                dict(
                    score_threshold=score_threshold,
                    regularise=regularise,
                    tolerance_m=tolerance_m,
                    min_area_m2=min_area_m2,
                    footprint_source=footprint_source,
                    angle_mode=angle_mode,
                    off_nadir_deg=off_nadir_deg,
                    sensor_azimuth_deg=sensor_azimuth_deg,
                    bands=bands,
                    pixel_coords=pixel_coords,
                    out_crs=str(out_crs) if out_crs is not None else None,
                    tile_overlap_px=tile_overlap_px,
                    tta=tta,
                    threads=threads,
                    providers=list(providers or []),
                    max_tiles=max_tiles,
                ),
                out_crs,
                dem,
                progress,
                cancel,
            )
    finally:
        if own_source:
            source.close()


def _run(
    source: RasterSource,
    predictor: Predictor,
    meta: Any,
    t_start: float,
    params: Dict[str, Any],
    out_crs: Any,
    dem: Optional[PathLike],
    progress: Optional[ProgressCallback],
    cancel: Optional[CancelToken],
) -> ReconstructionResult:
    overlap = required_overlap(meta.max_building_px, meta.tile_size, params["tile_overlap_px"])
    work = estimate_work(source, meta, overlap, params["tta"] or meta.tta)
    work.check(params["max_tiles"])
    scale = work.scale
    plan = plan_tiles(source.width, source.height, meta.tile_size, overlap, scale)
    post = PostParams(
        score_threshold=float(
            params["score_threshold"] if params["score_threshold"] is not None else meta.score_threshold
        ),
        mask_threshold=float(meta.mask_threshold),
        footprint_source=_footprint_source(params["footprint_source"], meta),
    )
    if post.footprint_source == "roof_height" and not meta.module_on("height"):
        raise InputError(
            f"footprint_source='roof_height' needs a model with a height head ({meta.model_name} has none); "
            "use footprint_source='rofe' or 'roof_offset'"
        )
    opts = BuildingOptions(
        params["regularise"],
        params["tolerance_m"],
        params["min_area_m2"],
        use_predicted_height=meta.module_on("height"),
    )
    # the metadata view first: a run that cannot use it fails before any tile is computed
    src_gsd = source.gsd_m if source.gsd_m is not None else float(meta.gsd_m)
    vm = source.view_metadata()
    md_off = params["off_nadir_deg"] if params["off_nadir_deg"] is not None else vm.off_nadir_deg
    md_az = (
        params["sensor_azimuth_deg"] if params["sensor_azimuth_deg"] is not None else vm.sensor_azimuth_deg
    )
    md_view: Optional[ViewGeometry] = None
    md_source = "arguments" if params["off_nadir_deg"] is not None else vm.source
    if md_off is not None and (md_az is not None or vm.offset_angle_deg is not None):
        if md_az is not None and source.crs is not None:
            ang = float(view_geometry.offset_angle_from_sensor_azimuth(md_az, source.metric_transform))
        elif vm.offset_angle_deg is not None:
            ang = float(vm.offset_angle_deg)
        else:  # pixel coordinates, north assumed up
            ang = float(view_geometry.offset_angle_from_sensor_azimuth(md_az, (1, 0, 0, 0, -1, 0)))
        md_view = ViewGeometry(float(md_off), ang, src_gsd)
    mode = params["angle_mode"]
    if mode == "metadata" and md_view is None:
        raise InputError(
            "angle_mode='metadata' but the image has no usable view metadata (IMD, DIMAP, tags or "
            "IMAGE.view.json sidecar); pass off_nadir_deg and sensor_azimuth_deg (CLI: --off-nadir, --azimuth)"
        )
    runner, tta = with_tta(predictor, params["tta"], post.score_threshold)
    results: list[TileBuildings] = []
    total = len(plan)
    report(progress, 0, total, "tiles")
    for job in plan:
        check(cancel)
        res = run_tile(source, runner, job, post)
        t0 = time.perf_counter()
        # to the work CRS and regularised now: only final polygons are held for the whole image
        finalise_tile(res, source, float(meta.gsd_m), opts)
        res.timings["post"] = res.timings.get("post", 0.0) + time.perf_counter() - t0
        results.append(res)
        report(progress, job.index + 1, total, f"{sum(len(r) for r in results)} buildings")
    check(cancel)
    t_post = time.perf_counter()
    merged = merge_tiles(results)

    # ---- image angles: predicted (PBC, or from offsets + heights) and from metadata ----
    pred_view: Optional[ViewGeometry] = None
    if meta.module_on("pbc"):
        tan_t, sincos = image_angles(results)
        if np.isfinite(tan_t) and np.all(np.isfinite(sincos)):
            pred_view = ViewGeometry(
                math.degrees(math.atan(max(tan_t, 0.0))), _angle_to_source_axes(sincos, plan.scale), src_gsd
            )
    if pred_view is None and len(merged["scores"]) and meta.module_on("height"):
        on, ang = view_geometry.image_angles_from_offsets(
            merged["offsets_model"], merged["heights"], float(meta.gsd_m)
        )
        if np.isfinite(on):
            rad = math.radians(ang)
            pred_view = ViewGeometry(
                on, _angle_to_source_axes((math.sin(rad), math.cos(rad)), plan.scale), src_gsd
            )
    if mode == "predicted" and pred_view is None:
        raise InputError(
            "angle_mode='predicted' but the model predicted no image angles (no buildings found?)"
        )
    if mode == "metadata" or (mode == "auto" and md_view is not None):
        view, angle_source = md_view, "metadata"
    elif pred_view is not None:
        view, angle_source = pred_view, "predicted"
    else:
        view, angle_source = ViewGeometry(float("nan"), float("nan"), src_gsd), "none"

    if post.footprint_source == "roof_height":
        if not (np.isfinite(view.off_nadir_deg) and np.isfinite(view.offset_angle_deg)):
            raise InputError(
                "footprint_source='roof_height' needs the image's view angles, but neither the metadata "
                "nor the model gave them; pass off_nadir_deg and sensor_azimuth_deg (CLI: --off-nadir, "
                "--azimuth) or use footprint_source='rofe'"
            )
        shift_roofs_by_height(merged, source, view, plan.scale)
    buildings, roofs = assemble(
        merged, source, view, float(meta.gsd_m), out_crs, use_predicted_height=opts.use_predicted_height
    )
    t_end = time.perf_counter()

    def view_dict(v: Optional[ViewGeometry]) -> Optional[Dict[str, float]]:
        if v is None:
            return None
        d = {"off_nadir_deg": v.off_nadir_deg, "offset_angle_deg": v.offset_angle_deg, "gsd_m": v.gsd_m}
        if source.crs is not None and np.isfinite(v.offset_angle_deg):
            d["sensor_azimuth_deg"] = v.sensor_azimuth_deg(source.metric_transform)
        return d

    check_ = None
    if pred_view is not None and md_view is not None:
        check_ = {
            "offset_angle_diff_deg": float(
                view_geometry.angle_diff_deg(pred_view.offset_angle_deg, md_view.offset_angle_deg)
            ),
            "off_nadir_diff_deg": abs(pred_view.off_nadir_deg - md_view.off_nadir_deg),
        }
    timings = {k: float(sum(r.timings.get(k, 0.0) for r in results)) for k in ("read", "model", "post")}
    timings["post"] += t_end - t_post
    timings["total"] = t_end - t_start
    run = {
        "software": f"mlsbrn-geo {__version__}",
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "image": source.name,
        "image_size": [source.width, source.height],
        "image_crs": source.crs.to_string() if source.crs else None,
        "work_crs": source.work_crs.to_string() if source.work_crs else None,
        "output_crs": buildings.crs.to_string() if buildings.crs else None,
        "image_gsd_m": source.gsd_m,
        "bands": list(source.bands),
        "model": getattr(predictor, "path", None) and str(predictor.path),
        "model_name": meta.model_name,
        "model_version": meta.model_version,
        "model_gsd_m": meta.gsd_m,
        "tile_size": meta.tile_size,
        "tile_overlap_px": overlap,
        "tiles": len(plan),
        "tiles_skipped": sum(r.skipped for r in results),
        "detections_kept": int(sum(r.n_detections for r in results)),
        "buildings": len(buildings),
        "angle_mode": mode,
        "angle_source": angle_source,
        "metadata_view_source": md_source if md_view is not None else None,
        "view_used": view_dict(view),
        "view_predicted": view_dict(pred_view),
        "view_metadata": view_dict(md_view),
        "angle_check": check_,
        "parameters": {
            **params,
            "score_threshold": post.score_threshold,
            "footprint_source": post.footprint_source,
            "tta": tta,
        },
        "timings": timings,
    }
    return ReconstructionResult(
        buildings,
        roofs,
        view,
        angle_source,
        run,
        metric_crs=source.work_crs,
        dem=dem,
        tiles=[r.index for r in results],
    )
