"""Accuracy of a model through the core pipeline on held-out generated scenes (:mod:`mlsbrn_geo.heldout`).

Scenes are rendered with seeds never used in training (training tiles use seeds from 1000 on; these start
at 900000), for every city style and off-nadir angles in 5-40 deg; each is written as a GeoTIFF, run
through ``mlsbrn_geo.api.reconstruct`` exactly as a user would, and compared in map coordinates with its
truth: strict and reference F1/P/R at IoU 0.5, offset EPE (px), height MAE/RMSE (m), offset-angle MAE
(deg) and off-nadir error (tan), and where recall is lost (``error_budget``: roofs found, footprints
with the true offsets, footprints; :class:`mlsbrn_geo.evaluate.ErrorBudget`). Prints one JSON document
(overall and per style).

    python benchmarks/accuracy.py --model mlsbrn_geo/data/models/default.onnx --scenes 12 --size 512
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from mlsbrn_geo.cli.synth import number_or_range
from mlsbrn_geo.heldout import FIRST_SEED, HeldOutSplit, score_held_out
from mlsbrn_geo.options import ReconstructOptions
from mlsbrn_geo.synthetic import STYLES
from mlsbrn_geo.synthetic.spec import BANDS, DTYPES
from mlsbrn_geo.tiling import FOOTPRINT_SOURCES
from mlsbrn_geo.tta import TTA_CHOICES
from mlsbrn_geo.view import ANGLE_MODES

CORE = ReconstructOptions()  # the core's defaults


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default=None, help="ONNX model (default: the embedded default)")
    p.add_argument("--scenes", type=int, default=12, help="held-out scenes (spread over the styles)")
    p.add_argument("--size", type=int, default=512)
    p.add_argument("--gsd", type=float, default=0.5)
    p.add_argument("--styles", default=",".join(STYLES))
    p.add_argument(
        "--bands",
        default="rgb",
        choices=BANDS,
        help="the generator's bands: rgb or one panchromatic band (the core stretches it)",
    )
    p.add_argument("--dtype", default="uint8", choices=DTYPES, help="uint8, or uint16 (11-bit values)")
    p.add_argument("--off-nadir", default="5,40", help="range LO,HI, deg")
    p.add_argument("--regularise", default="right_angles")
    p.add_argument(
        "--footprint-source",
        default=None,
        choices=FOOTPRINT_SOURCES,
        help="see reconstruct (default: the model's)",
    )
    p.add_argument(
        "--angle-mode",
        default="predicted",
        choices=ANGLE_MODES,
        help="image angles: the model's (default; what the angle metrics measure) or the scene's metadata",
    )
    p.add_argument(
        "--first-seed",
        type=int,
        default=FIRST_SEED,
        help=f"seed of the first scene (default {FIRST_SEED}, the test split; choose settings on another one)",
    )
    p.add_argument(
        "--score-threshold", type=float, default=None, help="see reconstruct (default: the model's)"
    )
    p.add_argument(
        "--tta",
        type=int,
        default=None,
        choices=TTA_CHOICES,
        help="test-time tile copies, see reconstruct (default: the model's)",
    )
    p.add_argument(
        "--min-height",
        type=float,
        default=None,
        help=f"see reconstruct (default: the core's, {CORE.min_height_m} m)",
    )
    p.add_argument("--json", default=None, help="also write the result here")
    args = p.parse_args(argv)

    styles = [s for s in args.styles.split(",") if s]
    off = number_or_range(args.off_nadir, "--off-nadir")
    lo, hi = off if isinstance(off, tuple) else (off, off)
    split = HeldOutSplit(
        scenes=args.scenes,
        size=args.size,
        gsd_m=args.gsd,
        styles=tuple(styles),
        off_nadir_deg=(lo, hi),
        first_seed=args.first_seed,
        bands=args.bands,
        dtype=args.dtype,
    )
    scores = score_held_out(
        args.model,
        split,
        log=lambda line: print(line, file=sys.stderr),
        regularise=args.regularise,
        angle_mode=args.angle_mode,
        footprint_source=args.footprint_source,
        score_threshold=args.score_threshold,
        **({} if args.min_height is None else {"min_height_m": args.min_height}),
        tta=args.tta,
    )
    used_source = scores.footprint_source or args.footprint_source  # the run record's
    used_tta = scores.tta or args.tta
    out = {
        "model": args.model or "embedded default",
        "scenes": args.scenes,
        "size": args.size,
        "gsd_m": args.gsd,
        "bands": args.bands,
        "dtype": args.dtype,
        "off_nadir_deg": [lo, hi],
        "first_seed": args.first_seed,
        "score_threshold": args.score_threshold,
        "regularise": args.regularise,
        "footprint_source": used_source if args.footprint_source else f"{used_source} (the model's)",
        "angle_mode": args.angle_mode,
        "min_height_m": args.min_height
        if args.min_height is not None
        else f"{CORE.min_height_m} (the core's)",
        "tta": used_tta if args.tta else f"{used_tta} (the model's)",
        "seconds": round(scores.seconds, 1),
        # overall, per_style; error_budget: recall at IoU 0.5 per true building: roofs, footprints with
        # the true offsets, footprints
        **scores.summaries(),
    }
    text = json.dumps(out, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
