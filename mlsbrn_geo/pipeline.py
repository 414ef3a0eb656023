"""The reconstruction pipeline, in the steps a run takes, with typed records between them::

    plan  -> tiles -> merge -> view -> assemble -> record
    RunPlan  [TileBuildings]  MergedBuildings  ViewChoice  (buildings, roofs)  run record (dict)

* :func:`plan`: what a run will do, before any pixel is read: the tile plan (:class:`TileJob` records),
  the overlap, the work estimate (checked against ``max_tiles``), the per-tile settings and the view the
  image's metadata gives. A run that cannot go through fails here, before the first tile.
* :func:`process_tile`: one tile job, a pure function of (model, source window, job, settings): read,
  infer, keep the detections the tile owns, vectorise, move to the work CRS and regularise. A scheduler
  (Dask) can run it anywhere: the job and the :class:`TileSettings` are small picklable records.
* :func:`run_tiles`: every job in turn, with progress and cancellation.
* :func:`~mlsbrn_geo.tiling.merge_tiles`: one building per building across the seams.
* :func:`choose_view`: the image's view angles (predicted by the model, or from the metadata).
* :func:`assemble`: footprints (``roof_height`` shifted by the view), attributes, ids, output CRS.
* :func:`run_record`: the run record (model, image, angles, parameters, timings).

:func:`reconstruct_source` chains them; :func:`mlsbrn_geo.api.reconstruct` opens the image and the
model and calls it, ``mlsbrn info`` calls :func:`plan` only.
"""

from __future__ import annotations

import datetime as _dt
import math
import time
from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Sequence, Tuple

import geopandas as gpd
import numpy as np

from . import __version__
from . import buildings as _buildings
from . import view as view_geometry
from .buildings import BuildingOptions, WorkFrame, finalise_tile, shift_roofs_by_height
from .contract import ModelMetadata
from .errors import InputError
from .model import Predictor
from .options import ReconstructOptions
from .progress import CancelToken, ProgressCallback, check, report
from .raster import RasterSource
from .tiling import (
    MergedBuildings,
    PostParams,
    TileBuildings,
    TileJob,
    TilePlan,
    WorkEstimate,
    count_tiles,
    image_angles,
    merge_tiles,
    plan_tiles,
    required_overlap,
    run_tile,
)
from .tta import with_tta
from .view import ViewGeometry


# ---- plan ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TileSettings:
    """What every tile job of a run shares: detection post-processing, footprint finishing, work frame."""

    post: PostParams
    buildings: BuildingOptions
    frame: WorkFrame


@dataclass(frozen=True)
class MetadataView:
    """The view the image's metadata (or the caller's overrides) gives; ``view`` is ``None`` when
    incomplete; ``source`` names where it came from (``arguments``, ``sidecar``, ``IMD``, ...)."""

    view: Optional[ViewGeometry]
    source: Optional[str]


@dataclass(frozen=True)
class RunPlan:
    """What a run will do, known before any pixel is read.

    Attributes:
        tiles: the tile plan (:class:`TileJob` records); overlap_px: tile overlap, model pixels.
        work: tiles, model runs and time (:class:`WorkEstimate`).
        settings: the per-tile settings; metadata_view: the view from the image's metadata.
        image_gsd_m: the image's GSD in metres (the model's for an image without georeference).
    """

    tiles: TilePlan
    overlap_px: int
    work: WorkEstimate
    settings: TileSettings
    metadata_view: MetadataView
    image_gsd_m: float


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


def footprint_source(asked: Optional[str], meta: ModelMetadata) -> str:
    """The caller's source, else the model's; ``rofe`` falls back to ``roof_offset`` without a ROFE head."""
    source = asked or meta.footprint_source
    if source == "rofe" and not meta.module_on("rofe"):
        return "roof_offset"
    return source


def min_offset_px(md: MetadataView, options: ReconstructOptions, scale: Sequence[float]) -> float:
    """The shortest offset in tile pixels: the metadata view's offset of a ``min_height_m`` building,
    when the run projects offsets onto that view (:func:`offset_direction`), else 0.
    ``scale``: source pixels per model pixel (x, y)."""
    if offset_direction(md, options, scale) is None:
        return 0.0
    dx, dy = np.asarray(md.view.offset_px(1.0), dtype=np.float64).reshape(2)
    return float(options.min_height_m) * math.hypot(dx / float(scale[0]), dy / float(scale[1]))


def offset_direction(
    md: MetadataView, options: ReconstructOptions, scale: Sequence[float]
) -> Optional[Tuple[float, float]]:
    """The unit offset direction ``(dx, dy)`` in tile axes that a run projects the model's offsets onto:
    the metadata view's when the run uses it (``angle_mode`` ``metadata``, or ``auto`` with metadata),
    else ``None``. ``scale``: source pixels per model pixel (x, y)."""
    if md.view is None or options.angle_mode == "predicted":
        return None
    ux, uy = md.view.offset_unit
    dx, dy = ux / float(scale[0]), uy / float(scale[1])
    n = math.hypot(dx, dy)  # > 0: a unit vector over finite positive scales
    return (dx / n, dy / n)


def tile_settings(
    source: RasterSource,
    meta: ModelMetadata,
    options: ReconstructOptions,
    direction: Optional[Tuple[float, float]] = None,
    min_offset: float = 0.0,
) -> TileSettings:
    """The per-tile settings: the options, completed by the model's metadata; ``direction``,
    ``min_offset``: see :func:`offset_direction` and :func:`min_offset_px`."""
    score = options.score_threshold if options.score_threshold is not None else meta.score_threshold
    post = PostParams(
        score_threshold=float(score),
        mask_threshold=float(meta.mask_threshold),
        footprint_source=footprint_source(options.footprint_source, meta),
        offset_direction=direction,
        min_offset_px=float(min_offset),
    )
    if post.footprint_source == "roof_height" and not meta.module_on("height"):
        raise InputError(
            f"footprint_source='roof_height' needs a model with a height head ({meta.model_name} has none); "
            "use footprint_source='rofe' or 'roof_offset'"
        )
    finish = BuildingOptions(
        options.regularise,
        options.tolerance_m,
        options.min_area_m2,
        use_predicted_height=meta.module_on("height"),
    )
    return TileSettings(post, finish, WorkFrame.of(source, float(meta.gsd_m)))


def metadata_view(source: RasterSource, options: ReconstructOptions, gsd_m: float) -> MetadataView:
    """The view of the image's metadata, with the caller's overrides (source image axes, ``gsd_m``)."""
    vm = source.view_metadata()
    off = options.off_nadir_deg if options.off_nadir_deg is not None else vm.off_nadir_deg
    az = options.sensor_azimuth_deg if options.sensor_azimuth_deg is not None else vm.sensor_azimuth_deg
    where = "arguments" if options.off_nadir_deg is not None else vm.source
    if off is None or (az is None and vm.offset_angle_deg is None):
        return MetadataView(None, None)
    if az is not None and source.crs is not None:
        ang = float(view_geometry.offset_angle_from_sensor_azimuth(az, source.metric_transform))
    elif vm.offset_angle_deg is not None:
        ang = float(vm.offset_angle_deg)
    else:  # pixel coordinates, north assumed up
        ang = float(view_geometry.offset_angle_from_sensor_azimuth(az, (1, 0, 0, 0, -1, 0)))
    return MetadataView(ViewGeometry(float(off), ang, gsd_m), where)


def estimate(
    source: RasterSource, meta: ModelMetadata, options: ReconstructOptions
) -> Tuple[int, WorkEstimate]:
    """The first half of :func:`plan`: the tile overlap (model px) and the work, not checked against
    ``max_tiles`` (``mlsbrn info`` shows it); no tile is listed yet."""
    overlap = required_overlap(meta.max_building_px, meta.tile_size, options.tile_overlap_px)
    return overlap, estimate_work(source, meta, overlap, options.tta or meta.tta)


def plan(source: RasterSource, meta: ModelMetadata, options: ReconstructOptions) -> RunPlan:
    """Plan a run of ``meta``'s model on ``source``; :class:`InputError` when it cannot go through
    (over ``max_tiles``, a footprint source the model cannot give, ``angle_mode='metadata'`` without
    metadata)."""
    overlap, work = estimate(source, meta, options)
    work.check(options.max_tiles)
    tiles = plan_tiles(source.width, source.height, meta.tile_size, overlap, work.scale)
    gsd = source.gsd_m if source.gsd_m is not None else float(meta.gsd_m)
    md = metadata_view(source, options, gsd)
    if options.angle_mode == "metadata" and md.view is None:
        raise InputError(
            "angle_mode='metadata' but the image has no usable view metadata (IMD, DIMAP, tags or "
            "IMAGE.view.json sidecar); pass off_nadir_deg and sensor_azimuth_deg (CLI: --off-nadir, --azimuth)"
        )
    settings = tile_settings(
        source,
        meta,
        options,
        offset_direction(md, options, work.scale),
        min_offset_px(md, options, work.scale),
    )
    return RunPlan(tiles, overlap, work, settings, md, gsd)


# ---- tiles -----------------------------------------------------------------------------------------------
def process_tile(
    source: RasterSource, predictor: Predictor, job: TileJob, settings: TileSettings
) -> TileBuildings:
    """One tile job: its buildings in the work CRS, footprints regularised (``timings`` in seconds)."""
    res = run_tile(source, predictor, job, settings.post)
    t0 = time.perf_counter()
    # to the work CRS and regularised now: only final polygons are held for the whole image
    res = finalise_tile(res, settings.frame, settings.buildings)
    res.timings["post"] = res.timings.get("post", 0.0) + time.perf_counter() - t0
    return res


def run_tiles(
    source: RasterSource,
    predictor: Predictor,
    run_plan: RunPlan,
    progress: Optional[ProgressCallback] = None,
    cancel: Optional[CancelToken] = None,
) -> List[TileBuildings]:
    """Every tile job of the plan in turn; progress after each, cancellation checked before each."""
    results: List[TileBuildings] = []
    total = len(run_plan.tiles)
    report(progress, 0, total, "tiles")
    for job in run_plan.tiles:
        check(cancel)
        results.append(process_tile(source, predictor, job, run_plan.settings))
        report(progress, job.index + 1, total, f"{sum(len(r) for r in results)} buildings")
    check(cancel)
    return results


# ---- view ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ViewChoice:
    """The view a run uses (``view``, from ``source``: predicted, metadata or none) and both candidates."""

    view: ViewGeometry
    source: str
    predicted: Optional[ViewGeometry]
    metadata: MetadataView


def _angle_to_source_axes(sin_cos: Sequence[float], scale: Sequence[float]) -> float:
    """A tile-axes direction (sin, cos) -> degrees in source image axes (tiles are scaled, not rotated)."""
    s, c = float(sin_cos[0]), float(sin_cos[1])
    return float(view_geometry.offset_angle_deg(np.array([c * scale[0], s * scale[1]])))


def predicted_view(
    results: Sequence[TileBuildings], merged: MergedBuildings, meta: ModelMetadata, run_plan: RunPlan
) -> Optional[ViewGeometry]:
    """The view the model predicts: its PBC heads, else the buildings' offsets and heights."""
    scale, gsd = run_plan.tiles.scale, run_plan.image_gsd_m
    if meta.module_on("pbc"):
        tan_t, sincos = image_angles(results)
        if np.isfinite(tan_t) and np.all(np.isfinite(sincos)):
            off_nadir = math.degrees(math.atan(max(tan_t, 0.0)))
            return ViewGeometry(off_nadir, _angle_to_source_axes(sincos, scale), gsd)
    if len(merged.scores) and meta.module_on("height"):
        on, ang = view_geometry.image_angles_from_offsets(
            merged.offsets_model, merged.heights, float(meta.gsd_m)
        )
        if np.isfinite(on):
            rad = math.radians(ang)
            return ViewGeometry(on, _angle_to_source_axes((math.sin(rad), math.cos(rad)), scale), gsd)
    return None


def choose_view(
    mode: str, predicted: Optional[ViewGeometry], metadata: MetadataView, gsd_m: float
) -> ViewChoice:
    """The view of ``angle_mode`` ``mode`` (``auto``: metadata when complete, else predicted)."""
    if mode == "predicted" and predicted is None:
        raise InputError(
            "angle_mode='predicted' but the model predicted no image angles (no buildings found?)"
        )
    if mode == "metadata" or (mode == "auto" and metadata.view is not None):
        return ViewChoice(metadata.view, "metadata", predicted, metadata)
    if predicted is not None:
        return ViewChoice(predicted, "predicted", predicted, metadata)
    return ViewChoice(ViewGeometry(float("nan"), float("nan"), gsd_m), "none", predicted, metadata)


# ---- assemble --------------------------------------------------------------------------------------------
def assemble(
    merged: MergedBuildings, run_plan: RunPlan, view: ViewGeometry, out_crs: Any = None
) -> Tuple[gpd.GeoDataFrame, gpd.GeoDataFrame]:
    """(buildings, roofs) in ``out_crs``; ``roof_height`` footprints are the roofs moved back by the
    offset the view implies for their heights."""
    settings = run_plan.settings
    if settings.post.footprint_source == "roof_height":
        if not (np.isfinite(view.off_nadir_deg) and np.isfinite(view.offset_angle_deg)):
            raise InputError(
                "footprint_source='roof_height' needs the image's view angles, but neither the metadata "
                "nor the model gave them; pass off_nadir_deg and sensor_azimuth_deg (CLI: --off-nadir, "
                "--azimuth) or use footprint_source='rofe'"
            )
        merged = shift_roofs_by_height(merged, settings.frame, view, run_plan.tiles.scale)
    use_predicted = settings.buildings.use_predicted_height
    return _buildings.assemble(merged, settings.frame, view, out_crs, use_predicted_height=use_predicted)


# ---- record ----------------------------------------------------------------------------------------------
def _view_dict(v: Optional[ViewGeometry], source: RasterSource) -> Optional[Dict[str, float]]:
    if v is None:
        return None
    d = {"off_nadir_deg": v.off_nadir_deg, "offset_angle_deg": v.offset_angle_deg, "gsd_m": v.gsd_m}
    if source.crs is not None and np.isfinite(v.offset_angle_deg):
        d["sensor_azimuth_deg"] = v.sensor_azimuth_deg(source.metric_transform)
    return d


def _angle_check(choice: ViewChoice) -> Optional[Dict[str, float]]:
    """How far the predicted view is from the metadata's (both known)."""
    pred, md = choice.predicted, choice.metadata.view
    if pred is None or md is None:
        return None
    return {
        "offset_angle_diff_deg": float(
            view_geometry.angle_diff_deg(pred.offset_angle_deg, md.offset_angle_deg)
        ),
        "off_nadir_diff_deg": abs(pred.off_nadir_deg - md.off_nadir_deg),
    }


def _timings(
    results: Sequence[TileBuildings], t_start: float, t_post: float, t_end: float
) -> Dict[str, float]:
    """Seconds: reading, model and post-processing summed over the tiles, the merge and the total."""
    timings = {k: float(sum(r.timings.get(k, 0.0) for r in results)) for k in ("read", "model", "post")}
    timings["post"] += t_end - t_post
    timings["total"] = t_end - t_start
    return timings


@dataclass
class RunOutcome:
    """What the record is made of, after the run: its tiles' results, outputs, view and copies."""

    results: List[TileBuildings]
    buildings: gpd.GeoDataFrame
    choice: ViewChoice
    tta: int
    timings: Dict[str, float]


def run_record(
    source: RasterSource,
    predictor: Predictor,
    run_plan: RunPlan,
    options: ReconstructOptions,
    outcome: RunOutcome,
) -> Dict[str, Any]:
    """The run record: software, image, model, tiles, angles, parameters (as used) and timings."""
    meta, results, choice, b = predictor.metadata, outcome.results, outcome.choice, outcome.buildings
    md = choice.metadata
    post = run_plan.settings.post
    out_crs = options.out_crs
    return {
        "software": f"mlsbrn-geo {__version__}",
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "image": source.name,
        "image_size": [source.width, source.height],
        "image_crs": source.crs.to_string() if source.crs else None,
        "work_crs": source.work_crs.to_string() if source.work_crs else None,
        "output_crs": b.crs.to_string() if b.crs else None,
        "image_gsd_m": source.gsd_m,
        "bands": list(source.bands),
        "model": getattr(predictor, "path", None) and str(predictor.path),
        "execution_provider": getattr(predictor, "provider", None),
        "model_name": meta.model_name,
        "model_version": meta.model_version,
        "model_gsd_m": meta.gsd_m,
        "tile_size": meta.tile_size,
        "tile_overlap_px": run_plan.overlap_px,
        "tiles": len(run_plan.tiles),
        "tiles_skipped": sum(r.skipped for r in results),
        "detections_kept": int(sum(r.n_detections for r in results)),
        "buildings": len(b),
        "angle_mode": options.angle_mode,
        "angle_source": choice.source,
        "metadata_view_source": md.source if md.view is not None else None,
        "view_used": _view_dict(choice.view, source),
        "view_predicted": _view_dict(choice.predicted, source),
        "view_metadata": _view_dict(md.view, source),
        "angle_check": _angle_check(choice),
        "parameters": {
            **options.recorded(),
            "out_crs": str(out_crs) if out_crs is not None else None,
            "score_threshold": post.score_threshold,
            "footprint_source": post.footprint_source,
            "offsets_projected_onto": "metadata view" if post.offset_direction is not None else None,
            "min_offset_px": post.min_offset_px,
            "tta": outcome.tta,
        },
        "timings": outcome.timings,
    }


# ---- the whole run ---------------------------------------------------------------------------------------
@dataclass
class Reconstruction:
    """A run's result: buildings and roofs (output CRS), the view choice, the run record, tile indices."""

    buildings: gpd.GeoDataFrame
    roofs: gpd.GeoDataFrame
    choice: ViewChoice
    run: Dict[str, Any]
    tiles: List[int]


def reconstruct_source(
    source: RasterSource,
    predictor: Predictor,
    options: ReconstructOptions,
    t_start: float,
    progress: Optional[ProgressCallback] = None,
    cancel: Optional[CancelToken] = None,
) -> Reconstruction:
    """plan -> tiles -> merge -> view -> assemble -> record on an open image with a loaded model.

    ``options`` are checked and ``options.out_crs`` is a parsed CRS (or ``None``); ``t_start`` is the
    :func:`time.perf_counter` time the run started (for the record's total).
    """
    meta = predictor.metadata
    run_plan = plan(source, meta, options)
    runner, tta = with_tta(predictor, options.tta, run_plan.settings.post.score_threshold)
    results = run_tiles(source, runner, run_plan, progress, cancel)
    return finish_run(source, predictor, options, run_plan, results, tta, t_start)


def finish_run(
    source: RasterSource,
    predictor: Predictor,
    options: ReconstructOptions,
    run_plan: RunPlan,
    results: List[TileBuildings],
    tta: int,
    t_start: float,
) -> Reconstruction:
    """merge -> view -> assemble -> record on every tile's result (in tile-index order), wherever the
    tiles ran (here, or on a Dask cluster: :mod:`mlsbrn_geo.distributed`)."""
    meta = predictor.metadata
    t_post = time.perf_counter()
    merged = merge_tiles(results)
    predicted = predicted_view(results, merged, meta, run_plan)
    choice = choose_view(options.angle_mode, predicted, run_plan.metadata_view, run_plan.image_gsd_m)
    buildings, roofs = assemble(merged, run_plan, choice.view, options.out_crs)
    timings = _timings(results, t_start, t_post, time.perf_counter())
    outcome = RunOutcome(results, buildings, choice, tta, timings)
    run = run_record(source, predictor, run_plan, options, outcome)
    return Reconstruction(buildings, roofs, choice, run, [r.index for r in results])
