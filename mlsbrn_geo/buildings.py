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

from dataclasses import dataclass
from typing import Any, Dict, Optional

import geopandas as gpd
import numpy as np
import shapely

from . import view as view_geometry
from .regularise import regularise
from .tiling import TileBuildings
from .vectorize import pixel_to_map, reproject, translate
from .view import ViewGeometry


@dataclass
class BuildingOptions:
    regularise: str = "right_angles"
    tolerance_m: float = 1.0
    min_area_m2: float = 10.0
    use_predicted_height: bool = True


def finalise_tile(
    res: TileBuildings, source: Any, model_gsd_m: float, options: BuildingOptions
) -> TileBuildings:
    """One tile's buildings from source pixels to the work CRS, footprints regularised (in place).

    Done per tile, as soon as the tile is vectorised, so that only the final polygons are held for the
    whole image (memory grows with the buildings' final size, not with their traced outlines and the
    regularisation's intermediates). Footprints below ``min_area_m2`` are dropped here. The work CRS is
    the image's projected CRS (or its local metric CRS); without georeference it is source pixels.
    Sets ``res.space = "work"``, ``res.reg_status`` and ``res.anchors_px`` (footprint centroids, source
    pixels, for the stable ids).
    """
    if res.space == "work":
        return res
    n = len(res)
    res.space = "work"
    if n == 0:
        return res
    feet = np.asarray(res.footprints, dtype=object)
    roofs = np.asarray(res.roofs, dtype=object)
    anchors = shapely.get_coordinates(shapely.centroid(feet)).reshape(-1, 2)
    if source.crs is None:
        # No georeference: work in source pixels, metres assumed = model GSD per pixel.
        unit = float(model_gsd_m)
        work_f, work_r = feet, roofs
        tol, min_area = options.tolerance_m / unit, options.min_area_m2 / unit**2
    else:
        work_f = pixel_to_map(feet, source.transform)
        work_r = pixel_to_map(roofs, source.transform)
        if source.work_crs != source.crs:
            work_f = reproject(work_f, source.crs, source.work_crs)
            work_r = reproject(work_r, source.crs, source.work_crs)
        tol, min_area = options.tolerance_m, options.min_area_m2
    reg = regularise(work_f, options.regularise, tol, min_area)
    k = np.flatnonzero(reg.keep)
    res.footprints = list(reg.geometries[k])
    res.roofs = list(work_r[k])
    res.reg_status = [reg.status[i] for i in k]
    res.anchors_px = anchors[k]
    res.scores = res.scores[k]
    res.heights = res.heights[k]
    res.offsets_model = res.offsets_model[k]
    res.offsets_src = res.offsets_src[k]
    return res


def shift_roofs_by_height(
    merged: Dict[str, Any], source: Any, view: ViewGeometry, scale: Any
) -> Dict[str, Any]:
    """``roof_height`` footprints: each roof outline (work CRS) moved back by ``view.offset_px(height)``.

    The offset of a building of height ``h`` is ``h * tan(off_nadir) / gsd`` pixels along the image's
    offset direction (eq. 1); ``view`` is in source image axes and ``scale`` is source pixels per model
    pixel. The merged record's offsets become these geometric offsets (the roof-to-footprint vector
    actually used). Returns ``merged`` (modified).
    """
    n = len(merged["footprints"])
    if n == 0:
        return merged
    off_src = np.asarray(view.offset_px(np.asarray(merged["heights"], dtype=np.float64)), dtype=np.float64)
    off_src = off_src.reshape(-1, 2)
    if source.crs is None:
        shift = off_src  # work space = source pixels
    else:
        shift = view_geometry.pixel_vector_to_map(off_src, source.metric_transform)
    feet = translate(merged["footprints"], -shift)
    merged["footprints"] = list(feet)
    merged["offsets_src"] = off_src
    merged["offsets_model"] = off_src / np.asarray(scale, dtype=np.float64).reshape(1, 2)
    return merged


def assemble(
    merged: Dict[str, Any],
    source: Any,
    view: ViewGeometry,
    model_gsd_m: float,
    out_crs: Any = None,
    use_predicted_height: bool = True,
) -> tuple[gpd.GeoDataFrame, gpd.GeoDataFrame]:
    """Merged buildings (work CRS, from :func:`finalise_tile`) -> (buildings, roofs) with attributes."""
    work_f = np.asarray(merged["footprints"], dtype=object)
    work_r = np.asarray(merged["roofs"], dtype=object)
    n = len(work_f)
    pixel_mode = source.crs is None
    unit = float(model_gsd_m) if pixel_mode else 1.0
    offsets_src = np.asarray(merged["offsets_src"], dtype=np.float64).reshape(-1, 2)
    offsets_m = (
        view_geometry.pixel_vector_to_map(offsets_src, source.metric_transform) if n else np.zeros((0, 2))
    )
    if pixel_mode:
        offsets_m = offsets_src * unit * np.array([1.0, -1.0])
    h_pred = np.asarray(merged["heights"], dtype=np.float64)
    h_geom = view_geometry.height_from_offset(offsets_m, 1.0, view.off_nadir_deg) if n else np.zeros(0)
    height = h_pred if use_predicted_height else h_geom
    area = shapely.area(work_f) * unit**2 if n else np.zeros(0)
    roof_area = shapely.area(work_r) * unit**2 if n else np.zeros(0)
    attrs = {
        "height_m": height,
        "height_pred_m": h_pred if use_predicted_height else np.full(n, np.nan),
        "height_geom_m": h_geom,
        "score": np.asarray(merged["scores"], dtype=np.float64),
        "offset_dx_px": offsets_src[:, 0],
        "offset_dy_px": offsets_src[:, 1],
        "offset_dx_m": offsets_m[:, 0],
        "offset_dy_m": offsets_m[:, 1],
        "area_m2": area,
        "roof_area_m2": roof_area,
        "reg_status": np.asarray(merged["reg_status"], dtype=object),
        "tile": np.asarray(merged["tile"], dtype=np.int64),
    }
    # Stable ids: sort by footprint centroid, top-left first (row then column in source pixels).
    anchors = np.asarray(merged["anchors_px"], dtype=np.float64).reshape(-1, 2)
    idx = np.lexsort((anchors[:, 0], anchors[:, 1])) if n else np.zeros(0, dtype=int)
    crs = None if pixel_mode else source.work_crs
    cols = {k: v[idx] for k, v in attrs.items()}
    ids = np.arange(1, idx.size + 1, dtype=np.int64)
    b = gpd.GeoDataFrame({"id": ids, **cols}, geometry=list(work_f[idx]), crs=crs)
    r = gpd.GeoDataFrame(
        {"id": ids, "height_m": cols["height_m"], "score": cols["score"]}, geometry=list(work_r[idx]), crs=crs
    )
    target = out_crs if out_crs is not None else (None if pixel_mode else source.crs)
    if target is not None and crs is not None:
        b = b.to_crs(target)
        r = r.to_crs(target)
    return b, r


def empty_like(crs: Optional[Any]) -> gpd.GeoDataFrame:
    return gpd.GeoDataFrame({"id": np.zeros(0, dtype=np.int64)}, geometry=[], crs=crs)
