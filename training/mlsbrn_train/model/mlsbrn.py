"""MLS-BRN: backbone + FPN, RPN and box head on the building box, roof mask, feature-rotated offset,
ROFE footprint, height and PBC image heads, with multi-level loss gating.

Composition of torchvision parts: :func:`build_backbone` (``BackboneWithFPN``), ``AnchorGenerator`` +
``RegionProposalNetwork`` (subclassed only to ignore anchors of images whose level gates the RPN off),
``MultiScaleRoIAlign`` poolers and ``RoIHeads`` (subclassed to add the building heads and per-RoI loss
weights). Input: float images ``[B, 3, H, W]`` RGB 0..255; normalisation is part of the model, so an
exported graph takes 0..255 values.

Training targets (one dict per image, see :func:`mlsbrn_train.data.targets.to_targets`): ``footprint_boxes``
``[N, 4]``, ``building_boxes`` ``[N, 4]`` (roof U footprint, valid for X^OH), ``roof_masks`` /
``footprint_masks`` ``[N, H, W]`` uint8, ``offsets`` ``[N, 2]`` px, ``heights`` ``[N]`` m, ``level`` (0 OH, 1 H,
2 N), ``gsd`` (m/px), ``off_nadir_tan``, ``offset_angle_sincos`` ``[2]`` and ``view_valid`` (image angles
known). For X^H / X^N images the detection targets are pseudo building boxes (:mod:`mlsbrn_train.levels`).
"""

from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
from torchvision.models.detection.image_list import ImageList
from torchvision.models.detection.roi_heads import RoIHeads, project_masks_on_boxes
from torchvision.models.detection.rpn import RegionProposalNetwork, RPNHead
from torchvision.ops import MultiScaleRoIAlign

from mlsbrn_geo.contract import Normalisation

from .. import levels as lv
from ..config import DETECTION_TERMS, ModelConfig
from . import heads as H
from .backbone import build_backbone
from .offset_field import OffsetField, build_field_modules


class GatedRPN(RegionProposalNetwork):
    """RPN whose anchors are ignored (label -1) for images with ``rpn_on == 0`` in their target, and
    whose background anchors inside an ignore region (``ignore_boxes``) are ignored too."""

    def assign_targets_to_anchors(self, anchors, targets):  # type: ignore[override]
        labels, matched = super().assign_targets_to_anchors(anchors, targets)
        for i, t in enumerate(targets):
            if float(t["rpn_on"]) == 0.0:
                labels[i] = torch.full_like(labels[i], -1.0)
            else:
                labels[i][lv.ignored(anchors[i], t.get("ignore_boxes"), labels[i])] = -1.0
        return labels, matched

    def compute_loss(self, objectness, pred_bbox_deltas, labels, regression_targets):  # type: ignore[override]
        if all(bool((lab >= 0).sum() == 0) for lab in labels):
            zero = objectness.sum() * 0.0 + pred_bbox_deltas.sum() * 0.0
            return zero, zero
        return super().compute_loss(objectness, pred_bbox_deltas, labels, regression_targets)


class BuildingRoIHeads(RoIHeads):
    """torchvision ``RoIHeads`` (box branch) plus roof mask, offset, ROFE and height heads."""

    def __init__(self, cfg: ModelConfig, box_roi_pool, box_head, box_predictor, fine_pool, coarse_pool):
        super().__init__(
            box_roi_pool,
            box_head,
            box_predictor,
            fg_iou_thresh=0.5,
            bg_iou_thresh=0.5,
            batch_size_per_image=cfg.roi_batch_per_image,
            positive_fraction=cfg.roi_positive_fraction,
            bbox_reg_weights=None,
            score_thresh=cfg.score_thresh,
            nms_thresh=cfg.nms_thresh,
            detections_per_img=cfg.detections_per_img,
        )
        c = cfg.fpn_channels
        self.cfg = cfg
        self.fine_pool = fine_pool  # 14x14 (roof mask)
        self.coarse_pool = coarse_pool  # 7x7 (offset, height)
        self.roof_head = (
            H.RoofMaskHead(c, cfg.mask_convs, cfg.mask_channels, cfg.heads_norm) if cfg.roof_mask else None
        )
        self.offset_head = (
            H.OffsetHead(c, cfg.offset_convs, cfg.offset_channels, cfg.offset_fc, cfg.heads_norm)
            if cfg.offset
            else None
        )
        self.rofe_head = (
            H.RofeHead(cfg.rofe_convs, cfg.rofe_channels, cfg.heads_norm, cfg.rofe_warp) if cfg.rofe else None
        )
        self.height_head = (
            H.HeightHead(c, cfg.height_convs, cfg.height_channels, cfg.height_fc, cfg.heads_norm)
            if cfg.height
            else None
        )

    # ---------------------------------------------------------------------------------------------
    def building_heads(
        self,
        features: Dict[str, Tensor],
        boxes: List[Tensor],
        image_shapes: List[Tuple[int, int]],
        field: Optional[Tensor] = None,
        direction: Optional[Tensor] = None,
    ) -> Dict[str, Optional[Tensor]]:
        """Raw head outputs for RoIs ``boxes`` (concatenated over images). With ``field`` (the dense offset
        field, inference with ``model.offset_field_rois``) the offsets are the field's roof-weighted mean
        over each box instead of the RoI offset head's; with ``direction`` (unit image offset direction
        ``[B, 2]``, inference with ``model.offset_project``) they are projected onto it."""
        out: Dict[str, Optional[Tensor]] = {}
        m = self.cfg.mask_size
        ref = torch.cat(boxes, 0)
        roof = None
        if self.roof_head is not None:
            roof = self.roof_head(self.fine_pool(features, boxes, image_shapes))
        out["roof_logits"] = roof
        coarse = None
        if self.offset_head is not None or self.height_head is not None:
            coarse = self.coarse_pool(features, boxes, image_shapes)
        if self.offset_head is not None:
            branches = self.offset_head(coarse)
            out["offset_branches"] = branches
            out["offset_enc"] = H.OffsetHead.fuse(branches)
        else:
            out["offset_branches"] = None
            out["offset_enc"] = None
        if field is not None and roof is not None and self.cfg.offset_field_rois:
            px = H.field_roi_offsets(field, boxes, torch.sigmoid(roof)) * float(self.cfg.offset_field_gain)
            out["offset_enc"] = H.encode_offsets(px, ref)
        if direction is not None and out["offset_enc"] is not None:
            per_roi = torch.cat([direction[i : i + 1].expand(b.shape[0], 2) for i, b in enumerate(boxes)], 0)
            px = H.project_offsets(H.decode_offsets(out["offset_enc"], ref), per_roi)
            out["offset_enc"] = H.encode_offsets(px, ref)
        if self.rofe_head is not None:
            roof_in = roof if roof is not None else ref.new_zeros((ref.shape[0], 1, m, m))
            off_in = out["offset_enc"] if out["offset_enc"] is not None else ref.new_zeros((ref.shape[0], 2))
            out["footprint_logits"] = self.rofe_head(off_in, roof_in)
        else:
            out["footprint_logits"] = None
        out["height_enc"] = self.height_head(coarse) if self.height_head is not None else None
        return out

    def assign_targets_to_proposals(self, proposals, gt_boxes, gt_labels):  # type: ignore[override]
        """torchvision's assignment, then background proposals inside an ignore region are left out of
        the sampling (label -1); the regions are those of the targets of the current training step."""
        matched, labels = super().assign_targets_to_proposals(proposals, gt_boxes, gt_labels)
        regions = getattr(self, "_ignore_boxes", None) or [None] * len(labels)
        for i, (p, ig) in enumerate(zip(proposals, regions)):
            labels[i][lv.ignored(p, ig, labels[i])] = -1
        return matched, labels

    # ---------------------------------------------------------------------------------------------
    def forward_train(
        self,
        features: Dict[str, Tensor],
        proposals: List[Tensor],
        image_shapes: List[Tuple[int, int]],
        targets: List[Dict[str, Tensor]],
        gates: Dict[str, Tensor],
    ) -> Dict[str, Tensor]:
        self._ignore_boxes = [t.get("ignore_boxes") for t in targets]
        try:
            proposals, matched_idxs, labels, regression_targets = self.select_training_samples(
                proposals, targets
            )
        finally:
            self._ignore_boxes = None
        box_features = self.box_head(self.box_roi_pool(features, proposals, image_shapes))
        class_logits, box_regression = self.box_predictor(box_features)
        w_roi = torch.cat([gates["box"][i].expand(len(lab)) for i, lab in enumerate(labels)])
        loss_cls, loss_reg = H.box_losses(
            class_logits, box_regression, torch.cat(labels), torch.cat(regression_targets), w_roi
        )
        losses = {"box_cls": loss_cls, "box_reg": loss_reg}

        pos_boxes, pos_matched, img_of = [], [], []
        for i, (p, lab, mi) in enumerate(zip(proposals, labels, matched_idxs)):
            pos = torch.where(lab > 0)[0]
            pos_boxes.append(p[pos])
            pos_matched.append(mi[pos])
            img_of.append(torch.full((len(pos),), i, dtype=torch.long, device=p.device))
        valid = [torch.ones(len(b), device=b.device) for b in pos_boxes]
        self._pad_positives(pos_boxes, pos_matched, img_of, valid)
        img = torch.cat(img_of)
        valid_all = torch.cat(valid)
        rois = torch.cat(pos_boxes)
        out = self.building_heads(features, pos_boxes, image_shapes)
        m = self.cfg.mask_size

        def gather(key: str) -> Tensor:
            return torch.cat([t[key][mi] for t, mi in zip(targets, pos_matched)])

        def weights(term: str) -> Tensor:
            return gates[term][img] * valid_all

        if out["roof_logits"] is not None:
            tgt = torch.cat(
                [
                    project_masks_on_boxes(t["roof_masks"], b, mi, m)
                    for t, b, mi in zip(targets, pos_boxes, pos_matched)
                ]
            )
            losses["roof_mask"] = H.mask_loss(out["roof_logits"], tgt, weights("roof_mask"))
        if out["offset_branches"] is not None:
            tgt = H.encode_offsets(gather("offsets"), rois)
            losses["offset"] = H.offset_loss(out["offset_branches"], tgt, weights("offset"))
        if out["footprint_logits"] is not None:
            tgt = torch.cat(
                [
                    project_masks_on_boxes(t["footprint_masks"], b, mi, m)
                    for t, b, mi in zip(targets, pos_boxes, pos_matched)
                ]
            )
            losses["rofe"] = H.mask_loss(out["footprint_logits"], tgt, weights("rofe"))
        if out["height_enc"] is not None:
            gsd = torch.stack([t["gsd"] for t in targets])[img]
            tgt = H.encode_heights(gather("heights"), rois, gsd)
            losses["height"] = H.height_loss(out["height_enc"], tgt, weights("height"))
        return losses

    def _pad_positives(self, pos_boxes, pos_matched, img_of, valid) -> None:
        """Pad the positive RoIs to a multiple of ``cfg.roi_bucket`` with zero-weight repeats (in place).

        CPU convolutions (oneDNN) build a kernel per input shape, which costs seconds for the backward
        pass; the head batch size changes every step, so bucketing it keeps the shapes (and the kernel
        cache) to a handful. The padded RoIs carry weight 0: losses are unchanged.
        """
        bucket = int(self.cfg.roi_bucket)
        total = sum(len(b) for b in pos_boxes)
        if bucket <= 1 or total == 0 or total % bucket == 0:
            return
        pad = bucket - total % bucket
        i = next(k for k, b in enumerate(pos_boxes) if len(b))
        reps = torch.arange(pad, device=pos_boxes[i].device) % len(pos_boxes[i])
        pos_boxes[i] = torch.cat([pos_boxes[i], pos_boxes[i][reps]])
        pos_matched[i] = torch.cat([pos_matched[i], pos_matched[i][reps]])
        img_of[i] = torch.cat([img_of[i], img_of[i][reps]])
        valid[i] = torch.cat([valid[i], torch.zeros(pad, device=valid[i].device)])

    def forward_infer(
        self,
        features: Dict[str, Tensor],
        proposals: List[Tensor],
        image_shapes: List[Tuple[int, int]],
        gsd_m: float,
        field: Optional[Tensor] = None,
        direction: Optional[Tensor] = None,
        min_score: Optional[Tensor] = None,
    ) -> List[Dict[str, Tensor]]:
        """Detections per image. ``min_score`` (a scalar tensor; the contract's optional graph input)
        drops those scoring below it before the building heads run; the others come out the same."""
        box_features = self.box_head(self.box_roi_pool(features, proposals, image_shapes))
        class_logits, box_regression = self.box_predictor(box_features)
        boxes, scores, _labels = self.postprocess_detections(
            class_logits, box_regression, proposals, image_shapes
        )
        if min_score is not None:
            kept = [torch.where(s >= min_score)[0] for s in scores]
            boxes = [b[k] for b, k in zip(boxes, kept)]
            scores = [s[k] for s, k in zip(scores, kept)]
        out = self.building_heads(features, boxes, image_shapes, field, direction)
        m = self.cfg.mask_size
        all_boxes = torch.cat(boxes, 0)
        k = all_boxes.shape[0]
        zeros_mask = all_boxes.new_zeros((k, 1, m, m))
        roof = torch.sigmoid(out["roof_logits"]) if out["roof_logits"] is not None else zeros_mask
        foot = torch.sigmoid(out["footprint_logits"]) if out["footprint_logits"] is not None else zeros_mask
        offs = (
            H.decode_offsets(out["offset_enc"], all_boxes)
            if out["offset_enc"] is not None
            else all_boxes.new_zeros((k, 2))
        )
        hts = (
            H.decode_heights(out["height_enc"], all_boxes, torch.tensor(gsd_m, dtype=all_boxes.dtype))
            if out["height_enc"] is not None
            else all_boxes.new_zeros((k,))
        )
        results = []
        start = 0
        for b, s in zip(boxes, scores):
            n = b.shape[0]
            sl = slice(start, start + n)
            results.append(
                {
                    "boxes": b,
                    "scores": s,
                    "roof_masks": roof[sl],
                    "footprint_masks": foot[sl],
                    "offsets": offs[sl],
                    "heights": hts[sl],
                }
            )
            start = start + n
        return results


class MLSBRN(nn.Module):
    """The whole network. ``forward(images, targets)`` -> loss dict (training) or per-image results."""

    def __init__(
        self,
        cfg: ModelConfig,
        gsd_m: float = 0.6,
        normalisation: Optional[Normalisation] = None,
        load_pretrained: bool = True,
    ):
        """``load_pretrained``: read the packaged trunk weights when ``cfg.pretrained`` (False when a
        checkpoint supplies every weight anyway)."""
        super().__init__()
        self.cfg = cfg
        self.gsd_m = float(gsd_m)
        norm = normalisation or default_normalisation(cfg.backbone)
        self.register_buffer("pixel_mean", torch.tensor(norm.mean, dtype=torch.float32).view(1, 3, 1, 1))
        self.register_buffer("pixel_std", torch.tensor(norm.std, dtype=torch.float32).view(1, 3, 1, 1))
        pretrained = bool(cfg.pretrained and load_pretrained)
        trunk = (cfg.backbone, cfg.fpn_channels, cfg.norm, cfg.tiny_widths, pretrained, cfg.frozen_blocks)
        self.backbone = build_backbone(*trunk)
        c = cfg.fpn_channels
        sizes = tuple((float(cfg.anchor_scale * s),) for s in (4, 8, 16, 32, 64))
        anchors = AnchorGenerator(sizes, (tuple(cfg.anchor_ratios),) * len(sizes))
        self.rpn = GatedRPN(
            anchors,
            RPNHead(c, anchors.num_anchors_per_location()[0]),
            fg_iou_thresh=0.7,
            bg_iou_thresh=0.3,
            batch_size_per_image=cfg.rpn_batch_per_image,
            positive_fraction=0.5,
            pre_nms_top_n={"training": cfg.rpn_pre_nms_train, "testing": cfg.rpn_pre_nms_test},
            post_nms_top_n={"training": cfg.rpn_post_nms_train, "testing": cfg.rpn_post_nms_test},
            nms_thresh=0.7,
        )
        levels = ["0", "1", "2", "3"]
        box_pool = MultiScaleRoIAlign(levels, 7, 2)
        self.roi_heads = BuildingRoIHeads(
            cfg,
            box_pool,
            TwoMLPHead(c * 7 * 7, cfg.box_fc),
            FastRCNNPredictor(cfg.box_fc, 2),
            MultiScaleRoIAlign(levels, 14, 2),
            MultiScaleRoIAlign(levels, 7, 2),
        )
        if cfg.pbc:
            self.angle_head: Optional[nn.Module] = H.OffsetAngleHead(
                c, cfg.pbc_channels, cfg.pbc_angle_convs, cfg.pbc_norm, cfg.pbc_angle_tanh, cfg.pbc_leaky
            )
            self.nadir_head: Optional[nn.Module] = H.OffNadirHead(
                c, cfg.pbc_channels, cfg.pbc_nadir_convs, cfg.pbc_norm, cfg.pbc_leaky
            )
        else:
            self.angle_head = None
            self.nadir_head = None
        # the offset field part; its modules are registered here, under the names their weights have in
        # checkpoints and ONNX files
        head, encoder = build_field_modules(cfg, c, trunk)
        self.offset_field_head: Optional[nn.Module] = head
        self.offset_field_encoder: Optional[nn.Module] = encoder
        self.offset_field: Optional[OffsetField] = (
            OffsetField(cfg, head, encoder) if head is not None else None
        )

    # ---------------------------------------------------------------------------------------------
    def _features(self, images: Tensor, shared: bool = True) -> Tuple[ImageList, Dict[str, Tensor]]:
        """Normalised, padded images and the shared FPN features (none when not ``shared``)."""
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be [B, 3, H, W] RGB 0..255, got {tuple(images.shape)}")
        h, w = int(images.shape[-2]), int(images.shape[-1])
        x = (images - self.pixel_mean) / self.pixel_std
        ph, pw = (-h) % 32, (-w) % 32
        if ph or pw:
            x = F.pad(x, (0, pw, 0, ph))
        return ImageList(x, [(h, w)] * int(images.shape[0])), (self.backbone(x) if shared else {})

    def _image_heads(
        self, features: Dict[str, Tensor], angle: bool = True
    ) -> Tuple[Optional[Tensor], Optional[Tensor]]:
        """PBC outputs: off-nadir tan ``[B]`` and offset-angle (sin, cos) ``[B, 2]`` (None without the
        heads; the angle also None when not ``angle``)."""
        if self.angle_head is None or self.nadir_head is None:
            return None, None
        f = features["0"]
        return self.nadir_head(f), (self.angle_head(f) if angle else None)

    def forward(
        self,
        images: Tensor,
        targets: Optional[List[Dict[str, Tensor]]] = None,
        loss_terms: Sequence[str] = (),
        min_score: Optional[Tensor] = None,
    ):
        """Training (``targets``): the loss dict, only ``loss_terms`` when given (the RPN and RoI heads are
        skipped when none of their terms is asked for). Inference: one result dict per image, without
        the detections scoring below ``min_score`` (a scalar tensor) when given."""
        # a field-only training stage needs neither the image heads nor (with its own encoder) the trunk
        field_only = self.training and set(loss_terms) == {"offset_field"}
        image_list, features = self._features(
            images, not (field_only and self.offset_field_encoder is not None)
        )
        # in inference the field's roof-weighted mean replaces the PBC angle head's output: not run then
        angle_from_field = not self.training and self.offset_field is not None and self.cfg.offset_field_angle
        tan_pred, sincos_pred = (
            (None, None) if field_only else self._image_heads(features, angle=not angle_from_field)
        )
        part = self.offset_field
        field = (
            part(image_list, features) if part and part.needed(self.training, targets, loss_terms) else None
        )
        if self.training:
            if targets is None:
                raise ValueError("training needs targets")
            return self._losses(image_list, features, targets, tan_pred, sincos_pred, field, loss_terms)
        if angle_from_field:
            sincos_pred = OffsetField.image_sincos(field)
        direction = None
        if self.cfg.offset_project and sincos_pred is not None:
            direction = H.sincos_to_direction(H.OffsetAngleHead.unit(sincos_pred))
        proposals, _ = self.rpn(image_list, features)
        results = self.roi_heads.forward_infer(
            features,
            proposals,
            image_list.image_sizes,
            self.gsd_m,
            field if self.cfg.offset_field_rois else None,
            direction,
            min_score,
        )
        for i, r in enumerate(results):
            r["off_nadir_tan"] = tan_pred[i : i + 1] if tan_pred is not None else images.new_zeros((1,))
            r["offset_angle_sincos"] = (
                H.OffsetAngleHead.unit(sincos_pred[i]) if sincos_pred is not None else images.new_zeros((2,))
            )
        return results

    def _losses(
        self, image_list, features, targets, tan_pred, sincos_pred, field=None, loss_terms: Sequence[str] = ()
    ) -> Dict[str, Tensor]:
        """The loss terms (only ``loss_terms`` when given), each weighted once here by
        :meth:`~mlsbrn_train.config.LossWeights.weight_of`; the parts return them unweighted."""
        levels = torch.stack([t["level"].reshape(()) for t in targets]).long()
        gates = lv.gate_table(levels)
        terms = set(loss_terms)
        losses: Dict[str, Tensor] = {}
        if field is not None and (not terms or "offset_field" in terms):
            losses["offset_field"] = OffsetField.loss(field, targets, gates["offset_field"])
        if not terms or terms.intersection(DETECTION_TERMS):
            pseudo_sincos = sincos_pred
            if field is not None and self.cfg.offset_field_angle and sincos_pred is not None:
                # X^H pseudo boxes lean along the image angle the model outputs: the field's
                pseudo_sincos = OffsetField.image_sincos(field).detach()
            losses.update(
                self._detection_losses(image_list, features, targets, gates, tan_pred, pseudo_sincos)
            )
        if (
            tan_pred is not None
            and sincos_pred is not None
            and (not terms or terms & {"off_nadir", "offset_angle"})
        ):
            losses.update(self._pbc_losses(targets, gates, tan_pred, sincos_pred))
        w = self.cfg.loss_weights
        return {k: w.weight_of(k) * v for k, v in losses.items() if not terms or k in terms}

    def _pbc_losses(self, targets, gates, tan_pred, sincos_pred) -> Dict[str, Tensor]:
        tan_t = torch.stack([t["off_nadir_tan"].reshape(()) for t in targets])
        sc_t = torch.stack([t["offset_angle_sincos"] for t in targets])
        valid = torch.stack([t["view_valid"].reshape(()).float() for t in targets])
        return {
            "off_nadir": H.off_nadir_loss(tan_pred, tan_t, gates["off_nadir"] * valid),
            "offset_angle": H.offset_angle_loss(
                sincos_pred, sc_t, gates["offset_angle"] * valid, self.cfg.loss_weights.angle_norm
            ),
        }

    def _detection_losses(
        self, image_list, features, targets, gates, tan_pred, sincos_pred
    ) -> Dict[str, Tensor]:
        size_hw = image_list.image_sizes[0]
        det_targets = lv.detection_targets(targets, tan_pred, sincos_pred, size_hw, self.cfg.pseudo_n_enlarge)
        for t, on in zip(det_targets, gates["rpn"]):
            t["rpn_on"] = on
        proposals, rpn_losses = self.rpn(image_list, features, det_targets)
        losses = {"rpn_objectness": rpn_losses["loss_objectness"], "rpn_box": rpn_losses["loss_rpn_box_reg"]}
        losses.update(
            self.roi_heads.forward_train(features, proposals, image_list.image_sizes, det_targets, gates)
        )
        return losses


def default_normalisation(backbone: str) -> Normalisation:
    """The input normalisation a trunk expects: the Lite checkpoints' ``(x - 127) / 128`` for
    EfficientNet-Lite (pretrained or not, so that both start alike), ImageNet mean/std otherwise."""
    if backbone.startswith("efficientnet_lite"):
        from .efficientnet_lite import LITE_NORMALISATION

        mean, std = LITE_NORMALISATION
        return Normalisation(mean=list(mean), std=list(std))
    return Normalisation()


def build_model(cfg: ModelConfig, gsd_m: float = 0.6, load_pretrained: bool = True) -> MLSBRN:
    return MLSBRN(cfg, gsd_m=gsd_m, load_pretrained=load_pretrained)


def count_parameters(model: nn.Module) -> int:
    return int(sum(p.numel() for p in model.parameters()))


__all__ = ["MLSBRN", "build_model", "count_parameters"]
