"""mlsbrn-geo: monocular 3D building reconstruction from off-nadir remote sensing images.

The geospatial core. It never imports torch or the training subpackage (``mlsbrn_train``); the ONNX
model file with its embedded metadata (:mod:`mlsbrn_geo.contract`) is the contract between the two.

    import mlsbrn_geo
    res = mlsbrn_geo.reconstruct("scene.tif")        # embedded default model
    res.to_gpkg("buildings.gpkg"); res.to_cityjson("buildings.city.json")

``reconstruct``, ``ReconstructionResult``, ``default_model_path`` and ``reconstruct_many`` (many scenes
on Dask, :mod:`mlsbrn_geo.distributed`) are loaded on first use, so that ``import mlsbrn_geo`` stays light.
"""

from typing import Any

__version__ = "0.1.0"

_API = ("reconstruct", "ReconstructionResult", "default_model_path")
__all__ = ["__version__", *_API, "reconstruct_many"]


def __getattr__(name: str) -> Any:
    if name in _API:
        from . import api

        return getattr(api, name)
    if name == "reconstruct_many":
        from .distributed import reconstruct_many

        return reconstruct_many
    raise AttributeError(f"module 'mlsbrn_geo' has no attribute {name!r}")
