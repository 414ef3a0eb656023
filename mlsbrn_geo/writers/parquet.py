"""GeoParquet output: the ``buildings`` layer (footprints with ``height_m`` and the other attributes, CRS
in the file's ``geo`` metadata), the format of Overture and the global building datasets. Needs pyarrow
(extra ``[parquet]``). Writes are atomic.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Union

import geopandas as gpd

from ..errors import OutputError
from ..io_atomic import atomic_path

PathLike = Union[str, "os.PathLike[str]"]
#: File endings written as GeoParquet by ``mlsbrn reconstruct -o``.
PARQUET_SUFFIXES = (".parquet", ".geoparquet")


def is_parquet(path: PathLike) -> bool:
    """Whether ``path`` names a GeoParquet file (by its ending)."""
    return Path(path).suffix.lower() in PARQUET_SUFFIXES


def require_pyarrow(path: PathLike) -> None:
    """:class:`OutputError` naming the install command when pyarrow is missing (before any work)."""
    try:
        import pyarrow  # noqa: F401
        import pyarrow.parquet  # noqa: F401
    except ImportError:
        from ..deps import python_executable

        raise OutputError(
            f"{path}: GeoParquet output needs pyarrow, which this Python lacks; install it with "
            f"`{python_executable()} -m pip install pyarrow` (pip install pyarrow), or write a .gpkg"
        ) from None


def write_parquet(buildings: gpd.GeoDataFrame, path: PathLike, overwrite: bool = False) -> Path:
    """Write ``buildings`` as GeoParquet to ``path`` atomically (nothing is left there on failure)."""
    require_pyarrow(path)
    try:
        with atomic_path(path, overwrite) as tmp:
            buildings.to_parquet(tmp, index=False)
    except OutputError:
        raise
    except Exception as exc:
        raise OutputError(f"could not write {path}: {str(exc).splitlines()[0]}") from None
    return Path(path)
