"""``mlsbrn info MODEL_OR_IMAGE``: what the tool sees in a model or an image, and what it would do."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any, Dict, Optional

from .. import options

#: The options of ``mlsbrn reconstruct`` that change the plan ``mlsbrn info IMAGE`` shows.
PLAN_OPTIONS = ("bands", "pixel_coords", "tile_overlap_px", "tta", "max_tiles")


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("info", help="describe an mlsbrn ONNX model or an image (and the plan for it)")
    p.add_argument("path", metavar="MODEL_OR_IMAGE", help="an .onnx model or a raster")
    p.add_argument(
        "--model", metavar="M.onnx", help="for an image: plan tiles with this model (default model)"
    )
    options.add_arguments(p, PLAN_OPTIONS)
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run)


def _is_onnx(path: Path) -> bool:
    return path.suffix.lower() == ".onnx"


def describe_model(path: Path) -> Dict[str, Any]:
    from ..model import OnnxModel

    m = OnnxModel(path)
    return {"kind": "model", **m.info()}


def describe_image(
    path: Path,
    model: Any = None,
    bands: Any = None,
    pixel_coords: bool = False,
    plan_options: Optional[options.ReconstructOptions] = None,
) -> Dict[str, Any]:
    """What the tool sees in an image and the plan a run with ``plan_options`` would follow."""
    from dataclasses import asdict

    from ..api import load_model
    from ..errors import InputError
    from ..pipeline import estimate
    from ..raster import RasterSource

    opts = plan_options or options.ReconstructOptions()
    band_list = options.parse_bands(bands) if isinstance(bands, str) else bands
    with RasterSource(path, bands=band_list, pixel_coords=pixel_coords) as src:
        out: Dict[str, Any] = {"kind": "image", **asdict(src.info())}
        try:
            meta = load_model(model).metadata
            ov, work = estimate(src, meta, opts)
        except InputError as exc:
            out["plan"] = f"no plan: {exc}"
            return out
        scale, limit = work.scale, opts.max_tiles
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
            "max_tiles": limit,
            "within_limit": limit is None or work.tiles <= limit,
            "angles": "metadata (" + vm.source + ")" if vm.complete else "predicted by the model",
        }
        if limit is not None and work.tiles > limit:
            out["plan"]["note"] = f"reconstruct stops unless given --max-tiles {work.tiles}"
    return out


def _describe_image_of(args: argparse.Namespace) -> Dict[str, Any]:
    opts = options.from_args(args, PLAN_OPTIONS).validate()
    return describe_image(args.path, args.model, opts.bands, opts.pixel_coords, opts)


def run(args: argparse.Namespace) -> int:
    p = Path(args.path)
    d = describe_model(p) if _is_onnx(p) else _describe_image_of(args)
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
