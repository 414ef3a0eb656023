"""Backbone + FPN factory: torchvision ``BackboneWithFPN`` on a ResNet or a tiny net (from scratch), or
the ImageNet-pretrained EfficientNet-Lite0 trunk of :mod:`.efficientnet_lite` (``pretrained: true``).

Normalisation: there are no pretrained weights here, so ``FrozenBatchNorm2d`` (torchvision's default,
meant to freeze ImageNet statistics) would be an identity with random affine parameters, and
``BatchNorm2d`` with 1-4 images per step has noisy statistics and a train/eval gap. GroupNorm (32
groups, or fewer for narrow layers) is batch-size independent, trains from scratch and exports to ONNX;
it is the default (``norm: gn``). ``bn``/``frozen_bn``/``none`` remain selectable.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Callable, Optional, Sequence

from torch import nn
from torchvision.models import resnet
from torchvision.models.detection.backbone_utils import BackboneWithFPN
from torchvision.ops import misc as misc_nn_ops
from torchvision.ops.feature_pyramid_network import LastLevelMaxPool


def group_norm(channels: int, max_groups: int = 32) -> nn.GroupNorm:
    """GroupNorm with the largest group count <= ``max_groups`` that divides ``channels``."""
    g = min(max_groups, channels)
    while channels % g:
        g -= 1
    return nn.GroupNorm(g, channels)


def norm_layer_factory(norm: str) -> Optional[Callable[[int], nn.Module]]:
    if norm == "gn":
        return group_norm
    if norm == "bn":
        return nn.BatchNorm2d
    if norm == "frozen_bn":
        return misc_nn_ops.FrozenBatchNorm2d
    if norm == "none":
        return lambda c: nn.Identity()
    raise ValueError(f"unknown norm '{norm}'")


def _conv_block(cin: int, cout: int, stride: int, norm: Callable[[int], nn.Module]) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride, 1, bias=False),
        norm(cout),
        nn.ReLU(inplace=True),
        nn.Conv2d(cout, cout, 3, 1, 1, bias=False),
        norm(cout),
        nn.ReLU(inplace=True),
    )


def tiny_backbone(widths: Sequence[int], norm: Callable[[int], nn.Module]) -> nn.Module:
    """A plain 4-stage conv net (strides 4, 8, 16, 32) for tests and very fast CPU runs."""
    w1, w2, w3, w4 = widths
    stem = nn.Sequential(nn.Conv2d(3, w1, 3, 2, 1, bias=False), norm(w1), nn.ReLU(inplace=True))
    return nn.Sequential(
        OrderedDict(
            [
                ("stem", stem),
                ("layer1", _conv_block(w1, w1, 2, norm)),
                ("layer2", _conv_block(w1, w2, 2, norm)),
                ("layer3", _conv_block(w2, w3, 2, norm)),
                ("layer4", _conv_block(w3, w4, 2, norm)),
            ]
        )
    )


def build_backbone(
    name: str,
    fpn_channels: int,
    norm: str = "gn",
    tiny_widths: Sequence[int] = (16, 32, 64, 128),
    pretrained: bool = False,
    frozen_blocks: int = 0,
) -> nn.Module:
    """A trunk + FPN with 5 levels ('0'..'3' strides 4..32, 'pool' 64). ResNet-18/34/50 and ``tiny`` are
    initialised at random; ``efficientnet_lite0`` loads the packaged ImageNet weights when ``pretrained``
    (its ``norm`` must then be ``frozen_bn``) and freezes its stem and first ``frozen_blocks`` blocks."""
    if name == "efficientnet_lite0":
        from .efficientnet_lite import build_lite0_fpn, frozen_bn

        lite_norm = frozen_bn if norm == "frozen_bn" else norm_layer_factory(norm)
        return build_lite0_fpn(fpn_channels, pretrained, frozen_blocks, lite_norm)
    norm_fn = norm_layer_factory(norm)
    return_layers = {"layer1": "0", "layer2": "1", "layer3": "2", "layer4": "3"}
    if name == "tiny":
        body = tiny_backbone(tiny_widths, norm_fn)
        in_channels = list(tiny_widths)
    elif name in ("resnet18", "resnet34", "resnet50"):
        body = getattr(resnet, name)(weights=None, norm_layer=norm_fn)
        body.fc = nn.Identity()
        expansion = 4 if name == "resnet50" else 1
        in_channels = [64 * expansion, 128 * expansion, 256 * expansion, 512 * expansion]
    else:
        raise ValueError(f"unknown backbone '{name}'")
    return BackboneWithFPN(
        body,
        return_layers=return_layers,
        in_channels_list=in_channels,
        out_channels=fpn_channels,
        extra_blocks=LastLevelMaxPool(),
        norm_layer=None,
    )


__all__ = ["build_backbone", "group_norm", "norm_layer_factory"]
