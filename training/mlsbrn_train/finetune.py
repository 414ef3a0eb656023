"""Fine-tune a trained model on a dataset made by ``mlsbrn prepare`` (``mlsbrn-train finetune``).

The base weights come from a training checkpoint (``last.pt``): ``default`` is the default model's
checkpoint when one is shipped with this package (:data:`DEFAULT_CHECKPOINT`), else the embedded default
ONNX model's weights rebuilt into ``OUT/base.pt`` (:mod:`mlsbrn_train.onnx_weights`); a ``.pt`` path is used
as is, and an exported ``MODEL.onnx`` is traced back to the checkpoint it was exported from (``MODEL.pt``
beside it, or the checkpoint its metadata names), or rebuilt the same way when its recipe is known. The network (the base's own config) trains with the
dataset's mixed levels (X^OH / X^H / X^N per tile, :mod:`mlsbrn_train.levels`), every loss term on, from
the base's weights (:func:`mlsbrn_train.checkpoints.init_from_checkpoint`), with a fresh short schedule.

Outputs in ``out``: ``last.pt``, ``losses.csv``, ``config.json`` (as :func:`mlsbrn_train.train.train`),
``model.onnx`` (the contract metadata's free-form ``training`` section records the base model and the
dataset) and ``finetune.json`` (the base, the dataset, the options, and the validation metrics before and
after, both measured with the torch model on the dataset's ``val.json``).
"""

from __future__ import annotations

import copy
import json
import math
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Union

from mlsbrn_geo.errors import InputError, OutputError
from mlsbrn_geo.io_atomic import atomic_path

PathLike = Union[str, Path]

#: Where a checkpoint of the shipped default model would live in this package (none is shipped: ``default``
#: is rebuilt from the embedded ONNX model's weights, :mod:`mlsbrn_train.onnx_weights`).
DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "weights" / "default.pt"
#: The metrics printed before / after (keys of :meth:`FootprintEvaluator.summary`).
SHOWN = (
    ("strict", "f1", "strict F1"),
    ("strict", "precision", "strict P"),
    ("strict", "recall", "strict R"),
    ("reference", "f1", "ref. F1"),
    (None, "offset_epe_px", "offset EPE px"),
    (None, "height_mae_m", "height MAE m"),
)


@dataclass
class FinetuneResult:
    """What :func:`finetune` did: paths, the base, the dataset, and the validation metrics."""

    out: str
    model: str
    checkpoint: str
    base: Dict[str, Any]
    dataset: Dict[str, Any]
    steps: int
    options: Dict[str, Any] = field(default_factory=dict)
    before: Optional[Dict[str, Any]] = None
    after: Optional[Dict[str, Any]] = None

    def table(self) -> str:
        """The validation metrics before and after as a small text table."""
        if self.before is None or self.after is None:
            if not self.options.get("evaluate", True):
                return "validation metrics skipped (--no-eval)"
            return "no validation tiles in the dataset (prepared with --val-fraction 0): no metrics"
        lines = [
            f"{'validation (' + str(self.dataset.get('val_tiles')) + ' tiles)':<28}{'before':>10}{'after':>10}"
        ]
        for sec, key, label in SHOWN:
            b = _metric(self.before, sec, key)
            a = _metric(self.after, sec, key)
            lines.append(f"{label:<28}{_fmt(b):>10}{_fmt(a):>10}")
        return "\n".join(lines)


def _metric(summary: Dict[str, Any], section: Optional[str], key: str) -> Optional[float]:
    d = summary.get(section, {}) if section else summary
    v = d.get(key) if isinstance(d, dict) else None
    return float(v) if isinstance(v, (int, float)) and math.isfinite(float(v)) else None


def _fmt(v: Optional[float]) -> str:
    return "-" if v is None else f"{v:.3f}"


def resolve_base(spec: Union[str, PathLike], work_dir: Optional[PathLike] = None) -> Path:
    """The checkpoint to start from: ``"default"``, a ``.pt`` checkpoint or an exported ``.onnx``.

    ``default`` is the shipped checkpoint when there is one, else the embedded default ONNX model's
    weights rebuilt into ``work_dir/base.pt`` (:mod:`mlsbrn_train.onnx_weights`); an ``.onnx`` is traced
    to the checkpoint it was exported from, else rebuilt the same way when its recipe is known.
    """
    s = str(spec)
    if s == "default":
        if DEFAULT_CHECKPOINT.is_file():
            return DEFAULT_CHECKPOINT
        from mlsbrn_geo.api import default_model_path

        return _rebuilt(default_model_path(), work_dir, "default")
    p = Path(s)
    if not p.is_file():
        raise InputError(
            f"--from {s}: no such file; pass default, a checkpoint (.pt) or an exported model (.onnx)"
        )
    if p.suffix.lower() != ".onnx":
        return p
    meta = _onnx_training(p)
    for cand in (p.with_suffix(".pt"), _named(meta.get("checkpoint"), p.parent)):
        if cand is not None and cand.is_file():
            return cand
    return _rebuilt(p, work_dir, str(p))


def _rebuilt(onnx_path: Path, work_dir: Optional[PathLike], spec: str) -> Path:
    """``work_dir/base.pt``: the weights of ``onnx_path`` as a checkpoint (the network's recipe known).

    Rebuilt on every call (about a second): a ``base.pt`` left by an earlier run may hold another base."""
    from .onnx_weights import checkpoint_from_onnx

    if work_dir is None:
        raise InputError(f"--from {spec}: rebuilding its weights from the ONNX file needs an output folder")
    target = Path(work_dir) / "base.pt"
    made = not Path(work_dir).exists()
    Path(work_dir).mkdir(parents=True, exist_ok=True)
    try:
        checkpoint_from_onnx(onnx_path, target, overwrite=True)
    except InputError as exc:
        if made:
            Path(work_dir).rmdir()
        raise InputError(
            f"--from {spec}: no checkpoint beside the ONNX file and its weights cannot be rebuilt ({exc}); "
            "pass the checkpoint it was exported from with --from RUN/last.pt"
        ) from None
    return target


def _named(value: Any, folder: Path) -> Optional[Path]:
    if not value:
        return None
    q = Path(str(value))
    return q if q.is_absolute() else folder / q


def _onnx_metadata(path: Path) -> Dict[str, Any]:
    """The contract metadata of an ONNX file as a plain dict (``{}`` when it has none)."""
    import onnx

    from mlsbrn_geo.contract import METADATA_KEY

    try:
        proto = onnx.load(str(path), load_external_data=False)
    except Exception as exc:  # onnx raises DecodeError and others
        raise InputError(f"--from {path} is not a valid ONNX file ({str(exc)[:100]})") from None
    props = {p.key: p.value for p in proto.metadata_props}
    try:
        meta = json.loads(props.get(METADATA_KEY, "{}"))
    except json.JSONDecodeError:
        return {}
    return meta if isinstance(meta, dict) else {}


def _onnx_training(path: Path) -> Dict[str, Any]:
    return dict(_onnx_metadata(path).get("training") or {})


def base_export_settings(spec: Union[str, PathLike]) -> Dict[str, Any]:
    """Export options of the base model when it is an ONNX file (``default`` or ``MODEL.onnx``).

    A fine-tuned model keeps its base's input tile, ``max_building_px``, default footprint source, TTA
    copies, score threshold and weight storage (int8 / float16, or static int8 quantisation), so that it runs as fast, with the same
    defaults, and is as small as the model it came from. A ``.pt`` base gives ``{}`` (export defaults).
    """
    s = str(spec)
    if s == "default":
        from mlsbrn_geo.api import default_model_path

        path = Path(default_model_path())
    elif s.lower().endswith(".onnx") and Path(s).is_file():
        path = Path(s)
    else:
        return {}
    meta = _onnx_metadata(path)
    if not meta:
        return {}
    dtype = str((meta.get("architecture") or {}).get("weights_dtype", ""))
    out: Dict[str, Any] = {
        "tile_size": meta.get("tile_size"),
        "max_building_px": meta.get("max_building_px"),
        "footprint_source": meta.get("footprint_source", "rofe"),
        "tta": int(meta.get("tta", 1)),
        "score_threshold": float(meta.get("score_threshold", 0.5)),
        "int8_activations": "QDQ" in dtype,
        "int8_conv_weights": dtype.startswith("int8") and "QDQ" not in dtype,
        "fp16_weights": "float16" in dtype,
    }
    return {k: v for k, v in out.items() if v is not None}


def read_dataset(dataset: PathLike) -> Dict[str, Any]:
    """``DATASET/dataset.json`` of ``mlsbrn prepare`` (with the paths of its split files)."""
    d = Path(dataset)
    meta_path = d / "dataset.json"
    if not d.is_dir() or not meta_path.is_file() or not (d / "train.json").is_file():
        raise InputError(
            f"{d} is not a dataset made by `mlsbrn prepare` (needs dataset.json, train.json, images/); "
            "make one with mlsbrn prepare IMAGE --footprints LAYER -o DATASET"
        )
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as exc:
        raise InputError(f"{meta_path} is not valid JSON ({exc})") from None
    meta["path"] = str(d)
    return meta


#: dataset.json fields that must agree across the datasets trained together (the tiling).
SAME_TILING = ("tile_size", "gsd_m")


def _sum_counts(into: Dict[str, Any], add: Dict[str, Any]) -> None:
    for k, v in (add or {}).items():
        if isinstance(v, dict):
            _sum_counts(into.setdefault(k, {}), v)
        elif isinstance(v, (int, float)):
            into[k] = into.get(k, 0) + v


def combine_datasets(datasets: Sequence[PathLike], work_dir: PathLike) -> Path:
    """Several ``mlsbrn prepare`` datasets (one per image, as a user has them) as one, in ``work_dir``.

    Writes ``work_dir/train.json`` and ``val.json`` (image and annotation ids renumbered, ``file_name``
    the absolute path of each tile, ``source_dataset`` its folder) and ``dataset.json`` (the shared tiling,
    summed counts, the source folders). The datasets must share their tiling (tile size and GSD): the
    tiles of one model. One dataset is returned as it is.
    """
    paths = [Path(d) for d in datasets]
    if not paths:
        raise InputError("no dataset given; pass one or more folders written by mlsbrn prepare")
    metas = [read_dataset(d) for d in paths]
    if len(paths) == 1:
        return paths[0]
    first = metas[0]
    for d, m in zip(paths[1:], metas[1:]):
        for key in SAME_TILING:
            if m.get(key) != first.get(key):
                raise InputError(
                    f"{d} has {key} {m.get(key)} but {paths[0]} has {first.get(key)}; prepare every image "
                    "with the same --tile-size and --gsd (the model's) to train them together"
                )
    merged: Dict[str, Any] = {k: first.get(k) for k in SAME_TILING}
    merged.update(generator="mlsbrn-train finetune (datasets combined)", sources=[str(d) for d in paths])
    counts: Dict[str, Any] = {}
    for m in metas:
        _sum_counts(
            counts,
            {
                k: m.get(k)
                for k in (
                    "train_tiles",
                    "val_tiles",
                    "annotations",
                    "buildings",
                    "building_levels",
                    "tile_levels",
                )
            },
        )
    merged.update(counts)
    out = Path(work_dir)
    out.mkdir(parents=True, exist_ok=True)
    for split in ("train", "val"):
        images: List[Dict[str, Any]] = []
        anns: List[Dict[str, Any]] = []
        categories: List[Dict[str, Any]] = [{"id": 1, "name": "building"}]
        for d in paths:
            f = d / f"{split}.json"
            if not f.is_file():
                continue
            coco = json.loads(f.read_text())
            categories = coco.get("categories") or categories
            new_id = {}
            for rec in coco.get("images", []):
                new_id[rec["id"]] = len(images) + 1
                images.append(
                    {
                        **rec,
                        "id": new_id[rec["id"]],
                        "file_name": str((d / rec["file_name"]).resolve()),
                        "source_dataset": str(d),
                    }
                )
            for a in coco.get("annotations", []):
                if a["image_id"] in new_id:
                    anns.append({**a, "id": len(anns) + 1, "image_id": new_id[a["image_id"]]})
        with atomic_path(out / f"{split}.json", overwrite=True) as t:
            t.write_text(json.dumps({"images": images, "annotations": anns, "categories": categories}))
    with atomic_path(out / "dataset.json", overwrite=True) as t:
        t.write_text(json.dumps(merged, indent=2))
    return out


def export_settings(
    base: Union[str, PathLike], meta: Dict[str, Any], tile_size: Optional[int] = None
) -> Dict[str, Any]:
    """Export options of a model fine-tuned from ``base`` on a dataset (``meta``: its dataset.json).

    The base's (:func:`base_export_settings`), with ``tile_size`` (px) when given, and ``rofe`` as the
    footprint source when the dataset has no X^OH tiles: without them the roof mask and offset heads learn
    nothing new, and the footprints the labels trained are the ROFE head's.
    """
    settings = base_export_settings(base)
    if settings.get("footprint_source", "rofe") != "rofe" and not _has_level(meta, "OH"):
        settings["footprint_source"] = "rofe"
    if tile_size:
        settings["tile_size"] = int(tile_size)
    return settings


def _has_level(meta: Dict[str, Any], level: str) -> bool:
    """Whether a dataset's training tiles include ``level`` (``dataset.json``'s ``tile_levels``)."""
    return int(((meta.get("tile_levels") or {}).get("train") or {}).get(level, 0)) > 0


def loss_weight_overrides(weights: Optional[Mapping[str, float]]) -> Dict[str, float]:
    """``weights`` (a :class:`mlsbrn_train.config.LossWeights` field name -> weight) checked: known names,
    finite numbers >= 0. An :class:`InputError` names the bad entry and the valid names."""
    from dataclasses import fields

    from .config import LossWeights

    names = [f.name for f in fields(LossWeights)]
    out: Dict[str, float] = {}
    for name, value in (weights or {}).items():
        if name not in names:
            raise InputError(f"--loss-weight {name}: no such loss weight; use one of {', '.join(names)}")
        try:
            w = float(value)
        except (TypeError, ValueError):
            raise InputError(f"--loss-weight {name}={value}: not a number") from None
        if not math.isfinite(w) or w < 0:
            raise InputError(f"--loss-weight {name}={value}: give a finite weight >= 0")
        out[name] = w
    return out


def finetune_config(base_cfg, dataset: Path, meta: Dict[str, Any], steps: int, **opts: Any):
    """The base's config turned into a fine-tuning config on ``dataset`` (every level; the loss terms of
    the heads its inference uses; the base's loss weights with ``opts["loss_weights"]`` over them)."""
    from .config import LOSS_TERMS, SensorConfig, inference_loss_terms, terms_weighed_by, validate

    cfg = copy.deepcopy(base_cfg)
    cfg.name = f"{base_cfg.name}-finetune"
    cfg.data.kind = "coco"
    cfg.data.annotations = str(dataset / "train.json")
    cfg.data.images = str(dataset)
    cfg.data.tile_size = int(meta["tile_size"])
    cfg.data.default_gsd_m = float(meta["gsd_m"])
    cfg.data.levels = ()
    cfg.data.num_workers = 0
    cfg.data.augment.sensor = SensorConfig()  # the user's own imagery: no domain randomisation toward it
    # every head inference uses (a base's last stage may have trained one head only)
    terms = inference_loss_terms(cfg.model)
    cfg.loss_terms = () if set(terms) == set(LOSS_TERMS) else terms
    cfg.train_only = tuple(opts.get("train_only") or ())
    for name, w in loss_weight_overrides(opts.get("loss_weights")).items():
        setattr(cfg.model.loss_weights, name, w)
        weighed = terms_weighed_by(name)
        if cfg.loss_terms and not set(weighed) & set(cfg.loss_terms):
            warnings.warn(
                f"--loss-weight {name}: this fine-tune does not train {' or '.join(weighed)} (the base's "
                f"inference does not use that head), so the weight changes nothing",
                stacklevel=2,
            )
    s = cfg.schedule
    s.steps = int(steps)
    s.lr = float(opts.get("lr") or 0.002)
    s.batch_size = int(opts.get("batch_size") or s.batch_size)
    s.warmup_iters = max(1, min(50, s.steps // 10))
    s.milestones = (0.8,)
    cfg.seed = int(opts.get("seed", 0))
    cfg.log_every = max(1, min(10, s.steps))
    cfg.ckpt_every = s.steps
    cfg.init_skip, cfg.init_alias = (), ()
    validate(cfg)
    return cfg


def finetune(
    dataset: Union[PathLike, Sequence[PathLike]],
    out: PathLike,
    base: Union[str, PathLike] = "default",
    steps: int = 200,
    device: str = "cpu",
    lr: Optional[float] = None,
    batch_size: Optional[int] = None,
    seed: int = 0,
    export_tile_size: Optional[int] = None,
    evaluate: bool = True,
    overwrite: bool = False,
    progress: bool = True,
    train_only: Sequence[str] = (),
    loss_weights: Optional[Mapping[str, float]] = None,
) -> FinetuneResult:
    """Fine-tune ``base`` on a ``mlsbrn prepare`` dataset into ``out`` and export ``out/model.onnx``.

    Args:
        dataset: the folder written by ``mlsbrn prepare`` (``train.json``, ``val.json``, ``images/``), or a
            list of them (one per image, same tiling): combined into ``out/dataset`` and trained together.
        base: ``"default"``, a checkpoint ``.pt``, or an exported ``.onnx`` (see :func:`resolve_base`).
        steps: optimiser steps (batches of ``batch_size`` tiles, default the base's).
        lr: SGD learning rate (default 0.002, a tenth of a from-scratch run's).
        export_tile_size: input side of the exported model, px (default: the base model's when it is an
            ONNX file, else the dataset's tile). The export keeps the base's defaults and weight storage
            (:func:`base_export_settings`), except that a dataset without X^OH tiles makes ``rofe`` the
            footprint source (the only footprint head such labels train).
        train_only: module prefixes that train (e.g. ``roi_heads.rofe_head``); the rest stays the base's
            (default: every part). With footprints only (X^N) just the ROFE head is supervised, and training
            the shared trunk through it alone moves the detector that nothing else holds in place.
        loss_weights: loss weights over the base's (:class:`mlsbrn_train.config.LossWeights` names, e.g.
            ``{"height": 4.0}``; default: the base's).
        evaluate: measure the base and the result on the dataset's ``val.json`` (the checkpoints through the
            core's pipeline, :func:`mlsbrn_train.evaluate.evaluate_model`, score >= 0.4).

    Returns a :class:`FinetuneResult` (also written to ``out/finetune.json``).
    """
    import torch

    from .checkpoints import load_model, read_checkpoint
    from .evaluate import evaluate_model
    from .export import export_model
    from .train import train

    if int(steps) < 1:
        raise InputError(f"--steps {steps}: give at least 1")
    loss_weight_overrides(loss_weights)  # a bad name or value stops before anything is written
    if str(device).startswith("cuda") and not torch.cuda.is_available():
        raise InputError("--device cuda requested but CUDA is not available; use --device cpu")
    sources = [dataset] if isinstance(dataset, (str, Path)) else list(dataset)
    for d in sources:
        read_dataset(d)  # every folder checked before anything is written
    out_dir = Path(out)
    target = out_dir / "model.onnx"
    if target.exists() and not overwrite:
        raise OutputError(f"{target} exists; pass --overwrite or another --out")
    if out_dir.exists() and not out_dir.is_dir():
        raise OutputError(f"{out_dir} is a file; give a folder with --out")
    ckpt_in = resolve_base(base, work_dir=out_dir)
    ds = combine_datasets(sources, out_dir / "dataset")
    meta = read_dataset(ds)
    st = read_checkpoint(ckpt_in, prefix="--from: ")
    base_cfg = st.train_config()
    base_info = {
        "checkpoint": str(ckpt_in),
        "name": base_cfg.name,
        "step": st.step,
        "spec": str(base),
    }
    cfg = finetune_config(
        base_cfg,
        ds,
        meta,
        steps,
        lr=lr,
        batch_size=batch_size,
        seed=seed,
        train_only=train_only,
        loss_weights=loss_weights,
    )
    cfg.init_from = str(ckpt_in)
    val = ds / "val.json"
    has_val = val.is_file() and bool(json.loads(val.read_text()).get("images"))
    before = after = None

    def on_val(ckpt):  # metrics of a checkpoint on the dataset's validation split
        return evaluate_model(
            ckpt, data=str(val), images=str(ds), device=device, tile_size=cfg.data.tile_size, progress=False
        )

    if evaluate and has_val:
        before = on_val(ckpt_in)
    out_dir.mkdir(parents=True, exist_ok=True)
    train(cfg, out_dir, device=device, progress=progress, tensorboard=False)
    ckpt_out = out_dir / "last.pt"
    if evaluate and has_val:
        after = on_val(ckpt_out)
    loaded = load_model(ckpt_out, "cpu")
    ds_info = {
        "path": str(ds),
        "sources": meta.get("sources", [str(ds)]),
        "image": meta.get("image"),
        "footprints": meta.get("footprints"),
        "tile_size": meta.get("tile_size"),
        "gsd_m": meta.get("gsd_m"),
        "train_tiles": meta.get("train_tiles"),
        "val_tiles": meta.get("val_tiles"),
        "building_levels": meta.get("building_levels"),
        "tile_levels": meta.get("tile_levels"),
    }
    tmp = out_dir / ".model.finetune.part.onnx"
    settings = export_settings(base, meta, export_tile_size)
    if settings.get("int8_activations"):  # ranges from the user's own tiles, not generated ones
        from .quantize import dataset_tiles

        side = int(settings.get("tile_size") or loaded.config.data.tile_size)  # the exported input side
        settings["calibration"] = dataset_tiles(ds / "train.json", ds, tile=side)
    export_model(loaded.model, loaded.config, tmp, overwrite=True, step=loaded.step, **settings)
    try:
        _record_in_metadata(tmp, target, overwrite, base_info, ds_info)
    finally:
        tmp.unlink(missing_ok=True)
    res = FinetuneResult(
        out=str(out_dir),
        model=str(target),
        checkpoint=str(ckpt_out),
        base=base_info,
        dataset=ds_info,
        steps=int(steps),
        options={
            "lr": cfg.schedule.lr,
            "batch_size": cfg.schedule.batch_size,
            "seed": seed,
            "train_only": list(train_only),
            "loss_terms": list(cfg.loss_terms),
            "loss_weights": asdict(cfg.model.loss_weights),
            "evaluate": bool(evaluate),
            "device": device,
        },
        before=before,
        after=after,
    )
    with atomic_path(out_dir / "finetune.json", overwrite=True) as t:
        t.write_text(json.dumps(asdict(res), indent=2, default=str))
    return res


def _record_in_metadata(
    src: Path, dst: Path, overwrite: bool, base: Dict[str, Any], dataset: Dict[str, Any]
) -> None:
    """Copy ``src`` to ``dst`` with the base model and the dataset in the metadata's ``training`` section."""
    import onnx

    from mlsbrn_geo.contract import METADATA_KEY, ModelMetadata

    proto = onnx.load(str(src))
    for p in proto.metadata_props:
        if p.key == METADATA_KEY:
            d = json.loads(p.value)
            tr = dict(d.get("training") or {})
            tr.update(
                kind="finetune",
                base_model=base,
                dataset=dataset,
                checkpoint="last.pt",  # beside model.onnx: `--from RUN/model.onnx` finds it
            )
            d["training"] = tr
            p.value = json.dumps(d, sort_keys=True)
    ModelMetadata.from_props({p.key: p.value for p in proto.metadata_props}, source=str(dst))
    with atomic_path(dst, overwrite=overwrite) as tmp:
        onnx.save(proto, str(tmp))


__all__ = [
    "DEFAULT_CHECKPOINT",
    "FinetuneResult",
    "base_export_settings",
    "combine_datasets",
    "export_settings",
    "finetune",
    "finetune_config",
    "read_dataset",
    "resolve_base",
]
