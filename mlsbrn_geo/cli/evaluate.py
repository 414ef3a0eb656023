"""``mlsbrn evaluate PRED.gpkg TRUTH.gpkg [--json]``: footprint F1/P/R at IoU 0.5 and height errors."""

from __future__ import annotations

import argparse
import json
import math


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "evaluate",
        help="polygon metrics of predicted buildings against truth (F1/P/R at IoU 0.5, height MAE/RMSE)",
        description="Reads layer 'buildings' (or the only layer) of each file and a 'height_m' field. "
        "Reports the strict protocol (one-to-one, greedy by score) and the reference-code protocol.",
    )
    p.add_argument("pred", metavar="PRED.gpkg")
    p.add_argument("truth", metavar="TRUTH.gpkg")
    p.add_argument("--iou", type=float, default=0.5, help="IoU threshold (default 0.5)")
    p.add_argument(
        "--min-area", type=float, default=0.0, metavar="M2", help="drop polygons smaller than this"
    )
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.set_defaults(func=run)


def _fmt(v) -> str:
    return "n/a" if v is None else f"{v:.3f}" if isinstance(v, float) else str(v)


def run(args: argparse.Namespace) -> int:
    from ..api import check_number
    from ..errors import InputError
    from ..evaluate import evaluate_files

    if not (math.isfinite(args.iou) and 0.0 < args.iou <= 1.0):
        raise InputError(f"--iou {args.iou}: give an IoU threshold in (0, 1], e.g. 0.5")
    check_number("--min-area", args.min_area, 0.0)
    m = evaluate_files(args.pred, args.truth, iou_threshold=args.iou, min_area_m2=args.min_area)
    if args.json:
        print(json.dumps(m, indent=2))
        return 0
    print(f"{m['n_pred']} predicted, {m['n_truth']} truth buildings (IoU >= {args.iou})")
    for proto in ("strict", "reference"):
        s = m[proto]
        print(
            f"{proto:9s}: F1 {_fmt(s['f1'])}  precision {_fmt(s['precision'])}  recall {_fmt(s['recall'])}  "
            f"(TP {s['tp']}, FP {s['fp']}, FN {s['fn']})"
        )
    print(
        f"height   : MAE {_fmt(m['height_mae_m'])} m  RMSE {_fmt(m['height_rmse_m'])} m over {m['n_matched']} matches"
    )
    epe = m.get("offset_epe_px")
    print(
        f"offset   : EPE {_fmt(epe)} px"
        if epe is not None
        else "offset   : not measured (both files need offset_dx_px and offset_dy_px)"
    )
    return 0
