"""``mlsbrn reconstruct IMAGE -o OUT.gpkg [--cityjson OUT.city.json] [--model M.onnx] ...``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import List, Optional

from ..errors import InputError
from ..io_atomic import OutputTransaction, check_outputs
from ..progress import TqdmProgress
from ..regularise import METHODS
from ..tiling import FOOTPRINT_SOURCES
from ..tta import TTA_CHOICES
from ..view import ANGLE_MODES


def _bands(text: Optional[str]) -> Optional[List[int]]:
    if text is None:
        return None
    try:
        bands = [int(b) for b in text.split(",")]
    except ValueError:
        bands = []
    if len(bands) not in (1, 3) or min(bands) < 1:
        raise InputError(f"--bands {text[:40]!r}: give band numbers like 3,2,1 or 1")
    return bands


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "reconstruct",
        help="3D buildings (footprints, roofs, heights) from a georeferenced image",
        description="Detect buildings in IMAGE (any GDAL raster) with an mlsbrn ONNX model and write their "
        "footprints, roofs and heights in the image's map CRS: GeoPackage (-o), CityJSON 2.0 LoD1.2 "
        "(--cityjson), OBJ (--obj).",
    )
    p.add_argument("image", metavar="IMAGE", help="input raster (GeoTIFF or any GDAL format)")
    p.add_argument("-o", "--output", required=True, metavar="OUT.gpkg", help="GeoPackage to write")
    p.add_argument("--cityjson", metavar="OUT.city.json", help="also write CityJSON 2.0 LoD1.2 solids")
    p.add_argument("--obj", metavar="OUT.obj", help="also write a Wavefront OBJ of the solids")
    p.add_argument("--model", metavar="M.onnx", help="model (default: the embedded default model)")
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    p.add_argument("--score-threshold", type=float, help="detection score threshold (default: the model's)")
    p.add_argument("--regularise", choices=METHODS, default="right_angles", help="footprint regularisation")
    p.add_argument(
        "--tolerance", type=float, default=1.0, metavar="M", help="simplification tolerance, metres"
    )
    p.add_argument("--min-area", type=float, default=10.0, metavar="M2", help="smallest footprint kept, m2")
    p.add_argument(
        "--footprint-source",
        choices=FOOTPRINT_SOURCES,
        default=None,
        help="footprint from the ROFE mask (rofe), the roof shifted back by the predicted offset (roof_offset), "
        "or by the offset implied by the predicted height and the image's view angles (roof_height); "
        "default: the one the model names (mlsbrn info: footprint_source)",
    )
    p.add_argument(
        "--angle-mode",
        choices=ANGLE_MODES,
        default="auto",
        help="image angles from the model (predicted), the image metadata, or metadata when present",
    )
    p.add_argument("--off-nadir", type=float, metavar="DEG", help="off-nadir angle at the ground (override)")
    p.add_argument(
        "--azimuth", type=float, metavar="DEG", help="sensor azimuth, bearing ground->sensor (override)"
    )
    p.add_argument("--bands", metavar="R,G,B", help="band numbers to use as red, green, blue (or one band)")
    p.add_argument("--pixel-coords", action="store_true", help="accept an image without georeference")
    p.add_argument("--out-crs", metavar="CRS", help="output CRS, e.g. EPSG:4326 (default: the image's)")
    p.add_argument("--dem", metavar="DEM.tif", help="DEM raster for CityJSON base elevations")
    p.add_argument("--providers", metavar="LIST", help="onnxruntime providers, e.g. cuda,cpu (default cpu)")
    p.add_argument("--threads", type=int, help="onnxruntime intra-op threads")
    p.add_argument(
        "--overlap", type=int, metavar="PX", help="tile overlap in model pixels (default: model's)"
    )
    p.add_argument(
        "--tta",
        type=int,
        choices=TTA_CHOICES,
        metavar="N",
        help="test-time augmentation: run the model on N mirrored/turned copies of each tile and fuse them "
        "(1 = off, 2, 4, 8; N model runs per tile); default: the model's (mlsbrn info: tta)",
    )
    p.add_argument(
        "--max-tiles",
        type=int,
        metavar="N",
        help="most tiles a run may plan (default 5000; mlsbrn info IMAGE shows a run's estimate)",
    )
    p.add_argument(
        "--record-absolute-paths",
        action="store_true",
        help="the GeoPackage's run record names the image and model by absolute paths "
        "(default: relative to the GeoPackage's folder)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..api import DEFAULT_MAX_TILES, DEFAULT_MODEL, reconstruct
    from ..raster import sidecar_path

    outputs = [args.output] + [x for x in (args.cityjson, args.obj) if x]
    inputs = [args.image, sidecar_path(args.image), args.model or DEFAULT_MODEL, args.dem]
    check_outputs(outputs, args.overwrite, inputs)  # fail before any inference
    with TqdmProgress("tiles", unit="tile", disable=bool(args.quiet)) as bar:
        res = reconstruct(
            args.image,
            args.model,
            score_threshold=args.score_threshold,
            regularise=args.regularise,
            tolerance_m=args.tolerance,
            min_area_m2=args.min_area,
            footprint_source=args.footprint_source,
            angle_mode=args.angle_mode,
            off_nadir_deg=args.off_nadir,
            sensor_azimuth_deg=args.azimuth,
            bands=_bands(args.bands),
            pixel_coords=args.pixel_coords,
            out_crs=args.out_crs,
            dem=args.dem,
            providers=args.providers.split(",") if args.providers else None,
            threads=args.threads,
            tile_overlap_px=args.overlap,
            tta=args.tta,
            max_tiles=args.max_tiles if args.max_tiles is not None else DEFAULT_MAX_TILES,
            progress=bar,
        )
    # all outputs or none: each is written to a temporary, and all are renamed into place at the end
    with OutputTransaction(overwrite=args.overwrite) as tx:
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
        f"{res.run['tiles']} tiles, {res.run['timings']['total']:.1f} s)",
        file=sys.stdout,
    )
    return 0
