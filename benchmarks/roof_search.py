"""How well ``prepare --offsets-from-image`` finds roofs (:mod:`mlsbrn_geo.roof_search`) on generated scenes.

For each scene (seeds from 900000, never trained on), each style, every building whose footprint lies
fully inside the image is searched along the scene's view. For each style it prints the share of
buildings placed, and of those the share within 1, 2 and 3 px of the true offset. It also prints the
height MAE of the placed ones (m), the roofs left unplaced, and the search time per building (ms).

    python benchmarks/roof_search.py                                     # the default's look: RGB, 0.5 m
    python benchmarks/roof_search.py --gsd 0.3 --size 768 --bands pan --dtype uint16 --off-nadir 40,45
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from mlsbrn_geo import roof_search
from mlsbrn_geo.cli.synth import number_or_range
from mlsbrn_geo.heldout import FIRST_SEED
from mlsbrn_geo.synthetic import STYLES, SceneSpec, render_scene
from mlsbrn_geo.synthetic.spec import BANDS, DTYPES


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", type=int, default=4, help="scenes per style")
    p.add_argument("--size", type=int, default=512, help="scene side, px")
    p.add_argument("--gsd", type=float, default=0.5, help="metres per pixel")
    p.add_argument("--off-nadir", default="10,40", help="deg, or a range LO,HI")
    p.add_argument("--bands", choices=BANDS, default="rgb")
    p.add_argument("--dtype", choices=DTYPES, default="uint8")
    p.add_argument("--first-seed", type=int, default=FIRST_SEED)
    args = p.parse_args(argv)
    off = number_or_range(args.off_nadir, "--off-nadir")
    lo, hi = off if isinstance(off, tuple) else (off, off)
    out = {}
    for s_i, style in enumerate(STYLES):
        errors, height_err, n_all, secs = [], [], 0, 0.0
        for k in range(args.scenes):
            seed = args.first_seed + 1000 * s_i + k
            rng = np.random.default_rng(seed)
            spec = SceneSpec(
                size=args.size, seed=seed, style=style, gsd_m=args.gsd, bands=args.bands, dtype=args.dtype,
                off_nadir_deg=float(rng.uniform(lo, hi)),
            )  # fmt: skip
            sc = render_scene(spec)
            inside = [b for b in sc.buildings if not b.truncated]
            t0 = time.perf_counter()
            fits = roof_search.fit_roofs(sc.image, [b.footprint for b in inside], sc.view.offset_px(1.0))
            secs += time.perf_counter() - t0
            n_all += len(inside)
            for b, f in zip(inside, fits):
                if f.kept:
                    errors.append(float(np.hypot(*(np.asarray(f.offset_px) - np.asarray(b.offset_px)))))
                    height_err.append(abs(f.height_m - b.height_m))
        e = np.asarray(errors)
        out[style] = {
            "buildings": n_all,
            "placed": round(len(e) / max(n_all, 1), 3),
            **{f"within_{t}px": round(float(np.mean(e <= t)), 3) if len(e) else None for t in (1, 2, 3)},
            "height_mae_m": round(float(np.mean(height_err)), 2) if height_err else None,
            "ms_per_building": round(1000 * secs / max(n_all, 1), 1),
        }
        print(style, out[style], file=sys.stderr)
    print(json.dumps({"settings": vars(args), "per_style": out}, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
