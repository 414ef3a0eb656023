"""What a model finds on a real image (no truth): reconstruct through the core, then a preview PNG.

For eyeball checks on a real sensor, e.g. the 0.5 m panchromatic chip in ``../shared/real/``. Prints
one JSON line (buildings found, their area and height quantiles, the predicted view, seconds) and writes
the preview (footprints yellow, roofs cyan, heights in m) and, optionally, the GeoPackage.

    python benchmarks/real_preview.py ../shared/real/rotterdam-pan-0.5m.tif --model M.onnx -o preview.png
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from mlsbrn_geo.api import reconstruct
from mlsbrn_geo.cli.demo import write_preview


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("image")
    p.add_argument("--model", default=None, help="ONNX model (default: the embedded default)")
    p.add_argument("-o", "--preview", required=True, help="preview PNG to write")
    p.add_argument("--gpkg", default=None, help="also write the buildings here")
    p.add_argument("--score-threshold", type=float, default=None)
    p.add_argument("--tta", type=int, default=None)
    p.add_argument("--max-side", type=int, default=1200, help="preview size, px")
    args = p.parse_args(argv)

    t0 = time.perf_counter()
    res = reconstruct(args.image, args.model, score_threshold=args.score_threshold, tta=args.tta)
    seconds = time.perf_counter() - t0
    write_preview(Path(args.image), res, Path(args.preview), overwrite=True, max_side=args.max_side)
    if args.gpkg:
        res.to_gpkg(args.gpkg, overwrite=True)
    b = res.buildings
    area = b.geometry.area.to_numpy(float) if len(b) else np.zeros(0)
    q = lambda a: [round(float(v), 1) for v in np.quantile(a, [0.1, 0.5, 0.9])] if len(a) else []  # noqa: E731
    view = res.run.get("view_predicted") or {}
    print(
        json.dumps(
            {
                "image": Path(args.image).name,
                "model": args.model or "embedded default",
                "buildings": int(len(b)),
                "area_m2_q10_50_90": q(area),
                "height_m_q10_50_90": q(b["height_m"].to_numpy(float)) if len(b) else [],
                "score_q10_50_90": q(b["score"].to_numpy(float)) if len(b) else [],
                "view_predicted": {k: view.get(k) for k in ("off_nadir_deg", "offset_angle_deg")},
                "seconds": round(seconds, 1),
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
