"""Hand-drawn toy scenes for tests (independent of the core generator): flat-roofed boxes seen off-nadir."""

from __future__ import annotations

import cv2
import numpy as np
from mlsbrn_train.data.sample import BuildingSample, Sample
from shapely.geometry import Polygon

from mlsbrn_geo.view import ViewGeometry


def toy_sample(
    seed: int = 0,
    size: int = 128,
    n: int = 3,
    gsd_m: float = 0.6,
    off_nadir_deg: float = 25.0,
    offset_angle_deg: float = 60.0,
    side: tuple = (26, 40),
) -> Sample:
    """``n`` non-overlapping rectangles on a grid; roof = footprint + offset from the view (eq. 1)."""
    rng = np.random.default_rng(seed)
    view = ViewGeometry(off_nadir_deg, offset_angle_deg, gsd_m)
    img = np.full((size, size, 3), (70, 90, 60), np.uint8)
    img = np.clip(img + rng.normal(0, 4, img.shape), 0, 255).astype(np.uint8)
    cells = int(np.ceil(np.sqrt(n)))
    cell = size / cells
    buildings = []
    for k in range(n):
        cx, cy = (k % cells + 0.5) * cell, (k // cells + 0.5) * cell
        w, h = rng.uniform(*side), rng.uniform(*side)
        height = float(rng.uniform(6, 16))
        off = view.offset_px(height)
        cx, cy = cx - off[0] / 2, cy - off[1] / 2
        foot = np.array(
            [
                [cx - w / 2, cy - h / 2],
                [cx + w / 2, cy - h / 2],
                [cx + w / 2, cy + h / 2],
                [cx - w / 2, cy + h / 2],
            ]
        )
        roof = foot + off[None]
        # walls: the hull of footprint and roof, darker; then the roof on top
        hull = cv2.convexHull(np.concatenate([foot, roof]).astype(np.float32)).reshape(-1, 2)
        cv2.fillPoly(img, [np.round(hull * 16 - 8).astype(np.int32)], (110, 100, 95), shift=4)
        cv2.fillPoly(img, [np.round(roof * 16 - 8).astype(np.int32)], (200, 190, 180), shift=4)
        buildings.append(
            BuildingSample(footprint=foot, roof=roof, offset_px=np.asarray(off), height_m=height)
        )
    return Sample(
        image=img,
        buildings=buildings,
        gsd_m=gsd_m,
        has_offsets=True,
        has_heights=True,
        off_nadir_deg=off_nadir_deg,
        offset_angle_deg=offset_angle_deg,
        name=f"toy-{seed}",
    )


def with_level(s: Sample, level: str) -> Sample:
    """Drop annotation fields to make an X^H or X^N sample."""
    if level == "OH":
        return s
    bs = [
        BuildingSample(footprint=b.footprint, height_m=b.height_m if level == "H" else None)
        for b in s.buildings
    ]
    return s.copy(
        buildings=bs, has_offsets=False, has_heights=level == "H", off_nadir_deg=None, offset_angle_deg=None
    )


def write_bonai(tmp_path, samples, name="ann.json", with_gsd=True, nan_height_first=False, crowd_extra=False):
    """Write samples as a BONAI-format COCO file (+ PNG images); returns the JSON path."""
    import json
    from pathlib import Path

    root = Path(tmp_path)
    (root / "images").mkdir(parents=True, exist_ok=True)
    images, anns = [], []
    aid = 1
    for i, s in enumerate(samples):
        fn = f"img_{i:03d}.png"
        cv2.imwrite(str(root / "images" / fn), cv2.cvtColor(s.image, cv2.COLOR_RGB2BGR))
        rec = {"id": i + 1, "file_name": fn, "height": s.image.shape[0], "width": s.image.shape[1]}
        if with_gsd:
            rec["gsd_m"] = s.gsd_m
        images.append(rec)
        for j, b in enumerate(s.buildings):
            roof = np.asarray(b.roof)
            foot = np.asarray(b.footprint)

            def xywh(p):
                return [
                    float(p[:, 0].min()),
                    float(p[:, 1].min()),
                    float(np.ptp(p[:, 0])),
                    float(np.ptp(p[:, 1])),
                ]

            both = np.concatenate([roof, foot])
            h = float("nan") if (nan_height_first and j == 0) else b.height_m
            anns.append(
                {
                    "id": aid,
                    "image_id": i + 1,
                    "category_id": 1,
                    "segmentation": [roof.reshape(-1).tolist()],
                    "roof_mask": roof.reshape(-1).tolist(),
                    "footprint_mask": foot.reshape(-1).tolist(),
                    "bbox": xywh(roof),
                    "roof_bbox": xywh(roof),
                    "footprint_bbox": xywh(foot),
                    "building_bbox": xywh(both),
                    "offset": [float(b.offset_px[0]), float(b.offset_px[1])],
                    "building_height": h,
                    "iscrowd": 0,
                    "ignore_flag": 0,
                    "area": float(Polygon(roof).area),
                }
            )
            aid += 1
        if crowd_extra:
            anns.append(
                {
                    "id": aid,
                    "image_id": i + 1,
                    "category_id": 1,
                    "segmentation": [[0, 0, 9, 0, 9, 9, 0, 9]],
                    "iscrowd": 1,
                    "offset": [0, 0],
                    "building_height": 3.0,
                }
            )
            aid += 1
    p = root / name
    # NaN is written as the bare token NaN (as Python's json and BONAI's files do)
    p.write_text(
        json.dumps({"images": images, "annotations": anns, "categories": [{"id": 1, "name": "building"}]})
    )
    return p


def tiny_model_with_distinct_norms(seed: int):
    """The packaged ``tiny`` config's network (eval mode), its GroupNorm weights drawn from U(0.5, 1.5) and
    biases from U(-0.3, 0.3) (1 / 0 at init), so that a norm mixed up with another shows; and its config."""
    import torch
    from mlsbrn_train.config import load_config, packaged_config
    from mlsbrn_train.model.mlsbrn import build_model

    cfg = load_config(packaged_config("tiny"))
    torch.manual_seed(seed)
    model = build_model(cfg.model, gsd_m=cfg.data.gsd_m).eval()
    with torch.no_grad():
        for mod in model.modules():
            if isinstance(mod, torch.nn.GroupNorm):
                mod.weight.uniform_(0.5, 1.5)
                mod.bias.uniform_(-0.3, 0.3)
    return model, cfg
