"""Per-building and per-image heads of MLS-BRN, each with its loss beside it.

Conventions: image x right, y down; ``offset = roof - footprint`` (dx, dy) px. RoI heads work in the frame
of the RoI box (the building box, or a proposal for it). Every loss takes per-sample weights ``w`` (0 or 1,
from the supervision level of the sample's image, see :mod:`mlsbrn_train.levels`) and is normalised by
the number of active samples, so a term gated off for every sample is exactly zero with no gradient path.
"""

from __future__ import annotations

from typing import Callable, Dict, List, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torchvision.models.detection.mask_rcnn import MaskRCNNHeads, MaskRCNNPredictor
from torchvision.ops import roi_align

from .backbone import group_norm

OFFSET_SCALE = 0.5  # encoding (dx / w, dy / h) / 0.5


def _small_init(layer: nn.Linear, std: float = 0.001) -> nn.Linear:
    """Regression outputs start near zero (as Fast R-CNN's box predictor): the large loss weights
    (16, 32) then do not blast the head's hidden units dead in the first steps."""
    nn.init.normal_(layer.weight, std=std)
    nn.init.zeros_(layer.bias)
    return layer


HEIGHT_SCALE = 0.5  # encoding h / sqrt(w^2 + h^2) / 0.5


def fc_stack(in_features: int, fc: int, *tail: nn.Module) -> nn.Sequential:
    """Flatten, then two fully connected layers of width ``fc`` with ReLU (the RoI heads' shared FCs)."""
    return nn.Sequential(
        nn.Flatten(),
        nn.Linear(in_features, fc),
        nn.ReLU(inplace=True),
        nn.Linear(fc, fc),
        nn.ReLU(inplace=True),
        *tail,
    )


def _weighted_mean(per_sample: Tensor, w: Tensor) -> Tensor:
    """``sum(w * x) / max(sum(w), 1)``; zero (graph kept) when no sample is active."""
    if per_sample.numel() == 0:
        return per_sample.sum() * 0.0
    return (per_sample * w).sum() / w.sum().clamp(min=1.0)


def he_init(module: nn.Module) -> nn.Module:
    """He (fan-out) init of every conv in ``module``, zero biases: keeps the signal through a stack of
    ReLU convs without normalisation. Returns ``module``."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            if m.bias is not None:
                nn.init.zeros_(m.bias)
    return module


def conv_stack(
    cin: int, cout: int, n: int, norm: bool, strides: Optional[Sequence[int]] = None
) -> nn.Sequential:
    """``n`` 3x3 conv + (GroupNorm) + ReLU layers."""
    layers: List[nn.Module] = []
    for i in range(n):
        s = strides[i] if strides is not None else 1
        layers.append(nn.Conv2d(cin if i == 0 else cout, cout, 3, s, 1, bias=not norm))
        if norm:
            layers.append(group_norm(cout))
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


# --------------------------------------------------------------------------------------------------
# Roof mask head (Mask R-CNN mask head on the building box)
# --------------------------------------------------------------------------------------------------


class RoofMaskHead(nn.Module):
    """RoIAlign 14x14 features -> convs -> 2x deconv -> 28x28 roof logits ``[N, 1, 28, 28]``."""

    def __init__(self, in_channels: int, convs: int, channels: int, norm: bool) -> None:
        super().__init__()
        norm_layer: Optional[Callable[[int], nn.Module]] = group_norm if norm else None
        self.body = MaskRCNNHeads(in_channels, [channels] * convs, 1, norm_layer=norm_layer)
        self.predictor = MaskRCNNPredictor(channels, channels, 1)

    def forward(self, x: Tensor) -> Tensor:
        return self.predictor(self.body(x))


def mask_loss(logits: Tensor, target: Tensor, w: Tensor) -> Tensor:
    """Per-pixel BCE averaged per sample, then the weighted mean over samples."""
    per = F.binary_cross_entropy_with_logits(logits[:, 0], target, reduction="none").flatten(1).mean(1)
    return _weighted_mean(per, w)


# --------------------------------------------------------------------------------------------------
# Offset head with feature-rotated branches (LOFT-FOA)
# --------------------------------------------------------------------------------------------------


def rotate_vectors(v: Tensor, k: int) -> Tensor:
    """Rotate (x, y) vectors like ``torch.rot90(feature, k, dims=(2, 3))`` rotates the feature map.

    ``rot90`` with k=1 maps pixel (x, y) of a W-wide map to (y, W - x), so a vector (a, b) becomes
    (b, -a). Also right for box-normalised (dx/w, dy/h) vectors, since w and h swap with the map.
    """
    k = k % 4
    a, b = v[..., 0], v[..., 1]
    if k == 0:
        return v
    if k == 1:
        return torch.stack([b, -a], -1)
    if k == 2:
        return torch.stack([-a, -b], -1)
    return torch.stack([-b, a], -1)


def rot90_feature(x: Tensor, k: int) -> Tensor:
    """``torch.rot90(x, k, dims=(2, 3))`` from flips and transposes (``aten::rot90`` has no ONNX symbolic)."""
    k = k % 4
    if k == 0:
        return x
    if k == 1:
        return x.flip(3).transpose(2, 3)
    if k == 2:
        return x.flip(2).flip(3)
    return x.transpose(2, 3).flip(3)


class OffsetHead(nn.Module):
    """RoI 7x7 feature rotated by 0/90/180/270 deg; one conv branch each; shared FCs; 2 values per branch.

    ``forward`` returns the per-branch predictions ``[N, 4, 2]`` in each branch's rotated frame (encoded
    units). :meth:`fuse` maps them back and fuses per axis: the largest magnitude over branches with the
    sign of the 0 deg branch (reference inference rule).
    """

    def __init__(
        self, in_channels: int, convs: int, channels: int, fc: int, norm: bool, roi_size: int = 7
    ) -> None:
        super().__init__()
        self.branches = nn.ModuleList([conv_stack(in_channels, channels, convs, norm) for _ in range(4)])
        out_ch = channels if convs > 0 else in_channels
        self.fc = fc_stack(out_ch * roi_size * roi_size, fc)
        self.out = _small_init(nn.Linear(fc, 2))

    def forward(self, x: Tensor) -> Tensor:
        preds = []
        for k, branch in enumerate(self.branches):
            xr = rot90_feature(x, k)
            preds.append(self.out(self.fc(branch(xr))))
        return torch.stack(preds, 1)

    @staticmethod
    def fuse(branch_preds: Tensor) -> Tensor:
        """``[N, 4, 2]`` rotated-frame predictions -> fused ``[N, 2]`` in the image frame (encoded)."""
        back = torch.stack([rotate_vectors(branch_preds[:, k], -k) for k in range(4)], 1)
        mag = back.abs().max(dim=1).values
        sign = torch.where(back[:, 0] >= 0, torch.ones_like(mag), -torch.ones_like(mag))
        return mag * sign


def encode_offsets(offsets_px: Tensor, boxes: Tensor) -> Tensor:
    wh = (boxes[:, 2:] - boxes[:, :2]).clamp(min=1.0)
    return offsets_px / wh / OFFSET_SCALE


def decode_offsets(encoded: Tensor, boxes: Tensor) -> Tensor:
    wh = (boxes[:, 2:] - boxes[:, :2]).clamp(min=1.0)
    return encoded * OFFSET_SCALE * wh


def offset_loss(branch_preds: Tensor, target_encoded: Tensor, w: Tensor) -> Tensor:
    """Smooth-L1 of every branch against the target rotated into its frame, mean over branches/axes."""
    targets = torch.stack([rotate_vectors(target_encoded, k) for k in range(4)], 1)
    per = F.smooth_l1_loss(branch_preds, targets, reduction="none", beta=1.0 / 9).mean((1, 2))
    return _weighted_mean(per, w)


# --------------------------------------------------------------------------------------------------
# ROFE footprint head
# --------------------------------------------------------------------------------------------------


def warp_roof_to_footprint(roof_prob: Tensor, offset_encoded: Tensor) -> Tensor:
    """Roof probabilities ``[N, 1, M, M]`` (box frame) moved back by the offset: ``out(p) = roof(p + v)``.

    ``offset_encoded`` is ``(dx / w, dy / h) / 0.5``, which is exactly the offset in the normalised
    ``[-1, 1]`` coordinates of the box that ``grid_sample`` uses, so no box size is needed. Bilinear,
    zero outside the box; differentiable in both inputs (:class:`RofeHead` passes detached ones).
    """
    n, _, m, m2 = roof_prob.shape
    ys = (torch.arange(m, dtype=roof_prob.dtype, device=roof_prob.device) * 2 + 1) / m - 1
    xs = (torch.arange(m2, dtype=roof_prob.dtype, device=roof_prob.device) * 2 + 1) / m2 - 1
    gx = (xs[None, None, :] + offset_encoded[:, 0, None, None]).expand(n, m, m2)
    gy = (ys[None, :, None] + offset_encoded[:, 1, None, None]).expand(n, m, m2)
    grid = torch.stack([gx, gy], -1)
    return F.grid_sample(roof_prob, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


class RofeHead(nn.Module):
    """Footprint logits ``[N, 1, M, M]`` from (offset dx, dy broadcast, roof logits): 3 input channels.

    ``warp=True`` adds a 4th channel, the roof probability moved back by the offset
    (:func:`warp_roof_to_footprint`): a few 3x3 convs see only a few cells around each cell, too little to
    move a roof by the tens of cells a tall building's offset spans in the 28 x 28 box frame; the warp does
    the move exactly and the convs only correct it. The warped channel is computed from detached inputs:
    through it, the footprint loss of X^H / X^N images (which have no roof loss) could pull the roof masks
    onto the footprints; the per-building offsets got worse in our first run with it. The other channels
    are not detached: the ROFE loss still trains the roof mask and offset heads through them (the ROFE idea).
    """

    def __init__(self, convs: int, channels: int, norm: bool, warp: bool = False) -> None:
        super().__init__()
        self.warp = bool(warp)
        cin = 4 if self.warp else 3
        self.body = conv_stack(cin, channels, convs, norm)
        cmix = channels if convs > 0 else cin
        self.mix = nn.Sequential(nn.Conv2d(cmix, channels, 1), nn.ReLU(inplace=True))
        self.out = nn.Conv2d(channels, 1, 1)

    def forward(self, offset_encoded: Tensor, roof_logits: Tensor) -> Tensor:
        n, _, m, m2 = roof_logits.shape
        off = offset_encoded[:, :, None, None].expand(n, 2, m, m2)
        parts = [off, roof_logits]
        if self.warp:  # a geometric hint: detached, so that it cannot pull the roof onto the footprint
            parts.append(warp_roof_to_footprint(torch.sigmoid(roof_logits.detach()), offset_encoded.detach()))
        return self.out(self.mix(self.body(torch.cat(parts, 1))))


# --------------------------------------------------------------------------------------------------
# Height head
# --------------------------------------------------------------------------------------------------


class HeightHead(nn.Module):
    """RoI 7x7 -> convs -> 2 FC -> 1 value: ``h / sqrt(w^2 + h^2) / 0.5`` of the RoI box."""

    def __init__(
        self, in_channels: int, convs: int, channels: int, fc: int, norm: bool, roi_size: int = 7
    ) -> None:
        super().__init__()
        self.body = conv_stack(in_channels, channels, convs, norm)
        out_ch = channels if convs > 0 else in_channels
        self.fc = fc_stack(out_ch * roi_size * roi_size, fc, _small_init(nn.Linear(fc, 1)))

    def forward(self, x: Tensor) -> Tensor:
        return self.fc(self.body(x))[:, 0]


def _diag(boxes: Tensor) -> Tensor:
    wh = (boxes[:, 2:] - boxes[:, :2]).clamp(min=1.0)
    return torch.sqrt((wh**2).sum(1))


def encode_heights(height_m: Tensor, boxes: Tensor, gsd_m: Tensor) -> Tensor:
    """Height in metres -> box-normalised target. Heights are converted to pixels with the image GSD
    (``gsd_m`` per sample) so the target is scale free; :func:`decode_heights` inverts it."""
    return height_m / gsd_m / _diag(boxes) / HEIGHT_SCALE


def decode_heights(encoded: Tensor, boxes: Tensor, gsd_m: Tensor) -> Tensor:
    return encoded * HEIGHT_SCALE * _diag(boxes) * gsd_m


def height_loss(pred: Tensor, target: Tensor, w: Tensor) -> Tensor:
    return _weighted_mean(F.smooth_l1_loss(pred, target, reduction="none", beta=1.0 / 9), w)


# --------------------------------------------------------------------------------------------------
# PBC image heads (stride-4 FPN level, any tile size: global pooling)
# --------------------------------------------------------------------------------------------------


class _ImageHead(nn.Module):
    """Strided convs -> global average pool -> FCs. ``leaky``: LeakyReLU(0.1) between the FCs; with ReLU
    the 16-unit layer of the angle head went all dead within 750 steps in our runs (one angle for every
    image), and a dead layer never recovers."""

    def __init__(
        self,
        cin: int,
        channels: int,
        convs: int,
        n_strided: int,
        fcs: Sequence[int],
        norm: bool,
        leaky: bool = False,
    ):
        super().__init__()
        strides = [2 if i < n_strided else 1 for i in range(convs)]
        self.body = conv_stack(cin, channels, convs, norm, strides)
        if not norm:
            he_init(self.body)
        layers: List[nn.Module] = []
        prev = channels if convs > 0 else cin
        for f in fcs[:-1]:
            act: nn.Module = nn.LeakyReLU(0.1, inplace=True) if leaky else nn.ReLU(inplace=True)
            layers += [nn.Linear(prev, f), act]
            prev = f
        layers.append(_small_init(nn.Linear(prev, fcs[-1]), std=0.01))
        self.fc = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc(F.adaptive_avg_pool2d(self.body(x), 1).flatten(1))


class OffsetAngleHead(_ImageHead):
    """Convs (stride 2) -> global pool -> FC 64 -> FC 16 -> FC 2: (sin, cos) of the offset angle.

    No tanh on the output (the paper has one): in our runs the pre-activations grew to 20-40 within the
    warm-up, the tanh saturated and its zero gradient froze the head on one angle for every image. The L1
    loss has a constant gradient and its norm term keeps the vector near unit length; the angle is
    ``atan2(sin, cos)`` and does not depend on the length, and :meth:`unit` gives the unit vector the
    exported model outputs.
    """

    def __init__(
        self,
        cin: int,
        channels: int,
        convs: int = 4,
        norm: bool = True,
        tanh: bool = False,
        leaky: bool = False,
    ) -> None:
        super().__init__(cin, channels, convs, convs, (64, 16, 2), norm, leaky)
        self.tanh = bool(tanh)  # the paper's (and the first default model's) output

    def forward(self, x: Tensor) -> Tensor:
        out = super().forward(x)
        return torch.tanh(out) if self.tanh else out

    @staticmethod
    def unit(sincos: Tensor) -> Tensor:
        return sincos / sincos.norm(dim=-1, keepdim=True).clamp(min=1e-6)


class OffNadirHead(_ImageHead):
    """Strided convs -> global pool -> FCs -> tan(off-nadir) ``[B]``."""

    def __init__(
        self, cin: int, channels: int, convs: int = 8, norm: bool = True, leaky: bool = False
    ) -> None:
        super().__init__(cin, channels, convs, min(convs, 4), (64, 16, 1), norm, leaky)

    def forward(self, x: Tensor) -> Tensor:
        return super().forward(x)[:, 0]


def offset_angle_loss(pred_sincos: Tensor, target_sincos: Tensor, w: Tensor, norm_weight: float) -> Tensor:
    """``|v_pred - v_gt|_1 + lambda1 * | |v_pred|_2 - 1 |`` per image, weighted mean."""
    per = (pred_sincos - target_sincos).abs().sum(1) + norm_weight * (pred_sincos.norm(dim=1) - 1).abs()
    return _weighted_mean(per, w)


def off_nadir_loss(pred_tan: Tensor, target_tan: Tensor, w: Tensor) -> Tensor:
    return _weighted_mean((pred_tan - target_tan).abs(), w)


# --------------------------------------------------------------------------------------------------
# Dense offset field (stride-4 FPN level; not in the paper)
# --------------------------------------------------------------------------------------------------

FIELD_SCALE = 16.0  # field encoding: offset px / 16
FIELD_STRIDE = 4  # the field lives on FPN level "0"


class OffsetFieldHead(nn.Module):
    """Dilated 3x3 convs (no norm) -> 1x1 conv to ``[B, 3, h, w]``: channels 0-1 the roof-to-footprint
    offset (dx, dy) / :data:`FIELD_SCALE` px of the building whose roof covers the cell, channel 2 a roof
    logit (any roof covers the cell). The dilations grow the receptive field (1, 2, 4, 8 at stride 4: about
    120 px) so that a roof cell sees its facade and footprint."""

    def __init__(self, cin: int, channels: int, dilations: Sequence[int] = (1, 2, 4, 8)) -> None:
        super().__init__()
        layers: List[nn.Module] = []
        prev = cin
        for d in dilations:
            layers += [nn.Conv2d(prev, channels, 3, padding=int(d), dilation=int(d)), nn.ReLU(inplace=True)]
            prev = channels
        self.body = he_init(nn.Sequential(*layers))
        self.out = nn.Conv2d(prev, 3, 1)
        nn.init.normal_(self.out.weight, std=0.01)
        nn.init.zeros_(self.out.bias)

    def forward(self, x: Tensor) -> Tensor:
        return self.out(self.body(x))


def fuse_levels(features: Dict[str, Tensor], levels: Sequence[str]) -> Tensor:
    """FPN ``levels`` upsampled (bilinear) to the grid of level "0" and concatenated on channels."""
    size = features["0"].shape[-2:]
    parts = [
        features[k]
        if features[k].shape[-2:] == size
        else F.interpolate(features[k], size=size, mode="bilinear", align_corners=False)
        for k in levels
    ]
    return parts[0] if len(parts) == 1 else torch.cat(parts, 1)


def field_targets(roof_masks: Tensor, offsets_px: Tensor, size_hw: Tuple[int, int]) -> Tuple[Tensor, Tensor]:
    """Field target ``[2, h, w]`` (encoded) and roof cells ``[h, w]`` (0/1) of one image.

    ``roof_masks`` ``[N, H, W]`` (image grid), ``offsets_px`` ``[N, 2]``; a cell belongs to a roof when more
    than half of it is covered; where roofs overlap the later building wins."""
    h, w = size_hw
    tgt = offsets_px.new_zeros((2, h, w))
    cells = offsets_px.new_zeros((h, w))
    if roof_masks.shape[0] == 0:
        return tgt, cells
    cover = F.adaptive_avg_pool2d(roof_masks.float()[None], (h, w))[0] > 0.5  # [N, h, w]
    idx = torch.arange(1, cover.shape[0] + 1, device=cover.device, dtype=torch.float32)[:, None, None]
    owner = (cover.float() * idx).amax(0).long()  # 0: no roof, k: building k-1
    on = owner > 0
    enc = offsets_px / FIELD_SCALE
    tgt[:, on] = enc[owner[on] - 1].t()
    cells[on] = 1.0
    return tgt, cells


def offset_field_loss(pred: Tensor, targets: Tensor, cells: Tensor, w: Tensor) -> Tensor:
    """Smooth-L1 of the field on roof cells (mean over each image's roof cells) + BCE of the roof logit over
    all cells, per image; weighted mean over images ``w`` ``[B]`` (X^OH images only)."""
    l1 = F.smooth_l1_loss(pred[:, :2], targets, reduction="none", beta=0.1).sum(1)  # [B, h, w]
    field = (l1 * cells).sum((1, 2)) / cells.sum((1, 2)).clamp(min=1.0)
    roof = F.binary_cross_entropy_with_logits(pred[:, 2], cells, reduction="none").mean((1, 2))
    return _weighted_mean(field + roof, w)


def field_image_offset(pred: Tensor) -> Tensor:
    """The roof-weighted mean offset ``[B, 2]`` px of the field (direction = the image offset angle)."""
    p = torch.sigmoid(pred[:, 2:3])
    return (p * pred[:, :2]).sum((2, 3)) / p.sum((2, 3)).clamp(min=1e-6) * FIELD_SCALE


def offset_to_sincos(offset_px: Tensor) -> Tensor:
    """``(dx, dy)`` -> unit ``(sin, cos)`` of the offset angle ``atan2(dy, dx)`` (image axes)."""
    sc = torch.stack([offset_px[..., 1], offset_px[..., 0]], -1)
    return sc / sc.norm(dim=-1, keepdim=True).clamp(min=1e-6)


def sincos_to_direction(sincos: Tensor) -> Tensor:
    """Unit ``(sin, cos)`` of the offset angle -> the unit offset direction ``(dx, dy)`` (image axes)."""
    return torch.stack([sincos[..., 1], sincos[..., 0]], -1)


def project_offsets(offsets_px: Tensor, direction: Tensor) -> Tensor:
    """Offsets ``[N, 2]`` px projected onto unit directions ``[N, 2]``, negative lengths clamped to 0.

    Every roof in an image leans the same way (eq. 1): only the length is per building."""
    length = (offsets_px * direction).sum(-1, keepdim=True).clamp(min=0.0)
    return length * direction


def field_roi_offsets(pred: Tensor, boxes: List[Tensor], roof_prob: Tensor) -> Tensor:
    """Per-building offsets ``[N, 2]`` px: the field pooled over each box (``M x M``, the roof mask's grid),
    weighted by the roof probabilities ``roof_prob`` ``[N, 1, M, M]``."""
    m = int(roof_prob.shape[-1])
    f = roi_align(pred[:, :2], boxes, (m, m), spatial_scale=1.0 / FIELD_STRIDE, sampling_ratio=2)
    wsum = roof_prob.sum((2, 3)).clamp(min=1e-6)
    return (f * roof_prob).sum((2, 3)) / wsum * FIELD_SCALE


def box_losses(
    class_logits: Tensor, box_regression: Tensor, labels: Tensor, regression_targets: Tensor, w: Tensor
) -> Tuple[Tensor, Tensor]:
    """Fast R-CNN classification + box regression with per-RoI weights ``w``."""
    cls = _weighted_mean(F.cross_entropy(class_logits, labels, reduction="none"), w)
    pos = torch.where(labels > 0)[0]
    box_regression = box_regression.reshape(box_regression.shape[0], -1, 4)
    reg = F.smooth_l1_loss(
        box_regression[pos, labels[pos]], regression_targets[pos], beta=1 / 9, reduction="none"
    ).sum(1)
    reg = (reg * w[pos]).sum() / (w.sum().clamp(min=1.0))
    return cls, reg
