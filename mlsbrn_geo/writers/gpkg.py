"""GeoPackage output: layers ``buildings`` and ``roofs`` plus the run record table ``mlsbrn_run``.

The run record is an attribute table (``gpkg_contents.data_type = 'attributes'``) of key / JSON-value
rows, which ``ogrinfo`` lists and any SQLite client reads. Writes are atomic.
"""

from __future__ import annotations

import errno
import json
import os
import sqlite3
from typing import Any, Dict, Optional, Union

import geopandas as gpd

from ..errors import OutputError
from ..io_atomic import atomic_path

PathLike = Union[str, "os.PathLike[str]"]
RUN_TABLE = "mlsbrn_run"


def _engine() -> str:
    """The vector I/O engine geopandas will use: pyogrio where importable, else fiona (geopandas 0.12)."""
    try:
        import pyogrio  # noqa: F401
    except ImportError:
        return "fiona"
    return "pyogrio"


def _write_layer(gdf: gpd.GeoDataFrame, path: str, layer: str, append: bool) -> None:
    """Write one layer; with ``append`` a further layer goes into the existing GeoPackage.

    pyogrio adds a layer with ``mode="a"``. fiona 1.9 (QGIS's Debian Python) fails on ``mode="a"`` for a
    layer that does not exist yet ("NULL pointer error") and instead adds a layer with the default ``"w"``.
    """
    engine = _engine()
    kwargs: Dict[str, Any] = {"layer": layer, "driver": "GPKG", "engine": engine}
    if append and engine == "pyogrio":
        kwargs["mode"] = "a"
    if len(gdf) == 0:
        kwargs["geometry_type"] = "Polygon"  # an empty layer still gets its type (pyogrio / fiona alike)
    try:
        gdf.to_file(path, **kwargs)
    except TypeError:
        kwargs.pop("geometry_type", None)
        gdf.to_file(path, **kwargs)


def _no_space(exc: BaseException) -> bool:
    return (isinstance(exc, OSError) and exc.errno == errno.ENOSPC) or "no space left" in str(exc).lower()


def write_gpkg(
    buildings: gpd.GeoDataFrame,
    roofs: gpd.GeoDataFrame,
    path: PathLike,
    run: Optional[Dict[str, Any]] = None,
    overwrite: bool = False,
) -> None:
    """Write ``buildings`` and ``roofs`` layers and the run record to ``path`` atomically."""
    try:
        with atomic_path(path, overwrite) as tmp:
            _write_layer(buildings, str(tmp), "buildings", append=False)
            _write_layer(roofs, str(tmp), "roofs", append=True)
            if run is not None:
                _write_run(str(tmp), run)
    except OutputError:
        raise
    except Exception as exc:
        if _no_space(exc):
            raise OutputError(
                f"disk full while writing {path}; free space or choose another location"
            ) from None
        raise OutputError(f"could not write {path}: {str(exc).splitlines()[0]}") from None


def _write_run(path: str, run: Dict[str, Any]) -> None:
    con = sqlite3.connect(path)
    try:
        con.execute(
            f"CREATE TABLE {RUN_TABLE} (fid INTEGER PRIMARY KEY AUTOINCREMENT, key TEXT NOT NULL, value TEXT)"
        )
        con.executemany(
            f"INSERT INTO {RUN_TABLE} (key, value) VALUES (?, ?)",
            [(str(k), json.dumps(v, default=_json_default)) for k, v in run.items()],
        )
        con.execute(
            "INSERT INTO gpkg_contents (table_name, data_type, identifier, description) VALUES (?, ?, ?, ?)",
            (RUN_TABLE, "attributes", RUN_TABLE, "mlsbrn run record: key, JSON value"),
        )
        con.commit()
    finally:
        con.close()


def _json_default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def read_run_record(path: PathLike) -> Dict[str, Any]:
    """The run record of a GeoPackage written by :func:`write_gpkg` (empty dict when absent)."""
    con = sqlite3.connect(f"file:{os.fspath(path)}?mode=ro", uri=True)
    try:
        try:
            rows = con.execute(f"SELECT key, value FROM {RUN_TABLE} ORDER BY fid").fetchall()
        except sqlite3.OperationalError:
            return {}
    finally:
        con.close()
    return {k: json.loads(v) for k, v in rows}
