"""Accuracy of a model through the core pipeline on held-out generated scenes.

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
import tempfile
import time
from pathlib import Path

import numpy as np
from shapely import affinity

from mlsbrn_geo.api import reconstruct
from mlsbrn_geo.cli.synth import number_or_range
from mlsbrn_geo.evaluate import ErrorBudget, FootprintEvaluator
from mlsbrn_geo.synthetic import STYLES, SceneSpec, render_scene, write_scene
from mlsbrn_geo.synthetic.spec import BANDS, DTYPES
from mlsbrn_geo.tiling import FOOTPRINT_SOURCES
from mlsbrn_geo.tta import TTA_CHOICES
from mlsbrn_geo.view import ANGLE_MODES, ViewGeometry

FIRST_SEED = 900_000  # the held-out test split; a validation split for choosing settings: --first-seed 800000


def _in_pixels(frame, scene):
    """``frame`` (a GeoDataFrame) in the scene's CRS, and its geometries in the scene's pixel grid."""
    if frame.crs != scene.crs:
        frame = frame.to_crs(scene.crs)
    inv = ~scene.transform
    to_px = (inv.a, inv.b, inv.d, inv.e, inv.xoff, inv.yoff)
    return frame, [affinity.affine_transform(g, to_px) for g in frame.geometry]


def _predicted_view(res) -> ViewGeometry:
    """The model's image angles (what the angle metrics measure), even when metadata angles were used."""
    d = res.run.get("view_predicted")
    if not d:
        return ViewGeometry(float("nan"), float("nan"), res.view.gsd_m)
    return ViewGeometry(d["off_nadir_deg"], d["offset_angle_deg"], d["gsd_m"])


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
    p.add_argument("--json", default=None, help="also write the result here")
    args = p.parse_args(argv)

    styles = [s for s in args.styles.split(",") if s]
    off = number_or_range(args.off_nadir, "--off-nadir")
    lo, hi = off if isinstance(off, tuple) else (off, off)
    rng = np.random.default_rng(args.first_seed)
    overall = FootprintEvaluator(min_area=500 * args.gsd**2)
    per_style = {s: FootprintEvaluator(min_area=500 * args.gsd**2) for s in styles}
    budget = {s: ErrorBudget(min_area=500 * args.gsd**2) for s in ["overall", *styles]}
    t0 = time.perf_counter()
    used_source = args.footprint_source  # the run record's, once a scene has run
    used_tta = args.tta
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.scenes):
            style = styles[i % len(styles)]
            spec = SceneSpec(
                size=args.size,
                seed=args.first_seed + i,
                style=style,
                gsd_m=args.gsd,
                off_nadir_deg=float(rng.uniform(lo, hi)),
                bands=args.bands,
                dtype=args.dtype,
            )
            scene = render_scene(spec)
            folder = Path(tmp) / f"scene{i}"
            write_scene(scene, folder)
            res = reconstruct(
                folder / "image.tif",
                args.model,
                regularise=args.regularise,
                angle_mode=args.angle_mode,
                footprint_source=args.footprint_source,
                score_threshold=args.score_threshold,
                tta=args.tta,
            )
            used_source = res.run["parameters"]["footprint_source"]
            used_tta = res.run["parameters"]["tta"]
            truth = scene.buildings
            b, pred_px = _in_pixels(res.buildings, scene)
            kw = dict(
                pred_polys=pred_px,
                pred_scores=b["score"].to_numpy(float),
                gt_polys=[t.footprint for t in truth],
                pred_offsets=b[["offset_dx_px", "offset_dy_px"]].to_numpy(float),
                gt_offsets=[t.offset_px for t in truth],
                pred_heights=b["height_m"].to_numpy(float),
                gt_heights=[t.height_m for t in truth],
                pred_view=_predicted_view(res),
                gt_view=scene.view,
            )
            overall.add_image(**kw)
            _, roofs_px = _in_pixels(res.roofs, scene)
            for key in ("overall", style):
                budget[key].add_image(
                    roofs_px, pred_px, [t.roof for t in truth], kw["gt_polys"], kw["gt_offsets"]
                )
            per_style[style].add_image(**kw)
            s = per_style[style].summary()
            pv = kw["pred_view"]
            print(
                f"scene {i} {style} off-nadir {spec.off_nadir_deg:.1f}: {len(b)} predicted, {len(truth)} true; "
                f"offset angle {pv.offset_angle_deg:.0f} deg predicted vs {scene.view.offset_angle_deg:.0f} true; "
                f"running strict F1 of the style {s['strict']['f1']:.3f}",
                file=sys.stderr,
            )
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
        "tta": used_tta if args.tta else f"{used_tta} (the model's)",
        "seconds": round(time.perf_counter() - t0, 1),
        "overall": overall.summary(),
        "per_style": {k: v.summary() for k, v in per_style.items()},
        # recall at IoU 0.5 per true building: roofs, footprints with the true offsets, footprints
        "error_budget": {k: v.summary() for k, v in budget.items()},
    }
    text = json.dumps(out, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
