"""Supervision-level splits of a fully annotated BONAI-format COCO file (BN_30/70 and 30/30/40 mixes).

A seeded random subset of images keeps its offsets (X^OH); for X^H images ``offset`` and the roof
fields (``roof_mask``, ``roof_bbox``, ``building_bbox``) are dropped and ``segmentation`` / ``bbox`` become
the footprint; X^N images also lose ``building_height``. ``keep`` drops the images (and their
annotations) of the other levels, e.g. ``keep=("OH",)`` gives the X^OH-only subset that LOFT-FOA trains on.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any, Dict, Optional, Sequence, Union

import numpy as np

from mlsbrn_geo.errors import InputError
from mlsbrn_geo.io_atomic import atomic_path

from .coco import _poly, boxes_xywh

ROOF_FIELDS = ("roof_mask", "roof_bbox", "building_bbox")


def _to_footprint_only(ann: Dict[str, Any]) -> Dict[str, Any]:
    a = copy.deepcopy(ann)
    foot = _poly(a.get("footprint_mask"))
    if foot is None:
        roof = _poly(a.get("roof_mask")) if a.get("roof_mask") is not None else _poly(a.get("segmentation"))
        if roof is None or a.get("offset") is None:
            raise InputError(f"annotation {a.get('id')} has neither footprint_mask nor roof + offset")
        foot = roof - np.asarray(a["offset"], np.float64)[None]
        a["footprint_mask"] = foot.reshape(-1).tolist()
    a["segmentation"] = [foot.reshape(-1).tolist()]
    a["bbox"] = boxes_xywh(foot)
    a["footprint_bbox"] = a["bbox"]
    for k in ("offset",) + ROOF_FIELDS:
        a.pop(k, None)
    return a


def split_levels(
    coco: Dict[str, Any],
    fractions: Sequence[float],
    seed: int = 0,
    keep: Optional[Sequence[str]] = None,
) -> Dict[str, Any]:
    """Return a copy of ``coco`` whose images are X^OH / X^H / X^N in the given fractions.

    ``fractions``: ``(oh, h)`` (e.g. 0.3, 0.7) or ``(oh, h, n)`` (e.g. 0.3, 0.3, 0.4); they must sum to 1.
    The image record gets ``supervision_level``. ``keep``: levels to keep (default all); the level of an
    image does not depend on ``keep``, so the kept images are exactly those of the full split.
    """
    fr = [float(f) for f in fractions]
    if len(fr) == 2:
        fr.append(0.0)
    if len(fr) != 3 or any(f < 0 for f in fr) or abs(sum(fr) - 1.0) > 1e-6:
        raise InputError(f"fractions {list(fractions)} must be 2 or 3 non-negative numbers summing to 1")
    kept = set(keep) if keep is not None else {"OH", "H", "N"}
    if not kept or kept - {"OH", "H", "N"}:
        raise InputError(f"keep {list(keep or [])}: give one or more of OH, H, N")
    images = sorted(coco["images"], key=lambda r: r["id"])
    n = len(images)
    order = np.random.default_rng(seed).permutation(n)
    n_oh = int(round(fr[0] * n))
    n_h = int(round(fr[1] * n)) if fr[2] > 0 else n - n_oh
    level = {}
    for rank, idx in enumerate(order):
        level[images[idx]["id"]] = "OH" if rank < n_oh else ("H" if rank < n_oh + n_h else "N")
    out = {k: copy.deepcopy(v) for k, v in coco.items() if k not in ("images", "annotations")}
    out["images"] = []
    for rec in coco["images"]:
        if level[rec["id"]] not in kept:
            continue
        r = dict(rec)
        r["supervision_level"] = level[rec["id"]]
        out["images"].append(r)
    anns = []
    for a in coco["annotations"]:
        lev = level[a["image_id"]]
        if lev not in kept:
            continue
        if lev == "OH":
            anns.append(copy.deepcopy(a))
            continue
        b = _to_footprint_only(a)
        if lev == "N":
            b.pop("building_height", None)
        anns.append(b)
    out["annotations"] = anns
    return out


def split_file(
    src: Union[str, Path],
    dst: Union[str, Path],
    fractions: Sequence[float],
    seed: int = 0,
    overwrite: bool = False,
    keep: Optional[Sequence[str]] = None,
) -> Dict[str, int]:
    """Read ``src``, write the split to ``dst`` atomically; return the count of written images per level."""
    try:
        coco = json.loads(Path(src).read_text())
    except FileNotFoundError:
        raise InputError(f"annotation file {src} not found") from None
    out = split_levels(coco, fractions, seed, keep)
    with atomic_path(dst, overwrite=overwrite) as tmp:
        tmp.write_text(json.dumps(out))
    counts: Dict[str, int] = {"OH": 0, "H": 0, "N": 0}
    for r in out["images"]:
        counts[r["supervision_level"]] += 1
    return counts
