"""The dense offset field as its own part of the network: when it runs, what it computes, its loss.

The field (:class:`~mlsbrn_train.model.heads.OffsetFieldHead` on FPN level "0", optionally on its own
backbone + FPN) gives per stride-4 cell the roof-to-footprint offset of the building whose roof covers it
and a roof logit. :class:`OffsetField` wires it: inputs (the FPN levels of ``model.offset_field_levels``,
from the shared trunk or its own encoder), the field-derived image angle (inference with
``offset_field_angle``, and the X^H pseudo boxes in training) and the unweighted training loss on X^OH
images (:func:`~mlsbrn_train.model.heads.offset_field_loss`).

The part holds no weights of its own: its head and encoder are registered on
:class:`~mlsbrn_train.model.mlsbrn.MLSBRN` as ``offset_field_head`` and ``offset_field_encoder``, the
names their weights have in checkpoints and exported ONNX files, which must keep loading.
"""

from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple

import torch
from torch import Tensor, nn
from torchvision.models.detection.image_list import ImageList

from .. import levels as lv
from ..config import ModelConfig
from . import heads as H
from .backbone import build_backbone


def build_field_modules(
    cfg: ModelConfig, fpn_channels: int, trunk: Tuple
) -> Tuple[Optional[nn.Module], Optional[nn.Module]]:
    """The field head and its own encoder (None when ``cfg`` has no field / no own encoder)."""
    if not cfg.offset_field:
        return None, None
    head = H.OffsetFieldHead(
        fpn_channels * len(cfg.offset_field_levels), cfg.offset_field_channels, cfg.offset_field_dilations
    )
    encoder = build_backbone(*trunk) if cfg.offset_field_encoder else None
    return head, encoder


class OffsetField:
    """The field part over ``head`` (and ``encoder``, None: the shared trunk's features are used)."""

    def __init__(self, cfg: ModelConfig, head: nn.Module, encoder: Optional[nn.Module]) -> None:
        self.cfg, self.head, self.encoder = cfg, head, encoder

    def needed(
        self, training: bool, targets: Optional[List[Dict[str, Tensor]]], loss_terms: Sequence[str]
    ) -> bool:
        """Whether a forward pass needs the field: always in inference; in training for its own loss or for
        the pseudo boxes of X^H images (they lean along the field's image angle). A detector stage with
        other ``loss_terms`` on X^OH / X^N images skips it (and its encoder)."""
        if not training or not loss_terms or "offset_field" in loss_terms:
            return True
        h = lv.LEVEL_INDEX["H"]
        return self.cfg.offset_field_angle and any(int(t["level"]) == h for t in targets or ())

    def __call__(self, image_list: ImageList, features: Dict[str, Tensor]) -> Tensor:
        """The field ``[B, 3, H/4, W/4]`` of normalised, padded images (shared ``features`` unless it has its
        own encoder)."""
        if self.encoder is not None:
            features = self.encoder(image_list.tensors)
        return self.head(H.fuse_levels(features, self.cfg.offset_field_levels))

    @staticmethod
    def image_sincos(field: Tensor) -> Tensor:
        """Unit (sin, cos) ``[B, 2]`` of the image offset angle: the field's roof-weighted mean offset."""
        return H.offset_to_sincos(H.field_image_offset(field))

    @staticmethod
    def loss(field: Tensor, targets: List[Dict[str, Tensor]], gate: Tensor) -> Tensor:
        """Unweighted field loss: smooth-L1 on roof cells + roof BCE, mean over the images ``gate`` allows
        (``[B]``, X^OH)."""
        hw = (int(field.shape[-2]), int(field.shape[-1]))
        pairs = [H.field_targets(t["roof_masks"], t["offsets"], hw) for t in targets]
        ft = torch.stack([a for a, _ in pairs])
        cells = torch.stack([b for _, b in pairs])
        return H.offset_field_loss(field, ft, cells, gate)


__all__ = ["OffsetField", "build_field_modules"]
