"""Evaluation of a checkpoint or an exported ONNX model with :class:`mlsbrn_geo.evaluate.FootprintEvaluator`.

Per detection with score >= threshold: the footprint probability mask (building-box frame, M x M) is
resized to the box, binarised at 0.5, its largest outer contour becomes a polygon (``buffer(0)``) in tile
pixels; without a learned ROFE head the footprint is the roof polygon shifted by ``-offset``. Both
protocols of the evaluator are reported (``strict``: one-to-one greedy by score, empty images counted;
``reference``: every pair over the IoU threshold counts, images without truth or predictions skipped),
plus offset EPE, height MAE/RMSE, offset-angle MAE (wrap-aware) and off-nadir error (tan).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np
from shapely.geometry import Polygon, box

from mlsbrn_geo.contract import INPUT_NAME, OUTPUT_NAMES, ModelMetadata
from mlsbrn_geo.errors import InputError
from mlsbrn_geo.evaluate import FootprintEvaluator
from mlsbrn_geo.io_atomic import atomic_path
from mlsbrn_geo.view import ViewGeometry, wrap_deg

from .data.sample import Sample


def mask_to_polygon(prob: np.ndarray, box: Sequence[float], threshold: float = 0.5) -> Optional[Polygon]:
    """Box-frame probability mask ``[M, M]`` -> polygon in tile px (largest outer contour), or ``None``."""
    x1, y1, x2, y2 = (float(v) for v in box)
    w, h = x2 - x1, y2 - y1
    if w < 1 or h < 1:
        return None
    up = 4  # contour at 4x sub-pixel resolution
    W, H = max(2, int(np.ceil(w * up))), max(2, int(np.ceil(h * up)))
    big = cv2.resize(np.asarray(prob, np.float32), (W, H), interpolation=cv2.INTER_LINEAR)
    binary = (big >= threshold).astype(np.uint8)
    contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return None
    c = max(contours, key=cv2.contourArea).reshape(-1, 2).astype(np.float64)
    if len(c) < 3:
        return None
    pts = np.stack([x1 + (c[:, 0] + 0.5) * w / W, y1 + (c[:, 1] + 0.5) * h / H], 1)
    poly = Polygon(pts).buffer(0)
    if poly.is_empty:
        return None
    if poly.geom_type != "Polygon":
        poly = max(poly.geoms, key=lambda g: g.area)
    return poly


def view_from_outputs(off_nadir_tan: float, sincos: Sequence[float], gsd_m: float) -> ViewGeometry:
    theta = float(np.degrees(np.arctan(max(float(off_nadir_tan), 0.0))))
    phi = float(wrap_deg(np.degrees(np.arctan2(float(sincos[0]), float(sincos[1])))))
    return ViewGeometry(theta, phi, gsd_m)


def footprints_from_outputs(
    out: Dict[str, np.ndarray], score_threshold: float, mask_threshold: float = 0.5, use_rofe: bool = True
):
    """(polygons, scores, offsets, heights) of the detections over the score threshold."""
    polys, scores, offs, hts = [], [], [], []
    for i in range(len(out["scores"])):
        s = float(out["scores"][i])
        if s < score_threshold:
            continue
        bbox = out["boxes"][i]
        if use_rofe:
            poly = mask_to_polygon(out["footprint_masks"][i, 0], bbox, mask_threshold)
        else:
            roof = mask_to_polygon(out["roof_masks"][i, 0], bbox, mask_threshold)
            poly = None
            if roof is not None:
                from shapely import affinity

                poly = affinity.translate(roof, -float(out["offsets"][i, 0]), -float(out["offsets"][i, 1]))
        if poly is None:
            continue
        polys.append(poly)
        scores.append(s)
        offs.append(out["offsets"][i])
        hts.append(float(out["heights"][i]))
    return polys, scores, np.asarray(offs, np.float64).reshape(-1, 2), np.asarray(hts, np.float64)


class TorchPredictor:
    """Checkpoint -> contract outputs (numpy) for one image ``[H, W, 3]`` uint8."""

    def __init__(
        self, ckpt, device: str = "cpu", tile_size: Optional[int] = None, inference: Optional[Dict] = None
    ) -> None:
        import torch

        from .export import scale_limits_to_tile
        from .train import load_model

        self.torch = torch
        self.model = load_model(ckpt, device, inference)
        self.device = device
        cfg = self.model.cfg_full  # type: ignore[attr-defined]
        self.tile_size = int(tile_size or cfg.data.tile_size)
        # a larger tile than the training tile gets the per-tile limits an export at that tile would have
        scale_limits_to_tile(self.model, (self.tile_size / cfg.data.tile_size) ** 2)
        self.gsd_m = self.model.gsd_m
        self.modules = cfg.model.modules()

    def __call__(self, image: np.ndarray) -> Dict[str, np.ndarray]:
        x = self.torch.from_numpy(image.transpose(2, 0, 1).astype(np.float32))[None].to(self.device)
        with self.torch.no_grad():
            r = self.model(x)[0]
        return {k: v.cpu().numpy() for k, v in r.items()}


class OnnxPredictor:
    """Exported ONNX model -> contract outputs (numpy) for one image ``[H, W, 3]`` uint8."""

    def __init__(self, path) -> None:
        import onnxruntime as ort

        self.session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        meta = ModelMetadata.from_props(self.session.get_modelmeta().custom_metadata_map, source=str(path))
        self.meta = meta
        self.tile_size, self.gsd_m, self.modules = meta.tile_size, meta.gsd_m, dict(meta.modules)

    def __call__(self, image: np.ndarray) -> Dict[str, np.ndarray]:
        x = image.transpose(2, 0, 1).astype(np.float32)[None]
        res = self.session.run(OUTPUT_NAMES, {INPUT_NAME: x})
        return dict(zip(OUTPUT_NAMES, res))


def load_predictor(
    path, device: str = "cpu", tile_size: Optional[int] = None, inference: Optional[Dict] = None
):
    """A checkpoint (``.pt``, run at ``tile_size``, default its training tile, with ``inference`` options)
    or an exported ``.onnx`` (its options were fixed at export)."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"model {p} not found; pass a checkpoint (.pt) or an exported model (.onnx)")
    if p.suffix == ".onnx":
        if inference:
            raise InputError(
                "--inference applies to a checkpoint (.pt); an ONNX model has its options built in"
            )
        return OnnxPredictor(p)
    return TorchPredictor(p, device, tile_size, inference)


def evaluate_samples(
    predictor, samples, score_threshold: float = 0.4, progress: bool = False, min_area: float = 500.0
) -> Dict[str, object]:
    """Run ``predictor`` over ``samples`` (iterable of :class:`Sample`) and pool the metrics."""
    ev = FootprintEvaluator(iou_threshold=0.5, min_area=min_area, score_threshold=score_threshold)
    use_rofe = bool(predictor.modules.get("rofe", True))
    it = samples
    if progress:
        from tqdm import tqdm

        it = tqdm(samples, desc="evaluate", unit="img")
    for s in it:
        s = _fit_tile(s, predictor.tile_size)
        out = predictor(s.image)
        polys, scores, offs, hts = footprints_from_outputs(out, score_threshold, use_rofe=use_rofe)
        tile = box(0, 0, s.image.shape[1], s.image.shape[0])  # truth clipped to the tile, like predictions
        gt_polys = [Polygon(b.footprint).buffer(0).intersection(tile) for b in s.buildings]
        gt_off = np.array([b.offset_px if b.offset_px is not None else (np.nan, np.nan) for b in s.buildings])
        gt_h = np.array([b.height_m if b.height_m is not None else np.nan for b in s.buildings])
        theta, phi = s.image_angles()
        gt_view = ViewGeometry(theta, phi, s.gsd_m) if theta is not None else None
        pred_view = None
        if predictor.modules.get("pbc", False):
            pred_view = view_from_outputs(out["off_nadir_tan"][0], out["offset_angle_sincos"], s.gsd_m)
        ev.add_image(
            polys,
            scores,
            gt_polys,
            pred_offsets=offs if predictor.modules.get("offset", True) and s.has_offsets else None,
            gt_offsets=gt_off.reshape(-1, 2) if s.has_offsets else None,
            pred_heights=hts if predictor.modules.get("height", False) and s.has_heights else None,
            gt_heights=gt_h if s.has_heights else None,
            pred_view=pred_view if gt_view is not None else None,
            gt_view=gt_view,
        )
    summary = ev.summary()
    summary["protocols"] = {
        "strict": "one-to-one matching greedy by score, every image counted",
        "reference": "every prediction/truth pair over the IoU threshold is a TP; images without truth or "
        "predictions skipped (as the MLS-BRN reference code)",
    }
    return summary


def _fit_tile(s: Sample, tile: int) -> Sample:
    h, w = s.image.shape[:2]
    if (h, w) == (tile, tile):
        return s
    if h > tile or w > tile:
        raise InputError(f"image {s.name} is {w}x{h} px, larger than the model tile {tile}; tile it first")
    img = np.zeros((tile, tile, 3), np.uint8)
    img[:h, :w] = s.image[..., :3]
    return s.copy(image=img)


def evaluate_model(
    model_path,
    data: Optional[str] = None,
    images: Optional[str] = None,
    n_synthetic: int = 20,
    seed: int = 12345,
    tile_size: Optional[int] = None,
    score_threshold: float = 0.4,
    device: str = "cpu",
    json_out: Optional[str] = None,
    overwrite: bool = False,
    progress: bool = True,
    styles: Sequence[str] = ("suburb", "midrise"),
    off_nadir_deg: Tuple[float, float] = (10.0, 35.0),
    inference: Optional[Dict] = None,
) -> Dict[str, object]:
    """Evaluate on a COCO file (``data``) or on ``n_synthetic`` generated test scenes (seed ``seed``).

    ``tile_size`` is the synthetic scene side (px) and, for a checkpoint, the tile it runs at; an ONNX
    model runs at its exported tile (smaller scenes are padded).
    """
    if json_out:
        from mlsbrn_geo.io_atomic import check_writable

        check_writable(json_out, overwrite)
    pred = load_predictor(model_path, device, tile_size, inference)
    if data:
        from .data.coco import CocoBuildings

        ds = CocoBuildings(data, images, default_gsd_m=pred.gsd_m)
        samples: List = [ds[i] for i in range(len(ds))]
        source = str(data)
    else:
        from .data.synthetic import SyntheticSource

        src = SyntheticSource(
            tile_size or pred.tile_size, seed, styles, gsd_m=pred.gsd_m, off_nadir_deg=off_nadir_deg
        )
        samples = [src(i) for i in range(n_synthetic)]
        source = (
            f"synthetic test split (seed {seed}, {n_synthetic} images, styles {','.join(styles)}, "
            f"off-nadir {off_nadir_deg[0]:g}-{off_nadir_deg[1]:g} deg)"
        )
    summary = evaluate_samples(pred, samples, score_threshold, progress)
    summary["model"] = str(model_path)
    summary["data"] = source
    if json_out:
        with atomic_path(json_out, overwrite=overwrite) as tmp:
            tmp.write_text(json.dumps(summary, indent=2))
    return summary
