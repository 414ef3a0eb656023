"""Sample -> (image tensor, target dict) for :class:`mlsbrn_train.model.MLSBRN`."""

from __future__ import annotations

from typing import Dict, List, Tuple

import numpy as np
import torch
from affine import Affine
from rasterio import features
from shapely.geometry import Polygon

from ..levels import LEVEL_INDEX
from .sample import Sample


def rasterize(poly: np.ndarray, size_hw: Tuple[int, int]) -> np.ndarray:
    """Polygon ``[V, 2]`` (continuous px, corner origin) -> uint8 mask; a pixel is in when its centre is."""
    h, w = size_hw
    if poly is None or len(poly) < 3:
        return np.zeros((h, w), np.uint8)
    geom = Polygon(np.asarray(poly, np.float64)).buffer(0)
    if geom.is_empty:
        return np.zeros((h, w), np.uint8)
    return features.rasterize(
        [(geom, 1)], out_shape=(h, w), transform=Affine.identity(), fill=0, dtype="uint8"
    )


def poly_box(poly: np.ndarray) -> np.ndarray:
    p = np.asarray(poly, np.float64)
    return np.array([p[:, 0].min(), p[:, 1].min(), p[:, 0].max(), p[:, 1].max()])


MIN_BOX_PX = 1.0


def _inside(poly, w: int, h: int) -> bool:
    """Whether the polygon's box, clipped to the tile, is at least ``MIN_BOX_PX`` wide and high."""
    b = poly_box(poly)
    return min(b[2], w) - max(b[0], 0) >= MIN_BOX_PX and min(b[3], h) - max(b[1], 0) >= MIN_BOX_PX


def ignore_boxes(regions, w: int, h: int) -> np.ndarray:
    """Boxes ``[M, 4]`` float32 of the ignore regions, clipped to the tile; empty ones dropped."""
    out = []
    for r in regions:
        b = poly_box(r)
        b[0::2] = np.clip(b[0::2], 0, w)
        b[1::2] = np.clip(b[1::2], 0, h)
        if b[2] - b[0] >= MIN_BOX_PX and b[3] - b[1] >= MIN_BOX_PX:
            out.append(b)
    return np.array(out, np.float32).reshape(-1, 4)


def to_targets(sample: Sample) -> Tuple[torch.Tensor, Dict[str, torch.Tensor]]:
    """Image ``[3, H, W]`` float 0..255 and the target dict documented in :mod:`mlsbrn_train.model.mlsbrn`.

    Buildings whose footprint lies (almost) outside the tile are dropped: a degenerate box would give
    infinite box-regression targets.
    """
    img = np.ascontiguousarray(sample.image[..., :3])
    h, w = img.shape[:2]
    sample = sample.copy(buildings=[b for b in sample.buildings if _inside(b.footprint, w, h)])
    n = len(sample.buildings)
    fboxes, bboxes, roofs, foots, offs, hts = [], [], [], [], [], []
    for b in sample.buildings:
        fb = poly_box(b.footprint)
        roof = b.roof
        if roof is None and b.offset_px is not None:
            roof = np.asarray(b.footprint) + np.asarray(b.offset_px)[None]
        rb = poly_box(roof) if roof is not None else fb
        fboxes.append(fb)
        bb = np.concatenate([np.minimum(fb[:2], rb[:2]), np.maximum(fb[2:], rb[2:])])
        bb[0::2] = np.clip(bb[0::2], 0, w)
        bb[1::2] = np.clip(bb[1::2], 0, h)
        bboxes.append(bb)
        foots.append(rasterize(b.footprint, (h, w)))
        roofs.append(rasterize(roof, (h, w)) if roof is not None else np.zeros((h, w), np.uint8))
        offs.append(b.offset_px if b.offset_px is not None else np.zeros(2))
        hts.append(b.height_m if b.height_m is not None else 0.0)
    fbox = np.array(fboxes, np.float32).reshape(n, 4)
    fbox[:, 0::2] = np.clip(fbox[:, 0::2], 0, w)
    fbox[:, 1::2] = np.clip(fbox[:, 1::2], 0, h)
    theta, phi = sample.image_angles()
    valid = theta is not None
    target = {
        "footprint_boxes": torch.from_numpy(fbox),
        "building_boxes": torch.from_numpy(np.array(bboxes, np.float32).reshape(n, 4)),
        "roof_masks": torch.from_numpy(np.array(roofs, np.uint8).reshape(n, h, w)),
        "footprint_masks": torch.from_numpy(np.array(foots, np.uint8).reshape(n, h, w)),
        "offsets": torch.from_numpy(np.array(offs, np.float32).reshape(n, 2)),
        "heights": torch.from_numpy(np.array(hts, np.float32).reshape(n)),
        "level": torch.tensor(LEVEL_INDEX[sample.level], dtype=torch.int64),
        "gsd": torch.tensor(float(sample.gsd_m), dtype=torch.float32),
        "off_nadir_tan": torch.tensor(
            float(np.tan(np.radians(theta))) if valid else 0.0, dtype=torch.float32
        ),
        "offset_angle_sincos": torch.tensor(
            [float(np.sin(np.radians(phi))), float(np.cos(np.radians(phi)))] if valid else [0.0, 0.0],
            dtype=torch.float32,
        ),
        "view_valid": torch.tensor(bool(valid)),
        "ignore_boxes": torch.from_numpy(ignore_boxes(sample.ignore_regions, w, h)),
    }
    image = torch.from_numpy(img.transpose(2, 0, 1).astype(np.float32))
    return image, target


def collate(batch: List[Tuple[torch.Tensor, Dict[str, torch.Tensor]]]):
    """Stack images (same tile size) and keep targets as a list."""
    images = torch.stack([b[0] for b in batch])
    return images, [b[1] for b in batch]
