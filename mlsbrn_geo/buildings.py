"""Building records: merged tile detections -> footprints and roofs in map coordinates with attributes.

Columns of the ``buildings`` GeoDataFrame (one row per building, footprint polygons):

* ``id``: stable integer 1..N (sorted by footprint position, top-left first);
* ``height_m``: the height written to the outputs (predicted; geometric when the model has no height
  head); ``height_pred_m`` (model) and ``height_geom_m`` (from the offset and the view geometry,
  ``|offset_m| / tan(off_nadir)``, NaN at nadir);
* ``score``; ``offset_dx_px``, ``offset_dy_px`` (roof - footprint, source image pixels, x right, y down);
  ``offset_dx_m``, ``offset_dy_m`` (the same on the ground, metres east / north);
* ``area_m2`` (footprint), ``roof_area_m2``; ``reg_status`` (see :mod:`mlsbrn_geo.regularise`); ``tile``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Tuple

import geopandas as gpd
import numpy as np
import shapely

from . import view as view_geometry
from .regularise import regularise
from .tiling import MergedBuildings, Space, TileBuildings
from .vectorize import pixel_to_map, reproject, translate
from .view import ViewGeometry

if TYPE_CHECKING:
    from .raster import RasterSource


@dataclass
class BuildingOptions:
    """How a tile's footprints are finished: regularisation method, tolerance (m), smallest area (m2)."""

    regularise: str = "right_angles"
    tolerance_m: float = 1.0
    min_area_m2: float = 10.0
    use_predicted_height: bool = True


@dataclass(frozen=True)
class WorkFrame:
    """The coordinates buildings are held in between the tiles and the outputs (small, picklable).

    Attributes:
        image_crs: the image's CRS; ``None`` for an image without georeference (``pixel_coords``): the
            work space is then source pixels, with metres assumed = ``model_gsd_m`` per pixel.
        work_crs: the metric CRS buildings are regularised in (the image's projected CRS, or a local
            UTM zone for a geographic one); ``None`` without georeference.
        transform: source pixel (col, row) -> image CRS (affine); metric_transform: -> work CRS.
        model_gsd_m: the model's GSD, metres per model pixel.
    """

    image_crs: Any
    work_crs: Any
    transform: Any
    metric_transform: Any
    model_gsd_m: float

    @classmethod
    def of(cls, source: RasterSource, model_gsd_m: float) -> WorkFrame:
        return cls(source.crs, source.work_crs, source.transform, source.metric_transform, float(model_gsd_m))

    @property
    def georeferenced(self) -> bool:
        return self.image_crs is not None

    @property
    def unit_m(self) -> float:
        """Metres per work-space unit: 1 in a CRS, the model GSD in source pixels."""
        return 1.0 if self.georeferenced else self.model_gsd_m


def finalise_tile(res: TileBuildings, frame: WorkFrame, options: BuildingOptions) -> TileBuildings:
    """One tile's buildings from source pixels to the work CRS, footprints regularised: a new record.

    Done per tile, as soon as the tile is vectorised, so that only the final polygons are held for the
    whole image (memory grows with the buildings' final size, not with their traced outlines and the
    regularisation's intermediates). Footprints below ``min_area_m2`` are dropped here. The result is
    in :attr:`Space.WORK` with ``reg_status`` and ``anchors_px`` (footprint centroids, source pixels, for
    the stable ids); a record already in work space is returned as it is.
    """
    if res.space is Space.WORK:
        return res
    if len(res) == 0:
        return dataclasses.replace(res, space=Space.WORK)
    feet = np.asarray(res.footprints, dtype=object)
    roofs = np.asarray(res.roofs, dtype=object)
    anchors = shapely.get_coordinates(shapely.centroid(feet)).reshape(-1, 2)
    if not frame.georeferenced:
        work_f, work_r = feet, roofs
    else:
        work_f = pixel_to_map(feet, frame.transform)
        work_r = pixel_to_map(roofs, frame.transform)
        if frame.work_crs != frame.image_crs:
            work_f = reproject(work_f, frame.image_crs, frame.work_crs)
            work_r = reproject(work_r, frame.image_crs, frame.work_crs)
    unit = frame.unit_m
    tol, min_area = options.tolerance_m / unit, options.min_area_m2 / unit**2
    reg = regularise(work_f, options.regularise, tol, min_area)
    k = np.flatnonzero(reg.keep)
    return dataclasses.replace(
        res,
        space=Space.WORK,
        footprints=list(reg.geometries[k]),
        roofs=list(work_r[k]),
        reg_status=[reg.status[i] for i in k],
        anchors_px=anchors[k],
        scores=res.scores[k],
        heights=res.heights[k],
        offsets_model=res.offsets_model[k],
        offsets_src=res.offsets_src[k],
    )


def shift_roofs_by_height(
    merged: MergedBuildings, frame: WorkFrame, view: ViewGeometry, scale: Tuple[float, float]
) -> MergedBuildings:
    """``roof_height`` footprints: each roof outline (work CRS) moved back by ``view.offset_px(height)``.

    The offset of a building of height ``h`` is ``h * tan(off_nadir) / gsd`` pixels along the image's
    offset direction (eq. 1); ``view`` is in source image axes and ``scale`` is source pixels per model
    pixel. The new record's offsets are these geometric offsets (the roof-to-footprint vector actually
    used).
    """
    if len(merged) == 0:
        return merged
    off_src = np.asarray(view.offset_px(np.asarray(merged.heights, dtype=np.float64)), dtype=np.float64)
    off_src = off_src.reshape(-1, 2)
    if not frame.georeferenced:
        shift = off_src  # work space = source pixels
    else:
        shift = view_geometry.pixel_vector_to_map(off_src, frame.metric_transform)
    return dataclasses.replace(
        merged,
        footprints=list(translate(merged.footprints, -shift)),
        offsets_src=off_src,
        offsets_model=off_src / np.asarray(scale, dtype=np.float64).reshape(1, 2),
    )


def _attributes(
    merged: MergedBuildings, frame: WorkFrame, view: ViewGeometry, use_predicted_height: bool
) -> dict:
    """The columns of the buildings layer (merged order), see the module docstring."""
    work_f = np.asarray(merged.footprints, dtype=object)
    work_r = np.asarray(merged.roofs, dtype=object)
    n = len(work_f)
    unit = frame.unit_m
    offsets_src = np.asarray(merged.offsets_src, dtype=np.float64).reshape(-1, 2)
    if not frame.georeferenced:
        offsets_m = offsets_src * unit * np.array([1.0, -1.0])
    elif n:
        offsets_m = view_geometry.pixel_vector_to_map(offsets_src, frame.metric_transform)
    else:
        offsets_m = np.zeros((0, 2))
    h_pred = np.asarray(merged.heights, dtype=np.float64)
    h_geom = view_geometry.height_from_offset(offsets_m, 1.0, view.off_nadir_deg) if n else np.zeros(0)
    return {
        "height_m": h_pred if use_predicted_height else h_geom,
        "height_pred_m": h_pred if use_predicted_height else np.full(n, np.nan),
        "height_geom_m": h_geom,
        "score": np.asarray(merged.scores, dtype=np.float64),
        "offset_dx_px": offsets_src[:, 0],
        "offset_dy_px": offsets_src[:, 1],
        "offset_dx_m": offsets_m[:, 0],
        "offset_dy_m": offsets_m[:, 1],
        "area_m2": shapely.area(work_f) * unit**2 if n else np.zeros(0),
        "roof_area_m2": shapely.area(work_r) * unit**2 if n else np.zeros(0),
        "reg_status": np.asarray(merged.reg_status, dtype=object),
        "tile": np.asarray(merged.tile, dtype=np.int64),
    }


def assemble(
    merged: MergedBuildings,
    frame: WorkFrame,
    view: ViewGeometry,
    out_crs: Any = None,
    use_predicted_height: bool = True,
) -> Tuple[gpd.GeoDataFrame, gpd.GeoDataFrame]:
    """Merged buildings (work CRS, from :func:`finalise_tile`) -> (buildings, roofs) with attributes,
    in ``out_crs`` (default: the image's CRS; no CRS without georeference)."""
    attrs = _attributes(merged, frame, view, use_predicted_height)
    n = len(merged)
    # Stable ids: sort by footprint centroid, top-left first (row then column in source pixels).
    anchors = np.asarray(merged.anchors_px, dtype=np.float64).reshape(-1, 2)
    idx = np.lexsort((anchors[:, 0], anchors[:, 1])) if n else np.zeros(0, dtype=int)
    crs = frame.work_crs if frame.georeferenced else None
    cols = {k: v[idx] for k, v in attrs.items()}
    ids = np.arange(1, idx.size + 1, dtype=np.int64)
    feet = np.asarray(merged.footprints, dtype=object)
    roofs = np.asarray(merged.roofs, dtype=object)
    b = gpd.GeoDataFrame({"id": ids, **cols}, geometry=list(feet[idx]), crs=crs)
    r = gpd.GeoDataFrame(
        {"id": ids, "height_m": cols["height_m"], "score": cols["score"]}, geometry=list(roofs[idx]), crs=crs
    )
    target = out_crs if out_crs is not None else (frame.image_crs if frame.georeferenced else None)
    if target is not None and crs is not None:
        b = b.to_crs(target)
        r = r.to_crs(target)
    return b, r
