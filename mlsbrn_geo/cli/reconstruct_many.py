"""``mlsbrn reconstruct-many INPUTS... -o OUT [--workers N | --scheduler tcp://HOST:PORT] [--model M.onnx]``.

Every tile of every input runs as a Dask task (:mod:`mlsbrn_geo.distributed`); the reconstruct options
(flags, defaults, help) come from :mod:`mlsbrn_geo.options`, as for ``mlsbrn reconstruct``.
"""

from __future__ import annotations

import argparse
import sys

from .. import options as reconstruct_options
from ..progress import TqdmProgress

#: The reconstruct options this command takes (all but ``dem``: it writes no CityJSON).
OPTIONS = [n for n in reconstruct_options.OPTION_NAMES if n != "dem"]


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "reconstruct-many",
        help="reconstruct many scenes or a VRT mosaic on Dask (local processes or a cluster), resumable",
        description="Reconstruct every input (GeoTIFFs, VRT mosaics, folders of them) with its tiles as Dask "
        "tasks: one GeoPackage per input in OUT plus OUT/merged.gpkg. A run manifest in OUT records the "
        "finished tiles: the same command again runs only what is missing (needs "
        'pip install "mlsbrn-geo[distributed]").',
    )
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="GeoTIFF, VRT mosaic or folder of them")
    p.add_argument("-o", "--output", required=True, metavar="OUT", help="output folder (created)")
    p.add_argument("--model", metavar="M.onnx", help="model (default: the embedded default model)")
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--workers", type=int, default=2, metavar="N", help="local worker processes (default 2)"
    )
    where.add_argument(
        "--scheduler",
        metavar="tcp://HOST:PORT",
        help="an existing Dask scheduler (`dask scheduler`); image and model paths must be the same on "
        "its workers",
    )
    p.add_argument("--no-merged", action="store_true", help="do not write OUT/merged.gpkg")
    reconstruct_options.add_arguments(p, OPTIONS)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..distributed import reconstruct_many, require_dask

    require_dask()  # the one-line install hint before anything else
    opts = reconstruct_options.from_args(args, OPTIONS)
    try:
        with TqdmProgress("tiles", unit="tile", disable=bool(args.quiet)) as bar:
            res = reconstruct_many(
                args.inputs,
                args.output,
                model=args.model,
                options=opts,
                workers=args.workers,
                scheduler=args.scheduler,
                progress=bar,
                merged=not args.no_merged,
            )
    except KeyboardInterrupt:
        print(
            f"mlsbrn reconstruct-many: interrupted; finished tiles are kept in {args.output}: run the same "
            "command again to resume",
            file=sys.stderr,
        )
        return 130
    merged = f" + {res.merged}" if res.merged else ""
    print(
        f"{res.buildings} buildings from {len(res.outputs)} inputs -> {args.output} ({len(res.outputs)} "
        f"GeoPackages{merged}; {res.tiles_run} of {res.tiles} tiles run now, {res.seconds:.1f} s)"
    )
    return 0
