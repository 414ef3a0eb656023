"""onnxruntime vs eager torch on the same network: one tile, interleaved runs, medians and their ratio.

    python benchmarks/bench_ort_vs_torch.py --checkpoint runs/sensor_terraced/last.pt \
        --model mlsbrn_geo/data/models/default.onnx --inference offset_field_rois=true \
        --inference offset_project=true

The ONNX file should be the export of the checkpoint (the shipped default is the export of
``runs/sensor_terraced/last.pt`` of ``scripts/train_default.sh``). Both run one copy of the first tile of the
image (no test-time augmentation), with the same number of threads; the ratio is torch time / ORT time.
onnxruntime runs with the core's session settings (:class:`mlsbrn_geo.model.OnnxModel`). ``--min-score S``
gives both the same score floor (the contract's ``min_score`` input; the core feeds 0.2 at tta 4 and the
run's threshold at tta 1); without it both keep every detection down to the training threshold.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--model", default="mlsbrn_geo/data/models/default.onnx")
    p.add_argument("--image", default="mlsbrn_geo/data/sample/image.tif")
    p.add_argument("--inference", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--runs", type=int, default=8)
    p.add_argument("--min-score", type=float, default=None, help="score floor fed to both (default: none)")
    args = p.parse_args(argv)

    import rasterio
    import torch
    from mlsbrn_train.checkpoints import load_model
    from mlsbrn_train.config import parse_inference_options
    from mlsbrn_train.export import ContractWrapper
    from rasterio.windows import Window

    from mlsbrn_geo.contract import MIN_SCORE_NAME
    from mlsbrn_geo.model import OnnxModel

    torch.set_num_threads(args.threads)
    sess = OnnxModel(args.model, threads=args.threads).session
    inp = sess.get_inputs()[0]
    size = int(inp.shape[-1])
    wrapper = ContractWrapper(
        load_model(args.checkpoint, inference=parse_inference_options(args.inference)).model
    )
    with rasterio.open(args.image) as src:
        x = src.read((1, 2, 3), window=Window(0, 0, size, size), boundless=True, fill_value=0)
    x = np.ascontiguousarray(x.astype(np.float32)[None])
    tx = torch.from_numpy(x)
    feeds = {inp.name: x}
    floor = None
    if args.min_score is not None:
        if MIN_SCORE_NAME not in {i.name for i in sess.get_overridable_initializers()}:
            raise SystemExit(f"{args.model} has no {MIN_SCORE_NAME!r} input (mlsbrn-train add-min-score)")
        feeds[MIN_SCORE_NAME] = np.asarray(args.min_score, dtype=np.float32)
        floor = torch.tensor(float(args.min_score))
    t_ort, t_torch = [], []
    with torch.no_grad():
        for i in range(args.runs + 2):  # two warm-up rounds
            t = time.perf_counter()
            sess.run(None, feeds)
            a = time.perf_counter() - t
            t = time.perf_counter()
            wrapper.eval()(tx, floor)
            b = time.perf_counter() - t
            if i >= 2:
                t_ort.append(a)
                t_torch.append(b)
    mo, mt = float(np.median(t_ort)), float(np.median(t_torch))
    print(
        f"{size} px tile, {args.threads} threads, {args.runs} interleaved runs, score floor "
        f"{'none' if floor is None else args.min_score}: onnxruntime median "
        f"{mo * 1000:.0f} ms, eager torch median {mt * 1000:.0f} ms, torch / ORT {mt / mo:.2f}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
