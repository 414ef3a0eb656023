"""What test-time augmentation costs: ``reconstruct`` with ``tta`` = 1, 2, 4, 8 side by side.

One generated scene (GeoTIFF, the generator's view tags) is reconstructed with each ``tta`` in turn,
``--repeats`` rounds in alternating order, and the median wall time of the run and of its model calls
(``run['timings']``) is printed with its ratio to ``tta=1``: the model time should grow with the number
of copies, the rest (reading, fusion, vectorising) hardly. Its accuracy: ``accuracy.py --tta N``.

    python benchmarks/bench_tta.py [--model M.onnx] [--size 1024] [--repeats 3] [--threads N]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
from pathlib import Path

from mlsbrn_geo.api import load_model, reconstruct
from mlsbrn_geo.synthetic import SceneSpec, render_scene, write_scene
from mlsbrn_geo.tta import TTA_CHOICES


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default=None, help="ONNX model (default: the embedded default)")
    p.add_argument("--size", type=int, default=1024, help="scene side, px at 0.5 m")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads")
    p.add_argument("--tta", default=",".join(map(str, TTA_CHOICES)), help="comma list of copies to time")
    p.add_argument("--json", default=None, help="also write the result here")
    args = p.parse_args(argv)
    choices = [int(x) for x in args.tta.split(",") if x]
    model = load_model(args.model, threads=args.threads)
    times = {n: {"total": [], "model": []} for n in choices}
    buildings = {}
    with tempfile.TemporaryDirectory() as tmp:
        scene = render_scene(SceneSpec(size=args.size, seed=4242, style="mixed", off_nadir_deg=25.0))
        write_scene(scene, Path(tmp))
        image = Path(tmp) / "image.tif"
        reconstruct(image, model, tta=1)  # warm-up: sessions, caches
        for r in range(args.repeats):
            for n in choices if r % 2 == 0 else choices[::-1]:
                res = reconstruct(image, model, tta=n)
                times[n]["total"].append(res.run["timings"]["total"])
                times[n]["model"].append(res.run["timings"]["model"])
                buildings[n] = len(res.buildings)
    base = {k: statistics.median(times[choices[0]][k]) for k in ("total", "model")}
    out = {"size": args.size, "repeats": args.repeats, "tiles": res.run["tiles"], "runs": {}}
    for n in choices:
        med = {k: statistics.median(times[n][k]) for k in ("total", "model")}
        out["runs"][str(n)] = {
            "total_s": round(med["total"], 2),
            "model_s": round(med["model"], 2),
            "total_ratio": round(med["total"] / base["total"], 2),
            "model_ratio": round(med["model"] / base["model"], 2),
            "buildings": buildings[n],
        }
        print(
            f"tta {n}: total {med['total']:.2f} s (x{med['total'] / base['total']:.2f}), "
            f"model {med['model']:.2f} s (x{med['model'] / base['model']:.2f}), {buildings[n]} buildings"
        )
    text = json.dumps(out, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
