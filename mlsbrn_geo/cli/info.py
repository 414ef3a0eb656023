"""``mlsbrn info MODEL_OR_IMAGE``: what the tool sees in a model or an image, and what it would do."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any, Dict


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("info", help="describe an mlsbrn ONNX model or an image (and the plan for it)")
    p.add_argument("path", metavar="MODEL_OR_IMAGE", help="an .onnx model or a raster")
    p.add_argument(
        "--model", metavar="M.onnx", help="for an image: plan tiles with this model (default model)"
    )
    p.add_argument("--bands", metavar="R,G,B", help="for an image: band numbers to use")
    p.add_argument("--pixel-coords", action="store_true", help="for an image: accept no georeference")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run)


def _is_onnx(path: Path) -> bool:
    return path.suffix.lower() == ".onnx"


def describe_model(path: Path) -> Dict[str, Any]:
    from ..model import OnnxModel

    m = OnnxModel(path)
    return {"kind": "model", **m.info()}


def describe_image(
    path: Path, model: Any = None, bands: Any = None, pixel_coords: bool = False
) -> Dict[str, Any]:
    from dataclasses import asdict

    from ..api import DEFAULT_MAX_TILES, estimate_work, load_model
    from ..errors import InputError
    from ..raster import RasterSource
    from ..tiling import required_overlap
    from .reconstruct import _bands

    with RasterSource(path, bands=_bands(bands), pixel_coords=pixel_coords) as src:
        out: Dict[str, Any] = {"kind": "image", **asdict(src.info())}
        try:
            m = load_model(model)
        except InputError as exc:
            out["plan"] = f"no plan: {exc}"
            return out
        meta = m.metadata
        ov = required_overlap(meta.max_building_px, meta.tile_size)
        try:
            work = estimate_work(src, meta, ov, int(meta.tta))
        except InputError as exc:
            out["plan"] = f"no plan: {exc}"
            return out
        scale = work.scale
        vm = src.view_metadata()
        out["plan"] = {
            "model": f"{meta.model_name} {meta.model_version}",
            "model_gsd_m": meta.gsd_m,
            "resample_factor": [1.0 / scale[0], 1.0 / scale[1]],
            "tile_size": meta.tile_size,
            "tile_overlap_px": ov,
            "tiles": work.tiles,
            "tta": work.tta,
            "estimate": work.describe(),
            "max_tiles": DEFAULT_MAX_TILES,
            "within_limit": work.tiles <= DEFAULT_MAX_TILES,
            "angles": "metadata (" + vm.source + ")" if vm.complete else "predicted by the model",
        }
        if work.tiles > DEFAULT_MAX_TILES:
            out["plan"]["note"] = f"reconstruct stops unless given --max-tiles {work.tiles}"
    return out


def run(args: argparse.Namespace) -> int:
    p = Path(args.path)
    d = (
        describe_model(p)
        if _is_onnx(p)
        else describe_image(args.path, args.model, args.bands, args.pixel_coords)
    )
    if args.json:
        print(json.dumps(d, indent=2, default=str))
        return 0
    for k, v in d.items():
        if isinstance(v, dict):
            print(f"{k}:")
            for kk, vv in v.items():
                print(f"  {kk}: {json.dumps(vv, default=str) if isinstance(vv, (dict, list)) else vv}")
        else:
            print(f"{k}: {json.dumps(v, default=str) if isinstance(v, list) else v}")
    return 0
