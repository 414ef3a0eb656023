"""Supervision levels, loss gating (paper eqs. 6-9) and pseudo building boxes.

Levels (per image, from what its annotations hold):

* ``OH`` (X^OH): offsets present (and heights) -> every loss.
* ``H``  (X^H):  heights but no offsets -> ROFE + RPN + height (eq. 7).
* ``N``  (X^N):  neither -> ROFE only (eq. 6).

Mixed-level batches: each image carries its level; :func:`gate_table` turns the levels of a batch into
per-image 0/1 weights per loss term, and every loss is a weighted mean over its samples (RoIs inherit the
weight of their image; RPN anchors of gated-off images are marked "ignore"). A term whose weights are all
zero contributes an exact zero with no gradient to the parameters only it would train. This is the
per-sample-mask alternative to the reference code's group sampler (one level per batch) and gives the
same loss when a batch holds one level.

Pseudo building boxes replace the building box for images without offsets:

* X^H: ``v`` with ``|v| = h * tan(theta_pred) / gsd`` (eq. 1, via :mod:`mlsbrn_geo.view`) and direction
  from the predicted (sin, cos) of the PBC head, both detached; pseudo roof box = footprint box + v;
  pseudo building box = union of the two, clipped to the image.
* X^N: the footprint box enlarged about its centre by ``(fw * w, fh * h)`` (reference 1.2 x 2.0), clipped.
"""

from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import Tensor

from mlsbrn_geo import view as view_geometry

LEVEL_INDEX = {"OH": 0, "H": 1, "N": 2}

#: loss term -> levels it is active for (eqs. 6-9).
GATES: Dict[str, Tuple[str, ...]] = {
    "rpn": ("OH", "H"),
    "box": ("OH",),
    "roof_mask": ("OH",),
    "offset": ("OH",),
    "rofe": ("OH", "H", "N"),
    "height": ("OH", "H"),
    "off_nadir": ("OH",),
    "offset_angle": ("OH",),
    "offset_field": ("OH",),
}


def level_of(has_offsets: bool, has_heights: bool) -> str:
    """The supervision level of an image from what its annotations hold."""
    if has_offsets:
        return "OH"
    if has_heights:
        return "H"
    return "N"


def gate_table(levels: Tensor) -> Dict[str, Tensor]:
    """Per-image float weights ``[B]`` for each loss term, from level indices ``[B]`` (0=OH, 1=H, 2=N)."""
    out = {}
    for term, allowed in GATES.items():
        idx = torch.tensor([LEVEL_INDEX[a] for a in allowed], device=levels.device)
        out[term] = (levels[:, None] == idx[None, :]).any(1).float()
    return out


#: Predicted tan(off-nadir) is clamped to [0, MAX_TAN] (about 56 deg) for pseudo boxes: early in
#: training the PBC head can say anything, and an absurd angle would make absurd boxes.
MAX_TAN = 1.5


def pseudo_offsets_h(
    heights_m: np.ndarray, gsd_m: float, tan_off_nadir: float, sincos: Sequence[float]
) -> np.ndarray:
    """Pseudo offsets ``[N, 2]`` px for X^H buildings from predicted image angles (eq. 1)."""
    sin_phi, cos_phi = float(sincos[0]), float(sincos[1])
    phi_deg = float(np.degrees(np.arctan2(sin_phi, cos_phi)))
    theta_deg = float(np.degrees(np.arctan(min(max(tan_off_nadir, 0.0), MAX_TAN))))
    return view_geometry.offset_from_height(
        np.asarray(heights_m, np.float64), gsd_m, theta_deg, phi_deg
    ).reshape(-1, 2)


def clip_boxes(boxes: Tensor, size_hw: Tuple[int, int]) -> Tensor:
    h, w = size_hw
    x = boxes[:, 0::2].clamp(0, w)
    y = boxes[:, 1::2].clamp(0, h)
    return torch.stack([x[:, 0], y[:, 0], x[:, 1], y[:, 1]], 1)


def pseudo_boxes_h(footprint_boxes: Tensor, offsets_px: Tensor, size_hw: Tuple[int, int]) -> Tensor:
    """Union of the footprint box and the footprint box shifted by the (pseudo) offset, clipped."""
    shifted = footprint_boxes + offsets_px.repeat(1, 2)
    union = torch.cat(
        [
            torch.minimum(footprint_boxes[:, :2], shifted[:, :2]),
            torch.maximum(footprint_boxes[:, 2:], shifted[:, 2:]),
        ],
        1,
    )
    return clip_boxes(union, size_hw)


def pseudo_boxes_n(footprint_boxes: Tensor, enlarge: Sequence[float], size_hw: Tuple[int, int]) -> Tensor:
    """Footprint boxes enlarged about their centres by ``(enlarge[0] * w, enlarge[1] * h)``, clipped."""
    c = (footprint_boxes[:, :2] + footprint_boxes[:, 2:]) / 2
    wh = (footprint_boxes[:, 2:] - footprint_boxes[:, :2]) * torch.tensor(
        [float(enlarge[0]), float(enlarge[1])], dtype=footprint_boxes.dtype, device=footprint_boxes.device
    )
    return clip_boxes(torch.cat([c - wh / 2, c + wh / 2], 1), size_hw)


#: Target entries that are not one row per building (never filtered with the buildings).
PER_IMAGE_KEYS = ("ignore_boxes", "offset_angle_sincos")

#: An anchor or proposal that lies at least this share inside an ignore region (and matches no building)
#: is neither positive nor negative.
IGNORE_IOA = 0.5


def ignored(boxes: Tensor, ignore_boxes: Optional[Tensor], labels: Tensor) -> Tensor:
    """Bool ``[A]``: ``boxes`` ``[A, 4]`` labelled background (``labels == 0``) whose intersection
    with an ignore box ``[M, 4]``, over their own area, is at least :data:`IGNORE_IOA`."""
    if ignore_boxes is None or ignore_boxes.numel() == 0 or boxes.numel() == 0:
        return torch.zeros(boxes.shape[0], dtype=torch.bool, device=boxes.device)
    ig = ignore_boxes.to(boxes.dtype)
    lt = torch.maximum(boxes[:, None, :2], ig[None, :, :2])
    rb = torch.minimum(boxes[:, None, 2:], ig[None, :, 2:])
    inter = (rb - lt).clamp(min=0).prod(-1)
    area = (boxes[:, 2:] - boxes[:, :2]).clamp(min=1e-6).prod(-1)
    return ((inter / area[:, None]).max(1).values >= IGNORE_IOA) & (labels == 0)


def detection_targets(
    targets: List[Dict[str, Tensor]],
    tan_pred: Optional[Tensor],
    sincos_pred: Optional[Tensor],
    size_hw: Tuple[int, int],
    n_enlarge: Sequence[float],
) -> List[Dict[str, Tensor]]:
    """Targets with ``boxes`` = building boxes (X^OH) or pseudo building boxes (X^H from the predicted
    image angles ``tan_pred`` ``[B]`` / ``sincos_pred`` ``[B, 2]``, else the image's known ones; X^N the
    footprint box enlarged by ``n_enlarge``), and ``labels``; buildings whose box is under 1 px dropped."""
    out = []
    for i, t in enumerate(targets):
        level = int(t["level"])
        fb = t["footprint_boxes"]
        if level == LEVEL_INDEX["OH"]:
            boxes = t["building_boxes"]
        elif level == LEVEL_INDEX["H"]:
            if tan_pred is not None and sincos_pred is not None:
                tan_i = float(tan_pred[i].detach())
                sc_i = sincos_pred[i].detach().cpu().numpy()
            elif bool(t["view_valid"]):
                tan_i = float(t["off_nadir_tan"])
                sc_i = t["offset_angle_sincos"].cpu().numpy()
            else:
                raise ValueError(
                    "an X^H image needs the PBC heads (model.pbc: true) or known image angles for its "
                    "pseudo boxes"
                )
            v = pseudo_offsets_h(t["heights"].cpu().numpy(), float(t["gsd"]), tan_i, sc_i)
            boxes = pseudo_boxes_h(fb, torch.as_tensor(v, dtype=fb.dtype, device=fb.device), size_hw)
        else:
            boxes = pseudo_boxes_n(fb, n_enlarge, size_hw)
        keep = ((boxes[:, 2:] - boxes[:, :2]) >= 1.0).all(1)
        d = dict(t)
        if not bool(keep.all()):  # degenerate (pseudo) boxes would give infinite regression targets
            n = boxes.shape[0]
            d = {
                k: (v[keep] if k not in PER_IMAGE_KEYS and v.dim() > 0 and v.shape[0] == n else v)
                for k, v in t.items()
            }
            boxes = boxes[keep]
        d["boxes"] = boxes
        d["labels"] = torch.ones((boxes.shape[0],), dtype=torch.int64, device=boxes.device)
        out.append(d)
    return out
