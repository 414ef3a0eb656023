"""``mlsbrn prepare``: an image and its footprint layer -> a multi-level COCO training dataset."""

from __future__ import annotations

import argparse

from ..progress import TqdmProgress


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "prepare",
        help="turn an image and its footprint layer (heights, storeys, roofs) into a training dataset",
        description=(
            "Cut IMAGE into model tiles (as inference does) and write its buildings as a BONAI-format COCO "
            "dataset for `mlsbrn-train finetune`: DATASET/images/*.tif, DATASET/train.json, DATASET/val.json, "
            "DATASET/dataset.json. Each building gets the supervision level its attributes support: "
            "footprint only (X^N), + height (X^H), + roof offset (X^OH: from --roofs, or from the height "
            "and the image's view angles, or with --offsets-from-image from the image itself)."
        ),
    )
    p.add_argument("image", metavar="IMAGE", help="any GDAL raster with a CRS and a geotransform")
    p.add_argument(
        "--footprints",
        required=True,
        metavar="LAYER",
        help="footprint polygons (GPKG, GeoJSON, Shapefile, ...)",
    )
    p.add_argument("--layer", metavar="NAME", help="layer of a multi-layer footprint file")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--height-field", metavar="F", help="numeric field of building heights, metres")
    g.add_argument(
        "--levels-field", metavar="F", help="numeric field of storey counts (e.g. building:levels)"
    )
    p.add_argument(
        "--storey-m", type=float, default=3.0, metavar="M", help="metres per storey with --levels-field (3.0)"
    )
    p.add_argument(
        "--roofs", metavar="LAYER", help="roof polygons; each goes to the footprint it overlaps most"
    )
    p.add_argument("--roofs-layer", metavar="NAME", help="layer of a multi-layer roof file")
    p.add_argument(
        "--no-view-offsets",
        action="store_true",
        help="do not derive roof offsets from heights and the image's view angles (heights stay X^H)",
    )
    p.add_argument(
        "--offsets-from-image",
        action="store_true",
        help=(
            "find each roof in the image itself (the footprint moved along the view onto the roof's edges; "
            "needs the image's view angles): footprints alone become X^OH with estimated offsets and "
            "heights; footprints whose roof is not found become ignore regions"
        ),
    )
    p.add_argument(
        "--val-fraction",
        type=float,
        default=0.1,
        help="share of the tiles in the validation strip, 0..0.5 (default 0.1)",
    )
    p.add_argument(
        "--model", metavar="M.onnx", help="model whose tiling is used (default: the embedded default)"
    )
    p.add_argument(
        "--tile-size", type=int, metavar="PX", help="tile side, model pixels (default: the model's)"
    )
    p.add_argument("--gsd", type=float, metavar="M", help="tile GSD, metres per pixel (default: the model's)")
    p.add_argument(
        "--overlap", type=int, metavar="PX", help="tile overlap, model pixels (default: the model's)"
    )
    p.add_argument("--bands", metavar="R,G,B", help="band numbers to use as red, green, blue (or one band)")
    p.add_argument("-o", "--output", required=True, metavar="DATASET", help="output folder (must not exist)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..prepare import prepare_dataset
    from .reconstruct import _bands

    with TqdmProgress("tiles", unit="tile", disable=bool(args.quiet)) as bar:
        rep = prepare_dataset(
            args.image,
            args.footprints,
            args.output,
            layer=args.layer,
            height_field=args.height_field,
            levels_field=args.levels_field,
            storey_m=args.storey_m,
            roofs=args.roofs,
            roofs_layer=args.roofs_layer,
            val_fraction=args.val_fraction,
            model=args.model,
            tile_size=args.tile_size,
            gsd_m=args.gsd,
            overlap_px=args.overlap,
            bands=_bands(args.bands),
            use_view=not args.no_view_offsets,
            offsets_from_image=args.offsets_from_image,
            overwrite=args.overwrite,
            progress=bar,
        )
    print(rep.summary())
    for w in rep.warnings:
        print(f"note: {w}")
    return 0
