"""``mlsbrn-train finetune``: a few steps on a tiny dataset made by ``mlsbrn prepare`` from a generated scene."""

from __future__ import annotations

import json
from pathlib import Path

import onnx
import pytest
import torch
from mlsbrn_train.cli import main as train_main
from mlsbrn_train.config import LOSS_TERMS, inference_loss_terms, load_config, packaged_config
from mlsbrn_train.finetune import (
    DEFAULT_CHECKPOINT,
    base_export_settings,
    combine_datasets,
    export_settings,
    finetune,
    finetune_config,
    resolve_base,
)
from mlsbrn_train.onnx_weights import metadata_of
from mlsbrn_train.train import train

from mlsbrn_geo.api import DEFAULT_MODEL
from mlsbrn_geo.cli import main as core_main
from mlsbrn_geo.contract import METADATA_KEY
from mlsbrn_geo.errors import InputError
from mlsbrn_geo.prepare import prepare_dataset


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    d = tmp_path_factory.mktemp("ft")
    assert (
        core_main(
            [
                "synth",
                str(d / "scene"),
                "--size",
                "256",
                "--seed",
                "4",
                "--style",
                "suburb",
                "--gsd",
                "0.5",
                "--off-nadir",
                "20",
                "--quiet",
            ]
        )
        == 0
    )
    rep = prepare_dataset(
        d / "scene" / "image.tif",
        d / "scene" / "truth.gpkg",
        d / "ds",
        height_field="height_m",
        val_fraction=0.3,
        tile_size=128,
        gsd_m=0.5,
        overlap_px=32,
    )
    assert rep.train_tiles and rep.val_tiles
    cfg = load_config(packaged_config("tiny"))
    cfg.schedule.steps = 2
    cfg.log_every = 1
    train(cfg, d / "base", progress=False, tensorboard=False)
    return d, rep


def test_finetune_writes_model_with_base_and_dataset(prepared, capsys):
    d, rep = prepared
    run = d / "run"
    code = train_main(
        [
            "finetune",
            str(d / "ds"),
            "--from",
            str(d / "base" / "last.pt"),
            "--steps",
            "3",
            "--out",
            str(run),
            "--quiet",
            "--batch-size",
            "1",
            "--loss-weight",
            "height=4",
        ]
    )
    out = capsys.readouterr().out
    assert code == 0
    assert "strict F1" in out and "before" in out and "after" in out and "wrote" in out
    proto = onnx.load(str(run / "model.onnx"))
    meta = metadata_of(proto)
    tr = meta["training"]
    assert tr["kind"] == "finetune" and tr["checkpoint"] == "last.pt"
    assert tr["base_model"]["checkpoint"] == str(d / "base" / "last.pt") and tr["base_model"]["step"] == 2
    assert tr["dataset"]["path"] == str(d / "ds") and tr["dataset"]["train_tiles"] == rep.train_tiles
    assert tr["data"] == "coco" and tr["steps"] == 3 and meta["gsd_m"] == 0.5
    res = json.loads((run / "finetune.json").read_text())
    # the loss weight given replaced the base's, the others are the base's
    base_weights = torch.load(d / "base" / "last.pt", weights_only=False)["config"]["model"]["loss_weights"]
    assert res["options"]["loss_weights"] == {**base_weights, "height": 4.0} and base_weights["height"] != 4.0
    assert json.loads((run / "config.json").read_text())["model"]["loss_weights"]["height"] == 4.0
    for when in ("before", "after"):
        assert 0.0 <= res[when]["strict"]["f1"] <= 1.0
    # the weights moved from the base's
    a = torch.load(d / "base" / "last.pt", weights_only=False)["model"]
    b = torch.load(run / "last.pt", weights_only=False)["model"]
    assert any(not torch.equal(a[k], b[k]) for k in a if a[k].dtype.is_floating_point)
    # the core runs the result; the exported model leads back to its checkpoint
    from mlsbrn_geo.api import reconstruct

    r = reconstruct(d / "scene" / "image.tif", run / "model.onnx", tta=1)
    assert r.run["tiles"] > 0
    assert resolve_base(run / "model.onnx") == run / "last.pt"
    # a second run into the same folder needs --overwrite
    code = train_main(
        [
            "finetune",
            str(d / "ds"),
            "--from",
            str(run / "model.onnx"),
            "--steps",
            "1",
            "--out",
            str(run),
            "--quiet",
            "--no-eval",
        ]
    )
    assert code == 2 and "--overwrite" in capsys.readouterr().err


def test_finetune_clear_errors(prepared, tmp_path, capsys):
    d, _ = prepared
    # an unknown model exported without its checkpoint: says which checkpoint to pass, writes nothing
    foreign = tmp_path / "foreign.onnx"
    proto = onnx.load(str(DEFAULT_MODEL))
    for p in proto.metadata_props:
        if p.key == METADATA_KEY:
            meta = json.loads(p.value)
            meta["model_name"] = "someone-elses"
            p.value = json.dumps(meta)
    onnx.save(proto, str(foreign))
    code = train_main(
        ["finetune", str(d / "ds"), "--from", str(foreign), "--out", str(tmp_path / "r"), "--quiet"]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--from RUN/last.pt" in err[0] and "--config" in err[0]
    assert not (tmp_path / "r").exists()
    # a loss weight that does not exist, or is not NAME=W, or not a number >= 0: one line, nothing written
    for item, says in [
        ("hieght=4", "no such loss weight; use one of rpn, height,"),
        ("height", "write NAME=W"),
        ("height=-1", "give a finite weight >= 0"),
        ("height=much", "not a number"),
    ]:
        code = train_main(["finetune", str(d / "ds"), "--out", str(tmp_path / "r"), "--loss-weight", item])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and says in err[0], (item, err)
        assert not (tmp_path / "r").exists()
    if not torch.cuda.is_available():
        with pytest.raises(InputError, match="CUDA is not available"):
            finetune(d / "ds", tmp_path / "r", base=d / "base" / "last.pt", steps=1, device="cuda")
    with pytest.raises(InputError, match="not a dataset made by `mlsbrn prepare`"):
        finetune(d / "scene", tmp_path / "r", base=d / "base" / "last.pt", steps=1)
    # the embedded default has no checkpoint: its weights are rebuilt from the ONNX file into the run folder
    with pytest.raises(InputError, match="needs an output folder"):
        resolve_base(DEFAULT_MODEL)
    if not DEFAULT_CHECKPOINT.exists():
        (tmp_path / "r2").mkdir()
        (tmp_path / "r2" / "base.pt").write_bytes(b"left by an earlier run of another base")
        base = resolve_base("default", work_dir=tmp_path / "r2")
        assert base == tmp_path / "r2" / "base.pt" and base.is_file()  # rebuilt, not the stale file
        assert torch.load(base, weights_only=False)["source_onnx"]["model_name"] == "mlsbrn-default"


def test_several_prepared_datasets_train_together(prepared, tmp_path, capsys):
    """One dataset per image, as a user prepares them: `finetune DS1 DS2` trains on the tiles of both."""
    d, rep = prepared
    second = tmp_path / "ds2"
    rep2 = prepare_dataset(
        d / "scene" / "image.tif",
        d / "scene" / "truth.gpkg",
        second,
        val_fraction=0.0,
        tile_size=128,
        gsd_m=0.5,
        overlap_px=32,
    )
    merged = combine_datasets([d / "ds", second], tmp_path / "combined")
    train_json = json.loads((merged / "train.json").read_text())
    meta = json.loads((merged / "dataset.json").read_text())
    assert len(train_json["images"]) == rep.train_tiles + rep2.train_tiles == meta["train_tiles"]
    assert meta["val_tiles"] == rep.val_tiles and meta["sources"] == [str(d / "ds"), str(second)]
    ids = [r["id"] for r in train_json["images"]]
    assert len(set(ids)) == len(ids)
    assert len({a["id"] for a in train_json["annotations"]}) == len(train_json["annotations"])
    # every tile is found and keeps its own annotations (the second dataset has no heights: X^N)
    from mlsbrn_train.data.coco import CocoBuildings

    ds = CocoBuildings(merged / "train.json", merged)
    levels = [ds.level(i) for i in range(len(ds))]
    assert levels.count("N") == rep2.train_tiles and all(ds.image_path(r).is_file() for r in ds.images)
    run = tmp_path / "run"
    code = train_main(
        [
            "finetune",
            str(d / "ds"),
            str(second),
            "--from",
            str(d / "base" / "last.pt"),
            "--steps",
            "1",
            "--out",
            str(run),
            "--quiet",
            "--no-eval",
            "--batch-size",
            "1",
        ]
    )
    assert code == 0
    tr = metadata_of(onnx.load(str(run / "model.onnx")))["training"]
    assert tr["dataset"]["sources"] == [str(d / "ds"), str(second)]
    assert tr["dataset"]["train_tiles"] == rep.train_tiles + rep2.train_tiles
    # datasets cut with another tiling cannot train together: one line naming the fix, nothing written
    other = tmp_path / "ds3"
    prepare_dataset(
        d / "scene" / "image.tif", d / "scene" / "truth.gpkg", other, tile_size=96, gsd_m=0.5, overlap_px=32
    )
    capsys.readouterr()
    code = train_main(
        [
            "finetune",
            str(d / "ds"),
            str(other),
            "--from",
            str(d / "base" / "last.pt"),
            "--out",
            str(tmp_path / "r3"),
            "--quiet",
        ]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "tile_size" in err[0] and "--tile-size" in err[0]
    assert not (tmp_path / "r3").exists()


def test_finetuned_model_keeps_the_base_models_export_settings():
    """From the default ONNX: its tile, TTA, footprint source, threshold and int8/float16 storage."""

    proto = onnx.load(str(DEFAULT_MODEL), load_external_data=False)
    meta = metadata_of(proto)
    got = base_export_settings("default")
    assert got["tile_size"] == meta["tile_size"] and got["tta"] == meta["tta"]
    assert got["footprint_source"] == meta["footprint_source"]
    assert got["max_building_px"] == meta["max_building_px"]
    dtype = meta["architecture"]["weights_dtype"]
    assert got["int8_activations"] is ("QDQ" in dtype)  # statically quantised
    assert got["int8_conv_weights"] is (dtype.startswith("int8") and "QDQ" not in dtype)  # int8 storage
    assert base_export_settings(DEFAULT_MODEL) == got
    assert base_export_settings("some/run/last.pt") == {}
    # footprints and heights only (no X^OH tile): the trained footprint head, ROFE, becomes the default
    no_oh = {"tile_levels": {"train": {"N": 5, "H": 2}, "val": {"OH": 1}}}
    assert export_settings("default", no_oh)["footprint_source"] == "rofe"
    with_oh = {"tile_levels": {"train": {"N": 5, "OH": 1}}}
    assert export_settings("default", with_oh, 640) == {**got, "tile_size": 640}


def test_a_quantised_base_gives_a_quantised_model_calibrated_on_the_dataset(prepared, tmp_path):
    """A statically quantised base (QDQ) is fine-tuned in float and quantised again, with activation
    ranges from the dataset's own tiles."""
    import shutil

    from mlsbrn_train.checkpoints import load_model
    from mlsbrn_train.export import export_model

    d, rep = prepared
    loaded = load_model(d / "base" / "last.pt", "cpu")
    base = tmp_path / "q8.onnx"
    export_model(loaded.model, loaded.config, base, int8_activations=True, calibration_tiles=2)
    shutil.copy(d / "base" / "last.pt", tmp_path / "q8.pt")  # its checkpoint beside it
    assert export_settings(base, {"tile_levels": {"train": {"OH": 1}}})["int8_activations"] is True
    res = finetune(
        d / "ds", tmp_path / "run", base=base, steps=1, batch_size=1, evaluate=False, progress=False
    )
    meta = metadata_of(onnx.load(res.model))
    q = meta["architecture"]["quantization"]
    assert meta["architecture"]["weights_dtype"].startswith("int8 QDQ")
    assert q["calibration"] == f"MinMax on {min(32, rep.train_tiles)} tiles given"


def test_finetune_trains_the_loss_terms_of_the_heads_inference_uses():
    cfg = load_config(packaged_config("sensor_terraced"))
    m = cfg.model
    m.offset_field, m.offset_field_rois, m.offset_field_angle = True, True, True
    assert inference_loss_terms(m) == tuple(t for t in LOSS_TERMS if t not in ("offset", "offset_angle"))
    m.offset_field_rois = False  # RoI offsets from the offset head: it trains
    assert "offset" in inference_loss_terms(m) and "offset_angle" not in inference_loss_terms(m)
    m.offset_field = False  # no field: every head is used
    assert inference_loss_terms(m) == LOSS_TERMS
    meta = {"tile_size": 256, "gsd_m": 0.5}
    cfg.loss_terms = ("offset_field",)  # a base whose last stage trained one head
    ft = finetune_config(cfg, Path("ds"), meta, steps=10)
    assert ft.loss_terms == ()  # () = every term
    m.offset_field, m.offset_field_rois = True, True
    ft = finetune_config(cfg, Path("ds"), meta, steps=10)
    assert set(ft.loss_terms) == set(LOSS_TERMS) - {"offset", "offset_angle"}
    # loss weights over the base's: the fine-tuning config's only, the base's config stays as it was
    ft = finetune_config(cfg, Path("ds"), meta, steps=10, loss_weights={"height": 4, "rofe": "2.5"})
    assert ft.model.loss_weights.weight_of("height") == 4.0 and ft.model.loss_weights.rofe == 2.5
    assert cfg.model.loss_weights.height == 32.0 and ft.model.loss_weights.box == cfg.model.loss_weights.box
    # a weight of a term this fine-tune does not train (the RoI offset head: the field gives the offsets)
    with pytest.warns(UserWarning, match="does not train offset"):
        finetune_config(cfg, Path("ds"), meta, steps=10, loss_weights={"offset": 4})
