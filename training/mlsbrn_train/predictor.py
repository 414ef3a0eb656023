"""A torch model behind the core's predictor interface (:class:`mlsbrn_geo.model.Predictor`).

:class:`TorchPredictor` has the ``metadata`` an export of the same model would embed
(:func:`mlsbrn_train.export.metadata_for`) and ``predict(image, job) -> TileDetections``, so
``mlsbrn_geo.api.reconstruct(image, model=TorchPredictor(...))`` runs a checkpoint through exactly the
post-processing users get (tiling, vectorising, regularising, merging, heights, angles).
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any, Mapping, Optional, Union

import numpy as np
import torch

from mlsbrn_geo.contract import ModelMetadata
from mlsbrn_geo.model import TileDetections, detections_from_outputs

from .checkpoints import load_model
from .config import InferenceValue, TrainConfig
from .export import metadata_for, scale_limits_to_tile
from .model import MLSBRN

PathLike = Union[str, Path]


class TorchPredictor:
    """``model`` (trained with ``cfg``) run on one tile at a time, as its ONNX export would be.

    Args:
        model: the network (put in eval mode; a copy is used when ``tile_size`` exceeds the training tile).
        cfg: its training config.
        step: its training step (in the metadata's version, as an export writes it).
        device: torch device the tiles run on.
        tile_size: tile side, px (default: the training tile); a larger tile gets the per-tile limits an
            export at that tile would have (:func:`~mlsbrn_train.export.scale_limits_to_tile`).
        path: the checkpoint file, if any (named in run records and errors).
        **export_options: ``max_building_px``, ``footprint_source``, ``tta``, ``score_threshold`` as
            :func:`~mlsbrn_train.export.metadata_for` (the export defaults otherwise).
    """

    def __init__(
        self,
        model: MLSBRN,
        cfg: TrainConfig,
        step: int = 0,
        device: str = "cpu",
        tile_size: Optional[int] = None,
        path: Optional[PathLike] = None,
        **export_options: Any,
    ) -> None:
        tile = int(tile_size or cfg.data.tile_size)
        if tile > cfg.data.tile_size:  # on a copy: the caller's model keeps its limits
            model = copy.deepcopy(model)
            scale_limits_to_tile(model, (tile / cfg.data.tile_size) ** 2)
        self.model = model.eval().to(device)
        self.device = device
        self.config = cfg
        self.path = Path(path) if path is not None else None
        meta = metadata_for(self.model, cfg, step=step, tile_size=tile, **export_options)
        # validated as a loaded ONNX file's metadata is
        self.metadata = ModelMetadata.from_props(meta.to_props(), source=str(self.path or cfg.name))

    @classmethod
    def from_checkpoint(
        cls,
        path: PathLike,
        device: str = "cpu",
        tile_size: Optional[int] = None,
        inference: Optional[Mapping[str, InferenceValue]] = None,
        **export_options: Any,
    ) -> TorchPredictor:
        """The predictor of checkpoint ``path`` (``inference`` overrides its inference-only keys)."""
        loaded = load_model(path, device, inference)
        return cls(loaded.model, loaded.config, loaded.step, device, tile_size, path, **export_options)

    def predict(self, image: np.ndarray, job: Any = None) -> TileDetections:
        """``image``: float32 ``[3, H, W]`` RGB 0..255, H = W = ``metadata.tile_size``."""
        x = torch.from_numpy(np.ascontiguousarray(image, dtype=np.float32))[None].to(self.device)
        with torch.no_grad():
            r = self.model(x)[0]
        out = {k: v.detach().cpu().numpy() for k, v in r.items()}
        label = self.path.name if self.path is not None else self.metadata.model_name
        return detections_from_outputs(out, int(self.metadata.mask_size), label, getattr(job, "index", None))


__all__ = ["TorchPredictor"]
