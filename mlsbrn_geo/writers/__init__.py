"""Writers: GeoPackage (:mod:`.gpkg`), CityJSON 2.0 LoD1.2 (:mod:`.cityjson`), Wavefront OBJ (:mod:`.obj`)."""

from .cityjson import build_cityjson, validate_cityjson, write_cityjson
from .gpkg import read_run_record, write_gpkg
from .obj import write_obj

__all__ = [
    "build_cityjson",
    "validate_cityjson",
    "write_cityjson",
    "write_gpkg",
    "read_run_record",
    "write_obj",
]
