"""``mlsbrn synth``: render a synthetic off-nadir scene (or a tiled dataset) with exact ground truth."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..progress import TqdmProgress


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "synth",
        help="generate a synthetic off-nadir city scene (GeoTIFF + truth GeoPackage + COCO JSON + preview)",
        description=(
            "Render a procedural off-nadir city with exact per-building ground truth. Writes OUT_DIR/image.tif, "
            "OUT_DIR/truth.gpkg, OUT_DIR/annotations.json and OUT_DIR/preview.png; with --tiles N writes "
            "OUT_DIR/images/*.tif and one OUT_DIR/annotations.json instead. Angles in degrees."
        ),
    )
    p.add_argument("out_dir", metavar="OUT_DIR", type=Path, help="output folder (created if missing)")
    p.add_argument("--size", type=int, default=1024, help="image side in pixels (default 1024)")
    p.add_argument("--height", type=int, default=None, help="image height if not square (default: --size)")
    p.add_argument("--seed", type=int, default=0, help="random seed; the same seed gives identical files")
    p.add_argument(
        "--style",
        default=None,
        help="suburb, midrise, highrise or mixed (default midrise; "
        "with --tiles: all styles, or a comma-separated list)",
    )
    p.add_argument(
        "--gsd",
        type=str,
        default=None,
        help="metres per pixel, 0.3..1.0 (default 0.5; with --tiles a range LO,HI, default 0.3,1.0)",
    )
    p.add_argument(
        "--off-nadir",
        type=str,
        default=None,
        help="off-nadir angle at the ground, 0..45 (default 20; with --tiles a range LO,HI, default 0,45)",
    )
    p.add_argument(
        "--offset-angle",
        type=float,
        default=None,
        help="image direction of roof-footprint offsets (0 = +x, 90 = +y); default random from the seed",
    )
    p.add_argument("--sun-azimuth", type=float, default=None, help="sun bearing from north; default random")
    p.add_argument("--sun-elevation", type=float, default=None, help="sun elevation 25..85; default random")
    p.add_argument("--bands", choices=["rgb", "pan"], default="rgb", help="3-band RGB or 1-band panchromatic")
    p.add_argument("--dtype", choices=["uint8", "uint16"], default="uint8", help="uint8 or uint16 (11-bit)")
    p.add_argument(
        "--crs", default="EPSG:32650", help="UTM zone, EPSG:326xx or EPSG:327xx (default EPSG:32650)"
    )
    p.add_argument("--tiles", type=int, default=0, metavar="N", help="dataset mode: write N tiles of --size")
    p.add_argument("--block", type=int, default=2048, help="block size of the windowed path for large scenes")
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def number_or_range(text: str, name: str):
    """``"V"`` -> V, ``"LO,HI"`` -> (LO, HI) for the option ``name``; anything else is an InputError."""
    from ..errors import InputError

    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise InputError(f"{name}={text!r} is not a number or a LO,HI range") from None
    if len(vals) == 1:
        return vals[0]
    if len(vals) == 2:
        return (vals[0], vals[1])
    raise InputError(f"{name}={text!r}; give one number or LO,HI")


def run(args: argparse.Namespace) -> int:
    from ..errors import InputError
    from ..synthetic import SceneSpec, write_dataset, write_scene_from_spec

    size = (args.height or args.size, args.size)
    if args.tiles:
        ranges = {"bands": args.bands, "dtype": args.dtype, "crs": args.crs}
        if args.style:
            styles = [s.strip() for s in args.style.split(",")]
            ranges["style"] = styles if len(styles) > 1 else styles[0]
        if args.gsd:
            ranges["gsd_m"] = number_or_range(args.gsd, "--gsd")
        if args.off_nadir:
            ranges["off_nadir_deg"] = number_or_range(args.off_nadir, "--off-nadir")
        for name, val in (
            ("offset_angle_deg", args.offset_angle),
            ("sun_azimuth_deg", args.sun_azimuth),
            ("sun_elevation_deg", args.sun_elevation),
        ):
            if val is not None:
                ranges[name] = val
        with TqdmProgress("synth tiles", unit="tile", disable=args.quiet or None) as bar:
            paths = write_dataset(
                args.out_dir,
                args.tiles,
                size=size,
                seed=args.seed,
                overwrite=args.overwrite,
                progress=bar,
                **ranges,
            )
        print(f"wrote {args.tiles} tiles to {paths['images']} and {paths['annotations']}", file=sys.stderr)
        return 0
    gsd = number_or_range(args.gsd, "--gsd") if args.gsd else 0.5
    off = number_or_range(args.off_nadir, "--off-nadir") if args.off_nadir else 20.0
    if isinstance(gsd, tuple) or isinstance(off, tuple):
        raise InputError("--gsd / --off-nadir ranges are for --tiles; give one number for a single scene")
    spec = SceneSpec(
        size=size,
        seed=args.seed,
        style=args.style or "midrise",
        gsd_m=gsd,
        off_nadir_deg=off,
        offset_angle_deg=args.offset_angle,
        sun_azimuth_deg=args.sun_azimuth,
        sun_elevation_deg=args.sun_elevation,
        bands=args.bands,
        dtype=args.dtype,
        crs=args.crs,
    )
    with TqdmProgress("synth", unit="step", disable=args.quiet or None) as bar:
        paths = write_scene_from_spec(
            spec, args.out_dir, overwrite=args.overwrite, block=args.block, progress=bar
        )
    print("wrote " + ", ".join(str(p) for p in paths.values()), file=sys.stderr)
    return 0
