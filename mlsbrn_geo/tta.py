"""Test-time augmentation: run the model on mirrored and turned copies of a tile and fuse the answers.

A square tile has eight symmetries (the dihedral group: quarter turns, each with or without a mirror).
The network is not exactly equivariant to them, so running it on several copies of the same tile and
averaging what each copy saw, mapped back to the tile's own axes, gives steadier scores, boxes, masks,
offsets, heights and image angles than any one copy (measured in docs/model-card.md). ``tta`` counts the
copies: 1 (off), 2 (the tile and its half turn), 4 (+ the two mirrors) or 8 (every symmetry); the model
runs that many times per tile.

Fusion, per tile: detections of every copy with a score of at least ``min_score`` are pooled and taken
in score order; each one not yet used starts a group with, from every copy, its best-scoring unused
detection whose box overlaps it at IoU >= ``iou``; the other overlapping detections are suppressed,
as in non-maximum suppression. A group's score is the mean over the copies (0 for a
copy that found nothing there), so a building seen by one copy of four at 0.8 scores 0.2; its box,
masks (resampled into the group box), offset and height are score-weighted means of its members.

Axes: images are ``[C, S, S]`` (rows y, columns x); a quarter turn is ``numpy.rot90`` (counter-clockwise
on screen). Everything a copy returns is in that copy's pixels; :meth:`TileTransform.undo` maps it back.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from .contract import ModelMetadata
from .model import Predictor, TileDetections, check_detections, model_label
from .options import TTA_CHOICES  # the candidate numbers of copies (re-exported)

#: Detections of a copy below this score do not take part in the fusion (before the score threshold).
MIN_SCORE = 0.2
#: Box IoU at which detections of different copies are taken for the same building.
FUSE_IOU = 0.55


@dataclass(frozen=True)
class TileTransform:
    """One symmetry of a square tile: mirror columns (``flip_x``), mirror rows (``flip_y``), then
    ``turns`` quarter turns (``numpy.rot90`` on the (y, x) axes)."""

    flip_x: bool = False
    flip_y: bool = False
    turns: int = 0

    def apply(self, image: np.ndarray) -> np.ndarray:
        """The copy of a ``[C, S, S]`` tile this transform makes (contiguous)."""
        x = image
        if self.flip_x:
            x = x[:, :, ::-1]
        if self.flip_y:
            x = x[:, ::-1, :]
        return np.ascontiguousarray(np.rot90(x, self.turns % 4, axes=(1, 2)))

    def undo(self, det: TileDetections, size: int) -> TileDetections:
        """``det``, predicted on the copy, in the original tile's pixels (``size`` = tile side)."""
        b = det.boxes.astype(np.float32).copy()
        roof, foot = det.roof_masks, det.footprint_masks
        off = det.offsets.astype(np.float32).copy()
        s, c = det.offset_angle_sincos
        for _ in range(self.turns % 4):
            # a copy pixel (x', y') of one turn is the tile pixel (S - y', x')
            b = np.stack([size - b[:, 3], b[:, 0], size - b[:, 1], b[:, 2]], axis=1)
            roof, foot = np.rot90(roof, -1, axes=(1, 2)), np.rot90(foot, -1, axes=(1, 2))
            off = np.stack([-off[:, 1], off[:, 0]], axis=1)
            s, c = c, -s
        if self.flip_y:
            b[:, [1, 3]] = size - b[:, [3, 1]]
            roof, foot = roof[:, ::-1, :], foot[:, ::-1, :]
            off[:, 1] *= -1
            s = -s
        if self.flip_x:
            b[:, [0, 2]] = size - b[:, [2, 0]]
            roof, foot = roof[:, :, ::-1], foot[:, :, ::-1]
            off[:, 0] *= -1
            c = -c
        return TileDetections(
            boxes=b,
            scores=det.scores.astype(np.float32),
            roof_masks=np.ascontiguousarray(roof, dtype=np.float32),
            footprint_masks=np.ascontiguousarray(foot, dtype=np.float32),
            offsets=off,
            heights=det.heights.astype(np.float32),
            off_nadir_tan=det.off_nadir_tan,
            offset_angle_sincos=(float(s), float(c)),
        )


def transforms_for(tta: int) -> List[TileTransform]:
    """The copies of a tile for ``tta`` in :data:`TTA_CHOICES` (the identity first)."""
    if tta not in TTA_CHOICES:
        raise ValueError(f"tta={tta!r}: choose one of {', '.join(map(str, TTA_CHOICES))}")
    four = [TileTransform(), TileTransform(True), TileTransform(False, True), TileTransform(True, True)]
    if tta == 1:
        return four[:1]
    if tta == 2:
        return [four[0], four[3]]  # both mirrors = the half turn
    if tta == 4:
        return four
    return four + [TileTransform(t.flip_x, t.flip_y, 1) for t in four]


def box_iou(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """IoU of one ``[4]`` box (x1, y1, x2, y2) with each of ``[N, 4]`` boxes."""
    x1 = np.maximum(box[0], boxes[:, 0])
    y1 = np.maximum(box[1], boxes[:, 1])
    x2 = np.minimum(box[2], boxes[:, 2])
    y2 = np.minimum(box[3], boxes[:, 3])
    inter = np.clip(x2 - x1, 0, None) * np.clip(y2 - y1, 0, None)
    area = (box[2] - box[0]) * (box[3] - box[1])
    areas = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    return inter / np.maximum(area + areas - inter, 1e-9)


def resample_box_mask(mask: np.ndarray, src_box: Sequence[float], dst_box: Sequence[float]) -> np.ndarray:
    """An ``M x M`` mask over ``src_box`` resampled onto the grid of ``dst_box``: bilinear inside
    ``src_box`` (its edge cells held up to the box edge), 0 outside it."""
    m = mask.shape[-1]
    axes = []
    for k in (1, 0):  # rows follow y, columns follow x
        src0, src_len = float(src_box[k]), max(float(src_box[k + 2]) - float(src_box[k]), 1e-6)
        dst0, dst_len = float(dst_box[k]), float(dst_box[k + 2]) - float(dst_box[k])
        centres = dst0 + (np.arange(m) + 0.5) * dst_len / m  # pixel coordinates of the dst cell centres
        q = (centres - src0) / src_len * m - 0.5  # -> src cell coordinates (cell i spans i-0.5..i+0.5)
        inside = (q >= -0.5) & (q <= m - 0.5)
        q = np.clip(q, 0.0, m - 1.0)
        i0 = np.minimum(np.floor(q).astype(int), m - 2) if m > 1 else np.zeros(m, int)
        axes.append((i0, q - i0, inside))
    (r0, tr, rin), (c0, tc, cin) = axes
    a = mask.astype(np.float32)
    r1, c1 = np.minimum(r0 + 1, m - 1), np.minimum(c0 + 1, m - 1)
    top = (1 - tc)[None] * a[r0[:, None], c0[None]] + tc[None] * a[r0[:, None], c1[None]]
    bottom = (1 - tc)[None] * a[r1[:, None], c0[None]] + tc[None] * a[r1[:, None], c1[None]]
    out = (1 - tr)[:, None] * top + tr[:, None] * bottom
    return (out * (rin[:, None] & cin[None, :])).astype(np.float32)


def fuse(
    copies: Sequence[TileDetections], mask_size: int, min_score: float = MIN_SCORE, iou: float = FUSE_IOU
) -> TileDetections:
    """Fuse the detections of ``copies`` (all in the tile's own pixels) as described in the module."""
    n = len(copies)
    dets = [d.select(d.scores >= min_score) for d in copies]
    boxes = np.concatenate([d.boxes for d in dets]).astype(np.float64).reshape(-1, 4)
    scores = np.concatenate([d.scores for d in dets]).astype(np.float64)
    copy_of = np.concatenate([np.full(len(d), i) for i, d in enumerate(dets)]).astype(int)
    index = np.concatenate([np.arange(len(d)) for d in dets]).astype(int)
    used = np.zeros(len(scores), bool)
    out: Dict[str, List[Any]] = {k: [] for k in ("box", "score", "roof", "foot", "off", "h")}
    for i in np.argsort(-scores, kind="stable"):
        if used[i]:
            continue
        near = np.flatnonzero((box_iou(boxes[i], boxes) >= iou) & ~used)
        members = [i]
        for k in range(n):
            if k == copy_of[i]:
                continue
            cand = near[copy_of[near] == k]
            if cand.size:
                members.append(int(cand[np.argmax(scores[cand])]))
        used[near] = True  # the group (i is in ``near``: IoU 1 with itself) and the leftovers it suppresses
        w = scores[members]
        box = (boxes[members] * w[:, None]).sum(0) / w.sum()
        roof = np.zeros((mask_size, mask_size), np.float64)
        foot = np.zeros_like(roof)
        off = np.zeros(2)
        h = 0.0
        for j, wj in zip(members, w):
            d, q = dets[copy_of[j]], index[j]
            roof += wj * resample_box_mask(d.roof_masks[q], boxes[j], box)
            foot += wj * resample_box_mask(d.footprint_masks[q], boxes[j], box)
            off += wj * d.offsets[q]
            h += wj * float(d.heights[q])
        out["box"].append(box)
        out["score"].append(w.sum() / n)
        out["roof"].append(roof / w.sum())
        out["foot"].append(foot / w.sum())
        out["off"].append(off / w.sum())
        out["h"].append(h / w.sum())
    if out["box"]:
        fused = TileDetections(
            boxes=np.array(out["box"], np.float32),
            scores=np.array(out["score"], np.float32),
            roof_masks=np.array(out["roof"], np.float32),
            footprint_masks=np.array(out["foot"], np.float32),
            offsets=np.array(out["off"], np.float32),
            heights=np.array(out["h"], np.float32),
        )
        order = np.argsort(-fused.scores, kind="stable")
        fused = fused.select(order)
    else:
        fused = TileDetections.empty(mask_size)
    tans = np.array([d.off_nadir_tan for d in copies], np.float64)
    sincos = np.array([d.offset_angle_sincos for d in copies], np.float64).reshape(-1, 2)
    fused.off_nadir_tan = float(np.nanmean(tans)) if np.isfinite(tans).any() else float("nan")
    ok = np.isfinite(sincos).all(axis=1)
    mean = sincos[ok].mean(axis=0) if ok.any() else np.array([np.nan, np.nan])
    fused.offset_angle_sincos = (float(mean[0]), float(mean[1]))
    return fused


class TestTimeAugmented:
    """A :class:`~mlsbrn_geo.model.Predictor` that runs ``predictor`` on ``tta`` copies of each tile and
    fuses the answers (:func:`fuse`). Its metadata is the wrapped model's."""

    __test__ = False  # not a pytest test class

    def __init__(self, predictor: Predictor, tta: int, min_score: float = MIN_SCORE) -> None:
        self.predictor = predictor
        self.transforms = transforms_for(tta)
        self.min_score = float(min_score)

    @property
    def metadata(self) -> ModelMetadata:
        return self.predictor.metadata

    def predict(self, image: np.ndarray, job: Any = None) -> TileDetections:
        size = int(image.shape[-1])
        if image.shape[-2] != size:
            raise ValueError(f"test-time augmentation needs a square tile, got {image.shape[-2:]}")
        label = model_label(self.predictor)
        tile = getattr(job, "index", None)
        copies = [
            t.undo(check_detections(self.predictor.predict(t.apply(image), job), size, label, tile), size)
            for t in self.transforms
        ]
        return fuse(copies, int(self.metadata.mask_size), self.min_score)


def with_tta(
    predictor: Predictor, tta: Optional[int] = None, score_threshold: float = 0.5
) -> Tuple[Predictor, int]:
    """The predictor a run uses and its number of copies: ``tta``, or the model's (``metadata.tta``) for
    ``None``; ``predictor`` itself for 1, else it wrapped in :class:`TestTimeAugmented` with candidates
    from :data:`MIN_SCORE` (or the run's ``score_threshold`` if that is lower)."""
    n = int(predictor.metadata.tta if tta is None else tta)
    transforms_for(n)  # validates
    # the lowest score the run can keep: the threshold itself with one copy, else the fusion's candidates
    floor = float(score_threshold) if n == 1 else min(MIN_SCORE, float(score_threshold))
    floored = getattr(predictor, "with_min_score", None)
    if floored is not None:  # the graph skips the building heads of the detections below the floor
        predictor = floored(floor)
    if n == 1:
        return predictor, n
    return TestTimeAugmented(predictor, n, floor), n


__all__ = [
    "FUSE_IOU",
    "MIN_SCORE",
    "TTA_CHOICES",
    "TestTimeAugmented",
    "TileTransform",
    "box_iou",
    "fuse",
    "resample_box_mask",
    "transforms_for",
    "with_tta",
]
