"""Tile plan, serialisable tile jobs (window in, buildings out) and the seam merge.

Tiles are ``tile_size`` model pixels square; in source pixels they are ``tile_size * scale`` wide, where
``scale = model gsd / image gsd`` per axis (windows are resampled to the model GSD on read). Neighbouring
tiles overlap by ``overlap`` model pixels, at least the biggest building plus its roof offset, so that
every building lies whole inside at least one tile. Each tile owns a *core* (its share of the image,
the cores partition the raster); a tile keeps the detections whose building-box centre lies in its
core (plus a small margin) and that do not touch an inner tile edge; a greedy, score-ordered
suppression across tiles then removes the duplicates that the margins let through. Each building
therefore comes out once, from a tile that saw it whole.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from enum import Enum
from typing import TYPE_CHECKING, Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
import shapely
from rasterio.windows import Window
from shapely import wkb

from .model import Predictor, TileDetections, check_detections, model_label
from .options import FOOTPRINT_SOURCES
from .vectorize import masks_to_polygons, tile_to_source, translate
from .view import project_offsets

if TYPE_CHECKING:
    from .raster import RasterSource
#: Detections whose box comes this close (tile px) to an inner tile edge are dropped (seen cut).
EDGE_MARGIN_PX = 1.5
#: Centres within this margin (model px) outside the core are still kept (duplicates are suppressed).
CORE_MARGIN_PX = 4.0


@dataclass
class TileJob:
    """One tile: a window of the source raster and how it maps to the model input.

    Attributes:
        index: position in the plan.
        window: ``(col_off, row_off, width, height)`` in source pixels (inside the raster).
        out_shape: ``(h, w)`` model pixels the window is resampled to (padded to ``tile_size``).
        scale: ``(sx, sy)`` source pixels per model pixel (``window.width / out_w``, ...).
        core: ``(x0, y0, x1, y1)`` the part of the raster this tile owns, source pixels.
        edges: ``(left, top, right, bottom)``: which tile sides are raster edges.
        tile_size: model input side.
    """

    index: int
    window: Tuple[int, int, int, int]
    out_shape: Tuple[int, int]
    scale: Tuple[float, float]
    core: Tuple[float, float, float, float]
    edges: Tuple[bool, bool, bool, bool]
    tile_size: int

    @property
    def rio_window(self) -> Window:
        return Window(*self.window)

    def to_dict(self) -> Dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Dict[str, Any]) -> TileJob:
        return cls(
            index=int(d["index"]),
            window=tuple(int(v) for v in d["window"]),
            out_shape=tuple(int(v) for v in d["out_shape"]),
            scale=tuple(float(v) for v in d["scale"]),
            core=tuple(float(v) for v in d["core"]),
            edges=tuple(bool(v) for v in d["edges"]),
            tile_size=int(d["tile_size"]),
        )


@dataclass
class TilePlan:
    """All tile jobs covering a raster of ``width x height`` source pixels."""

    width: int
    height: int
    tile_size: int
    overlap: int
    scale: Tuple[float, float]
    jobs: List[TileJob] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.jobs)

    def __iter__(self):
        return iter(self.jobs)


def _axis_count(n_src: int, tile_src: int, stride_src: int) -> int:
    return 1 if n_src <= tile_src else int(math.ceil((n_src - tile_src) / stride_src)) + 1


def _axis_starts(n_src: int, tile_src: int, stride_src: int) -> List[int]:
    return [i * stride_src for i in range(_axis_count(n_src, tile_src, stride_src))]


def _sizes(
    tile_size: int, overlap: int, scale: Tuple[float, float]
) -> Tuple[Tuple[int, int], Tuple[int, int]]:
    """Tile and stride sizes (x, y) in source pixels."""
    if tile_size < 16:
        raise ValueError(f"tile_size {tile_size} too small")
    if not 0 <= overlap <= tile_size // 2:
        raise ValueError(
            f"tile overlap {overlap} px must be between 0 and half the tile ({tile_size // 2} px); "
            "use a model with bigger tiles or a smaller overlap"
        )
    sx, sy = float(scale[0]), float(scale[1])
    tiles_src = (max(1, int(round(tile_size * sx))), max(1, int(round(tile_size * sy))))
    strides_src = (
        max(1, int(round((tile_size - overlap) * sx))),
        max(1, int(round((tile_size - overlap) * sy))),
    )
    return tiles_src, strides_src


def count_tiles(
    width: int, height: int, tile_size: int, overlap: int, scale: Tuple[float, float] = (1.0, 1.0)
) -> int:
    """How many tiles :func:`plan_tiles` would plan, computed without planning them."""
    (tw, th), (stx, sty) = _sizes(tile_size, overlap, scale)
    return _axis_count(width, tw, stx) * _axis_count(height, th, sty)


#: Seconds per model run on a 512 px tile: the default model with onnxruntime on this project's 2-core
#: CPU (462 ms/tile, docs/user-guide.md "Performance"); other tile sizes scale with the tile's area.
SECONDS_PER_512_TILE = 0.46


@dataclass
class WorkEstimate:
    """The work a run plans, known before any pixel is read.

    Attributes:
        tiles: tiles planned; ``tta``: model runs per tile; ``tile_size``: model pixels.
        scale: source pixels per model pixel (x, y); ``image_gsd_m``, ``model_gsd_m``: metres.
    """

    tiles: int
    tta: int
    tile_size: int
    scale: Tuple[float, float]
    image_gsd_m: Optional[float]
    model_gsd_m: float

    @property
    def model_runs(self) -> int:
        return self.tiles * self.tta

    @property
    def seconds(self) -> float:
        """At :data:`SECONDS_PER_512_TILE` (a 2-core CPU): a rough figure, faster on a GPU."""
        return self.model_runs * SECONDS_PER_512_TILE * (self.tile_size / 512.0) ** 2

    def describe(self) -> str:
        h = self.seconds / 3600.0
        t = f"{h:.1f} h" if h >= 1 else f"{self.seconds / 60.0:.0f} min"
        return f"{self.tiles} tiles x {self.tta} model runs, about {t} on a 2-core CPU"

    def check(self, max_tiles: Optional[int]) -> None:
        """Raise :class:`~mlsbrn_geo.errors.InputError` with the estimate when over ``max_tiles``."""
        from .errors import InputError

        if max_tiles is None or self.tiles <= max_tiles:
            return
        hint = ""
        up = 1.0 / min(self.scale)
        if self.image_gsd_m is not None and up > 4:
            hint = (
                f"; the image's GSD ({self.image_gsd_m:.3g} m) is {up:.0f}x coarser than the model's "
                f"({self.model_gsd_m:g} m): check its georeference or use a model for this GSD"
            )
        raise InputError(
            f"this run plans {self.describe()}, more than the limit of {max_tiles} tiles{hint}; "
            f"pass --max-tiles {self.tiles} (API: max_tiles={self.tiles}) to run it anyway"
        )

    def to_dict(self) -> Dict[str, Any]:
        return {
            "tiles": self.tiles,
            "tta": self.tta,
            "model_runs": self.model_runs,
            "seconds_2core_cpu": round(self.seconds, 1),
            "estimate": self.describe(),
        }


def plan_tiles(
    width: int, height: int, tile_size: int, overlap: int, scale: Tuple[float, float] = (1.0, 1.0)
) -> TilePlan:
    """Cover ``width x height`` source pixels with tiles of ``tile_size`` model pixels.

    ``overlap`` is in model pixels and must be less than half the tile; ``scale`` is source pixels per
    model pixel along x and y.
    """
    sx, sy = float(scale[0]), float(scale[1])
    tiles_src, strides_src = _sizes(tile_size, overlap, scale)
    xs = _axis_starts(width, tiles_src[0], strides_src[0])
    ys = _axis_starts(height, tiles_src[1], strides_src[1])
    half = (tiles_src[0] - strides_src[0]) / 2.0, (tiles_src[1] - strides_src[1]) / 2.0
    plan = TilePlan(width, height, tile_size, overlap, (sx, sy))
    for j, y0 in enumerate(ys):
        for i, x0 in enumerate(xs):
            w = min(tiles_src[0], width - x0)
            h = min(tiles_src[1], height - y0)
            out_w = min(tile_size, max(1, int(round(w / sx))))
            out_h = min(tile_size, max(1, int(round(h / sy))))
            cx0 = 0.0 if i == 0 else x0 + half[0]
            cy0 = 0.0 if j == 0 else y0 + half[1]
            cx1 = float(width) if i == len(xs) - 1 else xs[i + 1] + half[0]
            cy1 = float(height) if j == len(ys) - 1 else ys[j + 1] + half[1]
            plan.jobs.append(
                TileJob(
                    index=len(plan.jobs),
                    window=(x0, y0, w, h),
                    out_shape=(out_h, out_w),
                    scale=(w / out_w, h / out_h),
                    core=(cx0, cy0, cx1, cy1),
                    edges=(x0 == 0, y0 == 0, x0 + w >= width, y0 + h >= height),
                    tile_size=tile_size,
                )
            )
    return plan


# ----------------------------------------------------------------------------------------------------
# Tile results
# ----------------------------------------------------------------------------------------------------


class Space(str, Enum):
    """The coordinates a tile's polygons are in: ``SOURCE`` pixels (as :func:`run_tile` returns them) or
    the ``WORK`` CRS with regularised footprints (after :func:`mlsbrn_geo.buildings.finalise_tile`)."""

    SOURCE = "source"
    WORK = "work"


@dataclass
class TileBuildings:
    """Buildings found by one tile job (serialisable with :meth:`to_dict`).

    Attributes:
        footprints, roofs: shapely Polygons, in source pixels as a tile job returns them
            (``space is Space.SOURCE``), or in the work CRS with regularised footprints once
            :func:`mlsbrn_geo.buildings.finalise_tile` has made the work-space record (``Space.WORK``).
        scores: ``[N]``; heights: ``[N]`` predicted metres.
        offsets_model: ``[N, 2]`` roof - footprint in model pixels (model GSD) as the model predicted
            them (what the predicted view is estimated from).
        offsets_src: ``[N, 2]`` the offsets the footprints use, in source pixels: the model's, projected
            onto the view direction when ``PostParams.offset_direction`` gives one.
        off_nadir_tan, offset_angle_sincos: the tile's PBC prediction (tile axes); ``n_detections``
            is the tile's detection count (see :func:`image_angles` for the tiles' weights).
        reg_status, anchors_px: (work space) regularisation status and ``[N, 2]`` footprint centroids
            in source pixels (the traced outline's, for stable ids).
    """

    index: int
    footprints: List[Any] = field(default_factory=list)
    roofs: List[Any] = field(default_factory=list)
    scores: np.ndarray = field(default_factory=lambda: np.zeros(0))
    heights: np.ndarray = field(default_factory=lambda: np.zeros(0))
    offsets_model: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    offsets_src: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    off_nadir_tan: float = float("nan")
    offset_angle_sincos: Tuple[float, float] = (float("nan"), float("nan"))
    n_detections: int = 0
    skipped: bool = False
    timings: Dict[str, float] = field(default_factory=dict)
    space: Space = Space.SOURCE
    reg_status: List[str] = field(default_factory=list)
    anchors_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))

    def __len__(self) -> int:
        return len(self.footprints)

    def to_dict(self) -> Dict[str, Any]:
        return {
            "index": self.index,
            "footprints": [wkb.dumps(g, hex=True) for g in self.footprints],
            "roofs": [wkb.dumps(g, hex=True) for g in self.roofs],
            "scores": self.scores.tolist(),
            "heights": self.heights.tolist(),
            "offsets_model": self.offsets_model.tolist(),
            "offsets_src": self.offsets_src.tolist(),
            "off_nadir_tan": self.off_nadir_tan,
            "offset_angle_sincos": list(self.offset_angle_sincos),
            "n_detections": self.n_detections,
            "skipped": self.skipped,
            "timings": dict(self.timings),
            "space": self.space.value,
            "reg_status": list(self.reg_status),
            "anchors_px": self.anchors_px.tolist(),
        }

    @classmethod
    def from_dict(cls, d: Dict[str, Any]) -> TileBuildings:
        return cls(
            index=int(d["index"]),
            footprints=[wkb.loads(h, hex=True) for h in d["footprints"]],
            roofs=[wkb.loads(h, hex=True) for h in d["roofs"]],
            scores=np.asarray(d["scores"], dtype=np.float64),
            heights=np.asarray(d["heights"], dtype=np.float64),
            offsets_model=np.asarray(d["offsets_model"], dtype=np.float64).reshape(-1, 2),
            offsets_src=np.asarray(d["offsets_src"], dtype=np.float64).reshape(-1, 2),
            off_nadir_tan=float(d["off_nadir_tan"]),
            offset_angle_sincos=tuple(d["offset_angle_sincos"]),
            n_detections=int(d["n_detections"]),
            skipped=bool(d["skipped"]),
            timings=dict(d.get("timings", {})),
            space=Space(d.get("space", Space.SOURCE.value)),
            reg_status=[str(v) for v in d.get("reg_status", [])],
            anchors_px=np.asarray(d.get("anchors_px", []), dtype=np.float64).reshape(-1, 2),
        )


@dataclass
class PostParams:
    """Per-tile post-processing parameters."""

    score_threshold: float = 0.5
    mask_threshold: float = 0.5
    footprint_source: str = "rofe"  # one of FOOTPRINT_SOURCES
    max_nodata_fraction: float = 0.5
    #: Unit ``(dx, dy)`` in tile axes of the image's offset direction when its view metadata gives it:
    #: the model's offsets are projected onto it (:func:`mlsbrn_geo.view.project_offsets`); ``None``:
    #: offsets as the model gives them.
    offset_direction: Optional[Tuple[float, float]] = None
    #: With an ``offset_direction``: the shortest offset, tile px (the view's offset of the lowest
    #: building, ``ReconstructOptions.min_height_m``); a shorter projected offset is lengthened to it.
    min_offset_px: float = 0.0


def run_tile(source: RasterSource, model: Predictor, job: TileJob, params: PostParams) -> TileBuildings:
    """Read a tile, run the model, keep the detections this tile owns, vectorise them (source pixels)."""
    import time

    t0 = time.perf_counter()
    out_h, out_w = job.out_shape
    rgb, valid = source.read(job.rio_window, out_shape=(out_h, out_w))
    res = TileBuildings(index=job.index)
    if not valid.any():
        res.skipped = True
        res.timings = {"read": time.perf_counter() - t0, "model": 0.0, "post": 0.0}
        return res
    ts = job.tile_size
    if (out_h, out_w) != (ts, ts):
        img = np.zeros((3, ts, ts), dtype=np.float32)
        img[:, :out_h, :out_w] = rgb
        vmask = np.zeros((ts, ts), dtype=bool)
        vmask[:out_h, :out_w] = valid
    else:
        img, vmask = rgb, valid
    t1 = time.perf_counter()
    det = check_detections(model.predict(img, job), ts, model_label(model), job.index)
    t2 = time.perf_counter()
    res.off_nadir_tan = float(det.off_nadir_tan)
    res.offset_angle_sincos = (float(det.offset_angle_sincos[0]), float(det.offset_angle_sincos[1]))
    det = _filter(det, job, vmask, params)
    res.n_detections = len(det)
    if len(det):
        _vectorise(det, job, params, res)
    res.timings = {"read": t1 - t0, "model": t2 - t1, "post": time.perf_counter() - t2}
    return res


def _filter(det: TileDetections, job: TileJob, vmask: np.ndarray, params: PostParams) -> TileDetections:
    if len(det) == 0:
        return det
    keep = det.scores >= params.score_threshold
    b = det.boxes.astype(np.float64)
    out_h, out_w = job.out_shape
    left, top, right, bottom = job.edges
    m = EDGE_MARGIN_PX
    if not left:
        keep &= b[:, 0] > m
    if not top:
        keep &= b[:, 1] > m
    if not right:
        keep &= b[:, 2] < out_w - m
    if not bottom:
        keep &= b[:, 3] < out_h - m
    sx, sy = job.scale
    cx = job.window[0] + 0.5 * (b[:, 0] + b[:, 2]) * sx
    cy = job.window[1] + 0.5 * (b[:, 1] + b[:, 3]) * sy
    x0, y0, x1, y1 = job.core
    keep &= (cx >= x0 - CORE_MARGIN_PX * sx) & (cx < x1 + CORE_MARGIN_PX * sx)
    keep &= (cy >= y0 - CORE_MARGIN_PX * sy) & (cy < y1 + CORE_MARGIN_PX * sy)
    keep &= (b[:, 2] > b[:, 0]) & (b[:, 3] > b[:, 1])
    idx = np.flatnonzero(keep)
    if idx.size and params.max_nodata_fraction < 1.0 and not vmask.all():
        ok = []
        for k in idx:
            x1b, y1b, x2b, y2b = b[k]
            c0, r0 = max(0, int(x1b)), max(0, int(y1b))
            c1, r1 = max(c0 + 1, int(math.ceil(x2b))), max(r0 + 1, int(math.ceil(y2b)))
            crop = vmask[r0:r1, c0:c1]
            ok.append(crop.size > 0 and (1.0 - crop.mean()) <= params.max_nodata_fraction)
        idx = idx[np.asarray(ok, dtype=bool)]
    return det.select(idx)


def _vectorise(det: TileDetections, job: TileJob, params: PostParams, res: TileBuildings) -> None:
    roofs = masks_to_polygons(det.roof_masks, det.boxes, params.mask_threshold)
    offsets = det.offsets.astype(np.float64)
    if params.offset_direction is not None and len(offsets):
        offsets = project_offsets(offsets, params.offset_direction, params.min_offset_px)
    if params.footprint_source == "rofe":
        feet = masks_to_polygons(det.footprint_masks, det.boxes, params.mask_threshold)
    elif params.footprint_source == "roof_offset":
        feet = list(translate(roofs, -offsets))
    elif params.footprint_source == "roof_height":
        feet = list(roofs)  # the roof outline; shifted once the image's view is known (api)
    else:
        raise ValueError(
            f"footprint_source {params.footprint_source!r}: use one of {', '.join(FOOTPRINT_SOURCES)}"
        )
    ok = [k for k in range(len(det)) if feet[k] is not None and roofs[k] is not None]
    if not ok:
        return
    sx, sy = job.scale
    col, row = job.window[0], job.window[1]
    res.footprints = list(tile_to_source([feet[k] for k in ok], col, row, sx, sy))
    res.roofs = list(tile_to_source([roofs[k] for k in ok], col, row, sx, sy))
    res.scores = det.scores[ok].astype(np.float64)
    res.heights = det.heights[ok].astype(np.float64)
    res.offsets_model = det.offsets[ok].astype(np.float64)  # the model's own, for the predicted view
    res.offsets_src = offsets[ok] * np.array([sx, sy])


# ----------------------------------------------------------------------------------------------------
# Seam merge
# ----------------------------------------------------------------------------------------------------


@dataclass
class MergedBuildings:
    """The buildings of every tile, cross-tile duplicates removed (:func:`merge_tiles`), in one space.

    Attributes:
        footprints, roofs: shapely Polygons (the tiles' space: work CRS in a run).
        scores, heights: ``[N]``; offsets_model, offsets_src: ``[N, 2]`` roof - footprint in model and
            source pixels (as in :class:`TileBuildings`); tile: ``[N]`` the tile each came from.
        reg_status, anchors_px: (work space) regularisation status and ``[N, 2]`` footprint centroids
            in source pixels; empty for source-space tiles.
    """

    footprints: List[Any] = field(default_factory=list)
    roofs: List[Any] = field(default_factory=list)
    scores: np.ndarray = field(default_factory=lambda: np.zeros(0))
    heights: np.ndarray = field(default_factory=lambda: np.zeros(0))
    offsets_model: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    offsets_src: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    tile: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    reg_status: List[str] = field(default_factory=list)
    anchors_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))

    def __len__(self) -> int:
        return len(self.footprints)


def _suppressed_duplicates(
    feet: np.ndarray, scores: np.ndarray, tiles: np.ndarray, iou_threshold: float, ios_threshold: float
) -> np.ndarray:
    """Indices kept (sorted) by the greedy, score-ordered suppression of cross-tile duplicates."""
    order = np.argsort(-scores, kind="stable")
    tree = shapely.STRtree(feet)
    areas = shapely.area(feet)
    suppressed = np.zeros(len(feet), dtype=bool)
    keep = []
    for i in order:
        if suppressed[i]:
            continue
        keep.append(i)
        cand = tree.query(feet[i])
        cand = cand[(cand != i) & ~suppressed[cand] & (tiles[cand] != tiles[i])]
        if cand.size == 0:
            continue
        inter = shapely.area(shapely.intersection(feet[i], feet[cand]))
        union = areas[i] + areas[cand] - inter
        iou = inter / np.maximum(union, 1e-12)
        ios = inter / np.maximum(np.minimum(areas[i], areas[cand]), 1e-12)
        suppressed[cand[(iou > iou_threshold) | (ios > ios_threshold)]] = True
    return np.asarray(sorted(keep), dtype=int)


def merge_tiles(
    results: Sequence[TileBuildings], iou_threshold: float = 0.3, ios_threshold: float = 0.6
) -> MergedBuildings:
    """Concatenate tile results and suppress cross-tile duplicates (greedy by score).

    A building is a duplicate of a higher-scored kept one when their footprints overlap with IoU above
    ``iou_threshold`` or when the intersection covers ``ios_threshold`` of the smaller one (ratios: the
    same in source pixels and in the work CRS).
    """
    parts = [r for r in results if len(r)]
    spaces = {r.space for r in parts}
    if len(spaces) > 1:
        raise ValueError("merge_tiles: tile results in different spaces (source pixels and work CRS)")
    work = spaces == {Space.WORK}
    if not parts:
        return MergedBuildings()
    feet = [g for r in parts for g in r.footprints]
    scores_a = np.concatenate([r.scores for r in parts])
    tiles_a = np.concatenate([np.full(len(r), r.index) for r in parts])
    keep_a = _suppressed_duplicates(
        np.asarray(feet, dtype=object), scores_a, tiles_a, iou_threshold, ios_threshold
    )
    roofs = [g for r in parts for g in r.roofs]
    status = [s for r in parts for s in r.reg_status] if work else []
    return MergedBuildings(
        footprints=[feet[k] for k in keep_a],
        roofs=[roofs[k] for k in keep_a],
        scores=scores_a[keep_a],
        heights=np.concatenate([r.heights for r in parts])[keep_a],
        offsets_model=np.concatenate([r.offsets_model for r in parts])[keep_a],
        offsets_src=np.concatenate([r.offsets_src for r in parts])[keep_a],
        tile=tiles_a[keep_a],
        reg_status=[status[k] for k in keep_a] if work else [],
        anchors_px=(np.concatenate([r.anchors_px for r in parts])[keep_a] if work else np.zeros((0, 2))),
    )


def image_angles(results: Sequence[TileBuildings]) -> Tuple[float, Tuple[float, float]]:
    """Image-level PBC prediction: the tiles' predictions averaged, each weighted by the summed offset
    length (model px) of its buildings (by its detection count when every tile's offsets are zero).

    A tile whose roofs lean a few pixels says little about the direction they lean in; one with tall
    buildings says much, so offset length, not building count, is the weight.
    """
    tans, sc, lengths, counts = [], [], [], []
    for r in results:
        if r.skipped or not np.isfinite(r.off_nadir_tan):
            continue
        tans.append(r.off_nadir_tan)
        sc.append(r.offset_angle_sincos)
        off = np.asarray(r.offsets_model, dtype=np.float64).reshape(-1, 2)
        lengths.append(float(np.hypot(off[:, 0], off[:, 1]).sum()))
        counts.append(max(r.n_detections, 0))
    if not tans:
        return float("nan"), (float("nan"), float("nan"))
    wa = np.asarray(lengths if sum(lengths) > 0 else counts, dtype=np.float64)
    if wa.sum() <= 0:
        wa = np.ones_like(wa)
    t = float(np.average(tans, weights=wa))
    s = np.average(np.asarray(sc, dtype=np.float64), axis=0, weights=wa)
    return t, (float(s[0]), float(s[1]))


def required_overlap(max_building_px: int, tile_size: int, requested: Optional[int] = None) -> int:
    """The overlap (model px): the requested one, else the model's biggest building, capped at half a tile."""
    ov = int(requested) if requested is not None else int(max_building_px)
    return max(0, min(ov, tile_size // 2))


def run_job(
    image: str,
    model: str,
    job: Dict[str, Any],
    params: Optional[Dict[str, Any]] = None,
    bands: Optional[Sequence[int]] = None,
    pixel_coords: bool = False,
    tta: Optional[int] = None,
) -> Dict[str, Any]:
    """A tile job from plain data (paths + dicts) to plain data, for a worker on another machine.

    The worker opens the image and the model itself; the scene-wide stretch is recomputed identically
    from the same decimated read, so results equal those of an in-process run. ``tta``: test-time copies
    (:mod:`mlsbrn_geo.tta`; ``None``: the model's).
    """
    from .model import OnnxModel
    from .raster import RasterSource
    from .tta import with_tta

    post = PostParams(**(params or {}))
    predictor, _ = with_tta(OnnxModel(model), tta, post.score_threshold)
    with RasterSource(image, bands=bands, pixel_coords=pixel_coords) as src:
        res = run_tile(src, predictor, TileJob.from_dict(job), post)
    return res.to_dict()
