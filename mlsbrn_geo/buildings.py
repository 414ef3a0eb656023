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

from . import geometry
from .geometry import ViewGeometry
from .regularise import regularise
from .vectorize import pixel_to_map, reproject


@dataclass
class BuildingOptions:
    regularise: str = "right_angles"
    tolerance_m: float = 1.0
    min_area_m2: float = 10.0
    use_predicted_height: bool = True


def assemble(
    merged: Dict[str, Any],
    source: Any,
    view: ViewGeometry,
    model_gsd_m: float,
    options: BuildingOptions,
    out_crs: Any = None,
) -> tuple[gpd.GeoDataFrame, gpd.GeoDataFrame]:
    """Footprints / roofs from source pixels to the output CRS with attributes; returns (buildings, roofs)."""
    feet = np.asarray(merged["footprints"], dtype=object)
    roofs = np.asarray(merged["roofs"], dtype=object)
    n = len(feet)
    pixel_mode = source.crs is None
    if pixel_mode:
        # No georeference: work in source pixels, metres assumed = model GSD per pixel.
        unit = float(model_gsd_m)
        work_f, work_r = feet, roofs
        tol, min_area = options.tolerance_m / unit, options.min_area_m2 / unit**2
    else:
        unit = 1.0
        work_f = pixel_to_map(feet, source.transform) if n else feet
        work_r = pixel_to_map(roofs, source.transform) if n else roofs
        if n and source.work_crs != source.crs:
            work_f = reproject(work_f, source.crs, source.work_crs)
            work_r = reproject(work_r, source.crs, source.work_crs)
        tol, min_area = options.tolerance_m, options.min_area_m2
    reg = regularise(work_f, options.regularise, tol, min_area)
    keep = reg.keep
    work_f = reg.geometries
    offsets_src = np.asarray(merged["offsets_src"], dtype=np.float64).reshape(-1, 2)
    offsets_m = geometry.pixel_vector_to_map(offsets_src, source.metric_transform) if n else np.zeros((0, 2))
    if pixel_mode:
        offsets_m = offsets_src * unit * np.array([1.0, -1.0])
    h_pred = np.asarray(merged["heights"], dtype=np.float64)
    h_geom = geometry.height_from_offset(offsets_m, 1.0, view.off_nadir_deg) if n else np.zeros(0)
    height = h_pred if options.use_predicted_height else h_geom
    area = shapely.area(work_f) * unit**2 if n else np.zeros(0)
    roof_area = shapely.area(work_r) * unit**2 if n else np.zeros(0)
    attrs = {
        "height_m": height,
        "height_pred_m": h_pred if options.use_predicted_height else np.full(n, np.nan),
        "height_geom_m": h_geom,
        "score": np.asarray(merged["scores"], dtype=np.float64),
        "offset_dx_px": offsets_src[:, 0],
        "offset_dy_px": offsets_src[:, 1],
        "offset_dx_m": offsets_m[:, 0],
        "offset_dy_m": offsets_m[:, 1],
        "area_m2": area,
        "roof_area_m2": roof_area,
        "reg_status": np.asarray(reg.status, dtype=object),
        "tile": np.asarray(merged["tile"], dtype=np.int64),
    }
    idx = np.flatnonzero(keep)
    # Stable ids: sort by footprint centroid, top-left first (row then column in source pixels).
    if idx.size:
        c = shapely.centroid(feet[idx])
        order = np.lexsort((shapely.get_x(c), shapely.get_y(c)))
        idx = idx[order]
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
