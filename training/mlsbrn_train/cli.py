"""``mlsbrn-train``: train, evaluate, export, split, finetune, import-onnx.

Expected problems raise :class:`mlsbrn_geo.errors.MlsbrnError` and print as one line with a non-zero exit.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Dict, List, Optional, Sequence

from mlsbrn_geo.cli import run_command
from mlsbrn_geo.contract import MODEL_FOOTPRINT_SOURCES, MODEL_TTA_CHOICES
from mlsbrn_geo.errors import InputError

from .config import parse_inference_options


def _set_threads(n: Optional[int]) -> None:
    if n:
        import torch

        torch.set_num_threads(int(n))


def _cmd_train(args) -> int:
    from .config import load_config
    from .train import train

    _set_threads(args.threads)
    cfg = load_config(args.config)
    out = Path(args.out) if args.out else Path("runs") / cfg.name
    last = train(
        cfg, out, device=args.device, resume=args.resume, progress=not args.quiet, max_steps=args.max_steps
    )
    print(json.dumps({"out": str(out), "last": last}, indent=2))
    return 0


def _cmd_evaluate(args) -> int:
    from .evaluate import evaluate_model

    _set_threads(args.threads)
    summary = evaluate_model(
        args.model,
        data=args.data,
        images=args.images,
        n_synthetic=args.n,
        seed=args.seed,
        tile_size=args.tile_size,
        score_threshold=args.score_threshold,
        styles=[v.strip() for v in args.styles.split(",") if v.strip()],
        off_nadir_deg=_range(args.off_nadir, "--off-nadir"),
        inference=parse_inference_options(args.inference),
        device=args.device,
        json_out=args.json,
        overwrite=args.overwrite,
        progress=not args.quiet,
    )
    print(json.dumps(summary, indent=2))
    return 0


def _range(text: str, name: str):
    from mlsbrn_geo.cli.synth import number_or_range

    v = number_or_range(text, name)
    return v if isinstance(v, tuple) else (v, v)


def _cmd_export(args) -> int:
    from .export import export_onnx

    meta = export_onnx(
        args.checkpoint,
        args.output,
        overwrite=args.overwrite,
        model_version=args.model_version,
        fp16_weights=args.fp16_weights,
        tile_size=args.tile_size,
        max_building_px=args.max_building_px,
        inference=parse_inference_options(args.inference),
        footprint_source=args.footprint_source,
        int8_conv_weights=args.int8_conv_weights,
        tta=args.tta,
        score_threshold=args.score_threshold,
        int8_activations=args.int8_activations,
        calibration_tiles=args.calibration_tiles,
    )
    print(
        f"wrote {args.output}: {meta.model_name} {meta.model_version}, tile {meta.tile_size} px, gsd {meta.gsd_m} m"
    )
    return 0


def _cmd_split(args) -> int:
    from .data.splits import split_file

    counts = split_file(
        args.annotations,
        args.output,
        args.fractions,
        seed=args.seed,
        overwrite=args.overwrite,
        keep=args.keep,
    )
    print(json.dumps(counts))
    return 0


def _loss_weights(items: Sequence[str]) -> Dict[str, str]:
    """``--loss-weight NAME=W`` items -> {NAME: W} (the values are checked by the fine-tuning)."""
    out: Dict[str, str] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip() or not value.strip():
            raise InputError(f"--loss-weight {item}: write NAME=W, e.g. height=4")
        out[name.strip()] = value.strip()
    return out


def _cmd_finetune(args) -> int:
    from .finetune import finetune

    _set_threads(args.threads)
    res = finetune(
        args.dataset,
        args.out,
        base=args.base,
        steps=args.steps,
        device=args.device,
        lr=args.lr,
        batch_size=args.batch_size,
        seed=args.seed,
        export_tile_size=args.export_tile_size,
        evaluate=not args.no_eval,
        overwrite=args.overwrite,
        progress=not args.quiet,
        train_only=args.train_only,
        loss_weights=_loss_weights(args.loss_weight),
    )
    print(res.table())
    print(
        f"wrote {res.model} (base {res.base['name']} step {res.base['step']}, {res.steps} steps) and {res.checkpoint}"
    )
    return 0


def _cmd_import_onnx(args) -> int:
    from .onnx_weights import checkpoint_from_onnx

    rep = checkpoint_from_onnx(args.model, args.output, config=args.config, overwrite=args.overwrite)
    print(
        f"wrote {args.output}: {len(rep.named)} weights by name, {len(rep.norms)} norm weights traced, "
        f"{len(rep.fresh)} not in the graph (fresh: parts the exported model does not run)"
    )
    return 0


def _cmd_add_min_score(args) -> int:
    from .export import add_min_score_input

    default = add_min_score_input(args.model, args.output, args.overwrite, args.model_version)
    print(f"wrote {args.output}: input 'min_score' added (default {default:g}); weights unchanged")
    return 0


def _add_inference_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--inference",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="inference-only model option of a checkpoint, repeatable: offset_field_angle, offset_field_rois, "
        "offset_project (true/false), offset_field_gain (a number)",
    )


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mlsbrn-train", description="Train, evaluate and export MLS-BRN models.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    t = sub.add_parser("train", help="train from a YAML/TOML config")
    t.add_argument("config")
    t.add_argument("--resume", action="store_true", help="continue from OUT/last.pt with identical state")
    t.add_argument("--device", default="cpu", help="cpu or cuda")
    t.add_argument("--out", help="output folder (default runs/NAME)")
    t.add_argument(
        "--max-steps", type=int, default=None, help="stop after this many steps (schedule unchanged)"
    )
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.add_argument(
        "--threads", type=int, default=None, help="torch CPU threads (1 is faster on a busy, shared machine)"
    )
    t.set_defaults(func=_cmd_train)

    e = sub.add_parser(
        "evaluate",
        help="score a checkpoint (.pt) or an exported model (.onnx) through the core's pipeline "
        "(the scenes and metrics of benchmarks/accuracy.py)",
    )
    e.add_argument("model")
    e.add_argument("--data", help="BONAI-format COCO JSON; default: a synthetic test split")
    e.add_argument("--images", help="image folder of --data (default: images/ beside it)")
    e.add_argument("--n", type=int, default=20, help="generated held-out scenes (without --data)")
    e.add_argument("--seed", type=int, default=12345, help="seed of the first held-out scene")
    e.add_argument(
        "--tile-size",
        type=int,
        default=None,
        help="side of the generated scenes, px; a checkpoint runs at this tile (default: the model's tile)",
    )
    e.add_argument(
        "--styles", default="suburb,midrise", help="city styles of the synthetic split, comma-separated"
    )
    e.add_argument("--off-nadir", default="10,35", help="off-nadir range LO,HI of the synthetic split, deg")
    e.add_argument("--score-threshold", type=float, default=0.4)
    e.add_argument("--device", default="cpu")
    e.add_argument("--json", help="write the summary JSON here")
    e.add_argument("--overwrite", action="store_true")
    e.add_argument("--quiet", action="store_true")
    e.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    _add_inference_option(e)
    e.set_defaults(func=_cmd_evaluate)

    x = sub.add_parser("export", help="export a checkpoint to the mlsbrn ONNX contract")
    x.add_argument("checkpoint")
    x.add_argument("-o", "--output", required=True)
    x.add_argument("--model-version", default=None)
    x.add_argument("--overwrite", action="store_true")
    x.add_argument(
        "--fp16-weights",
        action="store_true",
        help="store weights as float16 (half the file; computed in float32)",
    )
    x.add_argument(
        "--int8-conv-weights",
        action="store_true",
        help="store conv kernels as int8 per channel and the rest as float16 (about a quarter of the "
        "file; computed in float32)",
    )
    x.add_argument(
        "--int8-activations",
        action="store_true",
        help="quantise the Convs statically (int8 weights and activations, QDQ, calibrated on generated "
        "tiles): faster on CPU; measure the accuracy cost with benchmarks/accuracy.py",
    )
    x.add_argument(
        "--calibration-tiles",
        type=int,
        default=32,
        help="generated tiles the --int8-activations ranges are calibrated on (default 32)",
    )
    x.add_argument(
        "--tile-size",
        type=int,
        default=None,
        help="input side of the exported tile, px, a multiple of 32 (default: the training tile)",
    )
    x.add_argument(
        "--max-building-px",
        type=int,
        default=None,
        help="largest building box incl. its roof offset, px; sets the core's tile overlap (default: tile/2)",
    )
    _add_inference_option(x)
    x.add_argument(
        "--footprint-source",
        choices=MODEL_FOOTPRINT_SOURCES,
        default="rofe",
        help="the footprint source the core uses with this model when the user names none (measure both "
        "with benchmarks/accuracy.py --footprint-source)",
    )
    x.add_argument(
        "--tta",
        type=int,
        choices=MODEL_TTA_CHOICES,
        default=1,
        help="test-time tile copies the core runs and fuses with this model when the user names none "
        "(1 = off; measure with benchmarks/accuracy.py --tta)",
    )
    x.add_argument(
        "--score-threshold",
        type=float,
        default=0.5,
        help="detection score threshold the core uses with this model when the user names none, 0..1 "
        "(measure with benchmarks/accuracy.py --score-threshold on the validation split)",
    )
    x.set_defaults(func=_cmd_export)

    s = sub.add_parser("split", help="make BN_30/70 or 30/30/40 supervision-level splits of a COCO file")
    s.add_argument("annotations")
    s.add_argument("-o", "--output", required=True)
    s.add_argument("--fractions", type=float, nargs="+", default=[0.3, 0.7], help="OH H [N], summing to 1")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument(
        "--keep",
        nargs="+",
        choices=["OH", "H", "N"],
        default=None,
        help="write only the images of these levels (e.g. --keep OH: the X^OH subset LOFT-FOA trains on)",
    )
    s.add_argument("--overwrite", action="store_true")
    s.set_defaults(func=_cmd_split)

    f = sub.add_parser("finetune", help="fine-tune a model on a dataset made by `mlsbrn prepare`")
    f.add_argument(
        "dataset",
        metavar="DATASET",
        nargs="+",
        help="folder(s) written by mlsbrn prepare (one per image; several train together)",
    )
    f.add_argument(
        "--from",
        dest="base",
        default="default",
        metavar="default|CKPT|MODEL.onnx",
        help="weights to start from: the default model's checkpoint, a checkpoint (.pt), or an exported "
        "model whose checkpoint lies beside it (default: default)",
    )
    f.add_argument("--steps", type=int, default=200, help="optimiser steps (default 200)")
    f.add_argument("--device", default="cpu", help="cpu or cuda")
    f.add_argument("--out", required=True, metavar="RUN", help="output folder (model.onnx, last.pt, ...)")
    f.add_argument("--lr", type=float, default=None, help="SGD learning rate (default 0.002)")
    f.add_argument("--batch-size", type=int, default=None, help="tiles per step (default: the base's)")
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--export-tile-size", type=int, default=None, help="input side of model.onnx, px")
    f.add_argument(
        "--train-only",
        nargs="+",
        default=(),
        metavar="PREFIX",
        help="train only these modules (e.g. roi_heads.rofe_head), the rest stays the base's",
    )
    f.add_argument(
        "--loss-weight",
        action="append",
        default=[],
        metavar="NAME=W",
        help="a loss weight over the base's, e.g. height=4 (names: the config's loss_weights; repeatable)",
    )
    f.add_argument("--no-eval", action="store_true", help="skip the validation metrics before and after")
    f.add_argument("--overwrite", action="store_true", help="replace RUN/model.onnx")
    f.add_argument("--quiet", action="store_true", help="no progress bar")
    f.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    f.set_defaults(func=_cmd_finetune)

    i = sub.add_parser(
        "import-onnx",
        help="rebuild a training checkpoint from an exported model's weights (e.g. the default)",
    )
    i.add_argument("model", metavar="MODEL.onnx")
    i.add_argument("-o", "--output", required=True, metavar="CKPT.pt")
    i.add_argument(
        "--config", default=None, help="the YAML the model was trained with (default: the shipped recipe's)"
    )
    i.add_argument("--overwrite", action="store_true")
    i.set_defaults(func=_cmd_import_onnx)

    a = sub.add_parser(
        "add-min-score",
        help="give a model exported before 2026-12-24 the contract's min_score input (faster in the core)",
    )
    a.add_argument("model", metavar="MODEL.onnx")
    a.add_argument("-o", "--output", required=True, metavar="OUT.onnx")
    a.add_argument("--model-version", default=None, help="the metadata's model_version to write")
    a.add_argument("--overwrite", action="store_true")
    a.set_defaults(func=_cmd_add_min_score)
    return p


def main(argv: Optional[List[str]] = None) -> int:
    return run_command(build_parser(), argv)


__all__ = ["main", "build_parser", "InputError"]

if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
