"""``mlsbrn reconstruct IMAGE -o OUT.gpkg|OUT.parquet [--cityjson OUT.city.json] [--model M.onnx] ...``.

The options (flags, choices, defaults, help) come from :mod:`mlsbrn_geo.options`; this module adds the
inputs and outputs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import List, Optional

from .. import options as reconstruct_options
from ..io_atomic import OutputTransaction, check_outputs
from ..progress import TqdmProgress
from ..writers.parquet import is_parquet, require_pyarrow


def _bands(text: Optional[str]) -> Optional[List[int]]:
    """``--bands`` text -> band numbers (``None`` stays ``None``)."""
    return None if text is None else reconstruct_options.parse_bands(text)


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "reconstruct",
        help="3D buildings (footprints, roofs, heights) from a georeferenced image",
        description="Detect buildings in IMAGE (any GDAL raster) with an mlsbrn ONNX model and write their "
        "footprints, roofs and heights in the image's map CRS: GeoPackage or GeoParquet (-o), CityJSON 2.0 "
        "LoD1.2 (--cityjson), OBJ (--obj).",
    )
    p.add_argument("image", metavar="IMAGE", help="input raster (GeoTIFF or any GDAL format)")
    p.add_argument(
        "-o",
        "--output",
        required=True,
        metavar="OUT.gpkg",
        help="GeoPackage to write (layers buildings, roofs and the run record); OUT.parquet: GeoParquet of "
        "the buildings (needs pyarrow)",
    )
    p.add_argument("--cityjson", metavar="OUT.city.json", help="also write CityJSON 2.0 LoD1.2 solids")
    p.add_argument("--obj", metavar="OUT.obj", help="also write a Wavefront OBJ of the solids")
    p.add_argument("--model", metavar="M.onnx", help="model (default: the embedded default model)")
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    reconstruct_options.add_arguments(p)
    p.add_argument(
        "--record-absolute-paths",
        action="store_true",
        help="the GeoPackage's run record names the image and model by absolute paths "
        "(default: relative to the GeoPackage's folder)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..api import DEFAULT_MODEL, reconstruct
    from ..raster import sidecar_path

    outputs = [args.output] + [x for x in (args.cityjson, args.obj) if x]
    inputs = [args.image, sidecar_path(args.image), args.model or DEFAULT_MODEL, args.dem]
    check_outputs(outputs, args.overwrite, inputs)  # fail before any inference
    parquet = is_parquet(args.output)
    if parquet:
        require_pyarrow(args.output)
    opts = reconstruct_options.from_args(args)
    with TqdmProgress("tiles", unit="tile", disable=bool(args.quiet)) as bar:
        res = reconstruct(args.image, args.model, options=opts, progress=bar)
    # all outputs or none: each is written to a temporary, and all are renamed into place at the end
    with OutputTransaction(overwrite=args.overwrite) as tx:
        if parquet:
            res.to_parquet(args.output, overwrite=args.overwrite)
        else:
            res.to_gpkg(args.output, overwrite=args.overwrite, absolute_paths=args.record_absolute_paths)
        if args.cityjson:
            res.to_cityjson(args.cityjson, overwrite=args.overwrite)
        if args.obj:
            res.to_obj(args.obj, overwrite=args.overwrite)
    written: List[Path] = [p for p in tx.committed if p.is_file()]
    v = res.view
    print(
        f"{len(res.buildings)} buildings -> {', '.join(str(w) for w in written)} "
        f"(angles {res.angle_source}: off-nadir {v.off_nadir_deg:.1f} deg, offset angle {v.offset_angle_deg:.1f} deg; "
        f"{res.run['tiles']} tiles, {res.run['timings']['total']:.1f} s on {res.run['execution_provider']})",
        file=sys.stdout,
    )
    return 0
