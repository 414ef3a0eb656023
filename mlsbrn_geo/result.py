"""The result of a reconstruction: buildings and roofs with their view and run record, and its writers.

:class:`ReconstructionResult` is what :func:`mlsbrn_geo.api.reconstruct` returns; its ``to_*`` methods
write GeoPackage, CityJSON and OBJ through :mod:`mlsbrn_geo.writers` (temporary file, renamed on success).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Optional, Union

import geopandas as gpd
import numpy as np

from .view import ViewGeometry

PathLike = Union[str, "os.PathLike[str]"]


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

    def to_parquet(self, path: PathLike, overwrite: bool = False) -> Path:
        """GeoParquet of the ``buildings`` layer (CRS in the file, ``height_m`` and every attribute);
        needs pyarrow (``pip install pyarrow``)."""
        from .writers.parquet import write_parquet

        t0 = time.perf_counter()
        write_parquet(self.buildings, path, overwrite=overwrite)
        self.run.setdefault("timings", {})["write_parquet"] = time.perf_counter() - t0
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
