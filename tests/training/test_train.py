"""Training loop: every level trains, logs, checkpoints; resume is exact; configs; CLI."""

import csv
import dataclasses
import json

import pytest
import torch
from mlsbrn_train.checkpoints import init_from_checkpoint, load_model
from mlsbrn_train.cli import main
from mlsbrn_train.config import (
    DataConfig,
    ModelConfig,
    ScheduleConfig,
    TrainConfig,
    config_from_dict,
    list_packaged,
    load_config,
    packaged_config,
)
from mlsbrn_train.model import build_model
from mlsbrn_train.run_setup import lr_lambda
from mlsbrn_train.train import train
from train_fixtures import toy_sample, with_level, write_bonai

from mlsbrn_geo.errors import InputError

TINY = ModelConfig(
    backbone="tiny", fpn_channels=32, anchor_scale=4.0, roi_batch_per_image=64, rpn_batch_per_image=64
)
LEVELS = ["OH", "H", "N"]


def _cfg(steps=4, **kw):
    return TrainConfig(
        model=TINY,
        data=DataConfig(tile_size=96),
        schedule=ScheduleConfig(steps=steps, batch_size=2, warmup_iters=2, **kw),
        log_every=1,
        ckpt_every=2,
    )


def _source(i):
    return with_level(toy_sample(i % 5, size=96, n=2, side=(20, 30)), LEVELS[i % 3])


def test_tiny_trains_at_every_level(tmp_path):
    last = train(_cfg(steps=3), tmp_path, source=_source, progress=False)
    assert all(v == v for v in last.values())  # no NaN
    rows = list(csv.DictReader(open(tmp_path / "losses.csv")))
    assert len(rows) == 3
    for term in (
        "rpn_objectness",
        "box_cls",
        "roof_mask",
        "offset",
        "rofe",
        "height",
        "off_nadir",
        "offset_angle",
        "lr",
    ):
        assert term in rows[0]
    assert (tmp_path / "last.pt").is_file() and (tmp_path / "config.json").is_file()
    assert any(p.name.startswith("events") for p in (tmp_path / "tb").iterdir())


def test_resume_continues_with_identical_state(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    train(_cfg(steps=4), a, source=_source, progress=False)
    train(_cfg(steps=4), b, source=_source, progress=False, max_steps=2)
    train(_cfg(steps=4), b, source=_source, progress=False, resume=True)
    sa = torch.load(a / "last.pt", weights_only=False)
    sb = torch.load(b / "last.pt", weights_only=False)
    assert sa["step"] == sb["step"] == 4
    for k, v in sa["model"].items():
        torch.testing.assert_close(sb["model"][k], v, rtol=0, atol=1e-6, msg=k)
    assert sa["scheduler"] == sb["scheduler"]
    assert torch.equal(sa["rng"]["torch"], sb["rng"]["torch"])
    ra = list(csv.DictReader(open(a / "losses.csv")))
    rb = list(csv.DictReader(open(b / "losses.csv")))
    assert [r["step"] for r in rb] == ["1", "2", "3", "4"]
    for x, y in zip(ra, rb):
        assert float(x["total"]) == pytest.approx(float(y["total"]), rel=1e-5)


def test_resume_without_checkpoint_is_explained(tmp_path):
    with pytest.raises(InputError, match="no checkpoint"):
        train(_cfg(), tmp_path, source=_source, progress=False, resume=True)


def test_schedule_warmup_and_steps():
    f = lr_lambda(_cfg(steps=100, milestones=(0.5, 0.9)))
    assert f(0) == pytest.approx(0.001)
    assert f(1) > f(0) and f(2) == pytest.approx(1.0)
    assert f(49) == 1.0 and f(50) == pytest.approx(0.1) and f(95) == pytest.approx(0.01)


def test_packaged_configs_load():
    names = list_packaged()
    for name in ("tiny", "cpu_small", "default_cpu", "paper", "loft_foa"):
        assert name in names
        cfg = load_config(packaged_config(name))
        assert cfg.data.tile_size % 32 == 0
    assert load_config(packaged_config("paper")).model.offset_convs == 10
    loft = load_config(packaged_config("loft_foa")).model
    assert not (loft.pbc or loft.rofe or loft.height)


def test_config_base_applies_only_what_differs(tmp_path):
    grey = load_config(packaged_config("sensor_grey"))
    trees = load_config(packaged_config("sensor_grey_trees"))  # base: sensor_grey.yaml
    assert trees.data.augment.sensor.tree_groups == 0.5 != grey.data.augment.sensor.tree_groups
    same_sensor = dataclasses.replace(
        trees.data.augment.sensor, tree_groups=grey.data.augment.sensor.tree_groups
    )
    assert same_sensor == grey.data.augment.sensor
    assert (trees.schedule, trees.model, trees.seed) == (grey.schedule, grey.model, grey.seed)

    (tmp_path / "a.yaml").write_text("base: sub/b.yaml\nschedule: {steps: 7}\n")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "b.yaml").write_text("seed: 3\nschedule: {steps: 5, batch_size: 4}\n")
    cfg = load_config(tmp_path / "a.yaml")
    assert (cfg.seed, cfg.schedule.steps, cfg.schedule.batch_size) == (3, 7, 4)

    (tmp_path / "sub" / "b.yaml").write_text("base: ../a.yaml\n")
    with pytest.raises(InputError, match="loops"):
        load_config(tmp_path / "a.yaml")
    (tmp_path / "a.yaml").write_text("base: missing.yaml\n")
    with pytest.raises(InputError, match="missing.yaml not found"):
        load_config(tmp_path / "a.yaml")


def test_bad_config_is_explained(tmp_path):
    with pytest.raises(InputError, match="unknown keys.*bakbone"):
        config_from_dict({"model": {"bakbone": "resnet18"}})
    with pytest.raises(InputError, match="data.annotations"):
        config_from_dict({"data": {"kind": "coco"}})
    with pytest.raises(InputError, match="multiple of 32"):
        config_from_dict({"data": {"tile_size": 100}})


def test_cli_train_on_coco_split_then_evaluate_and_export(tmp_path, capsys):
    samples = [toy_sample(i, size=96, n=2, side=(20, 30)) for i in range(4)]
    ann = write_bonai(tmp_path, samples)
    assert (
        main(["split", str(ann), "-o", str(tmp_path / "split.json"), "--fractions", "0.5", "0.25", "0.25"])
        == 0
    )
    cfg = {
        "name": "cli-test",
        "log_every": 1,
        "ckpt_every": 10,
        "model": {"backbone": "tiny", "fpn_channels": 32, "anchor_scale": 4},
        "data": {
            "kind": "coco",
            "annotations": str(tmp_path / "split.json"),
            "images": str(tmp_path / "images"),
            "tile_size": 96,
        },
        "schedule": {"steps": 2, "batch_size": 2, "warmup_iters": 1},
    }
    (tmp_path / "cfg.json").write_text(json.dumps(cfg))  # JSON is valid YAML
    (tmp_path / "cfg.yaml").write_text(json.dumps(cfg))
    out = tmp_path / "run"
    assert main(["train", str(tmp_path / "cfg.yaml"), "--out", str(out), "--quiet"]) == 0
    assert load_model(out / "last.pt").step == 2
    res = tmp_path / "eval.json"
    assert main(["evaluate", str(out / "last.pt"), "--data", str(ann), "--json", str(res), "--quiet"]) == 0
    summary = json.loads(res.read_text())
    assert {
        "strict",
        "reference",
        "offset_epe_px",
        "height_mae_m",
        "offset_angle_mae_deg",
        "n_images",
    } <= set(summary)
    assert summary["n_images"] == 4
    assert main(["export", str(out / "last.pt"), "-o", str(tmp_path / "m.onnx")]) == 0
    capsys.readouterr()
    assert (
        main(["export", str(out / "last.pt"), "-o", str(tmp_path / "m.onnx")]) != 0
    )  # exists, no --overwrite
    assert "exists" in capsys.readouterr().err
    assert main(["train", str(tmp_path / "missing.yaml")]) != 0


def test_evaluate_on_a_synthetic_test_split(tmp_path):
    pytest.importorskip("mlsbrn_geo.synthetic")
    from mlsbrn_train.evaluate import evaluate_model

    cfg = _cfg(steps=1)
    cfg.data = DataConfig(tile_size=128, styles=("suburb",))
    train(cfg, tmp_path, progress=False, tensorboard=False)  # on-the-fly synthetic data
    out = tmp_path / "eval.json"
    summary = evaluate_model(tmp_path / "last.pt", n_synthetic=2, json_out=str(out), progress=False)
    assert summary["n_images"] == 2 and "synthetic" in summary["data"]
    assert json.loads(out.read_text())["strict"]["tp"] == summary["strict"]["tp"]


def test_non_finite_step_is_skipped(tmp_path):
    def source(i):
        s = toy_sample(i, size=96, n=2, side=(20, 30))
        if i == 2:  # step 1 (batch of 2): a NaN height makes the height loss NaN
            s.buildings[0].height_m = float("nan")
        return s

    with pytest.warns(UserWarning, match="update skipped"):
        train(_cfg(steps=3), tmp_path, source=source, progress=False, tensorboard=False)
    state = torch.load(tmp_path / "last.pt", weights_only=False)
    assert state["step"] == 3
    assert all(torch.isfinite(v).all() for v in state["model"].values() if v.is_floating_point())


def test_adamw_optimizer_trains_and_bad_name_is_explained(tmp_path):
    from mlsbrn_train.run_setup import make_optimizer

    cfg = _cfg(steps=2, optimizer="adamw", lr=2e-4)
    last = train(cfg, tmp_path, source=_source, progress=False, tensorboard=False)
    assert all(v == v for v in last.values())
    state = torch.load(tmp_path / "last.pt", weights_only=False)
    assert "exp_avg" in next(iter(state["optimizer"]["state"].values()))  # Adam moments, not SGD momentum
    from mlsbrn_train.model import build_model

    with pytest.raises(InputError, match="optimizer must be"):
        make_optimizer(build_model(TINY), _cfg(optimizer="lion"))


def test_activity_monitor_sees_dead_heads_and_training_warns(tmp_path, monkeypatch):
    from mlsbrn_train.model import build_model
    from mlsbrn_train.train import ActivityMonitor

    model = build_model(TINY).eval()
    mon = ActivityMonitor(model)
    with torch.no_grad():
        model(torch.rand(1, 3, 96, 96) * 255)
    alive = mon.read()
    assert set(alive) == {"rpn_active", "box_active"} and alive["rpn_active"] > 0.1 and not mon.collapsed
    with torch.no_grad():  # what one huge update does: every pre-activation negative
        for conv in model.rpn.head.conv.modules():
            if isinstance(conv, torch.nn.Conv2d):
                conv.bias.fill_(-1e4)
        model.roi_heads.box_head.fc7.bias.fill_(-1e4)
        model(torch.rand(1, 3, 96, 96) * 255)
    dead = mon.read()
    assert dead["rpn_active"] == 0.0 and dead["box_active"] == 0.0 and mon.collapsed
    mon.remove()

    # the training loop logs the fractions and warns once on a collapse (the detection itself is tested above)
    monkeypatch.setattr(ActivityMonitor, "collapsed", property(lambda self: True))
    with pytest.warns(UserWarning, match="heads have collapsed") as record:
        train(_cfg(steps=3), tmp_path, source=_source, progress=False, tensorboard=False)
    assert sum("collapsed" in str(r.message) for r in record) == 1
    rows = list(csv.DictReader(open(tmp_path / "losses.csv")))
    assert "rpn_active" in rows[0] and "box_active" in rows[0]


def test_resumed_log_keeps_earlier_rows_when_columns_change(tmp_path):
    (tmp_path / "losses.csv").write_text("step,total\n1,5.0\n2,4.0\n")
    from mlsbrn_train.train import _Logger

    log = _Logger(tmp_path, tensorboard=False)
    log.log(3, {"total": 3.0, "rpn_active": 0.5})
    log.close()
    rows = list(csv.DictReader(open(tmp_path / "losses.csv")))
    assert [r["step"] for r in rows] == ["1", "2", "3"]
    assert rows[0]["total"] == "5.0" and rows[0]["rpn_active"] == "" and rows[2]["rpn_active"] == "0.5"


def test_evaluate_cli_bad_off_nadir_range_is_explained(capsys):
    assert main(["evaluate", "missing.pt", "--off-nadir", "5,40,7"]) != 0
    assert "give one number or LO,HI" in capsys.readouterr().err


def test_init_from_copies_weights_except_skipped_and_changed_heads(tmp_path):
    train(_cfg(steps=2), tmp_path / "a", source=_source, progress=False)
    src = torch.load(tmp_path / "a" / "last.pt", weights_only=False)["model"]
    cfg = _cfg(steps=1)
    cfg.init_from = str(tmp_path / "a" / "last.pt")
    cfg.init_skip = ("angle_head.",)
    cfg.model = dataclasses.replace(TINY, pbc_norm=True)  # the trained run had no GroupNorm in PBC
    torch.manual_seed(123)
    model = build_model(cfg.model)
    fresh = {k: v.clone() for k, v in model.state_dict().items()}
    rep = init_from_checkpoint(model, cfg.init_from, cfg.init_skip)
    got = model.state_dict()
    assert rep["loaded"] and all(torch.equal(got[k], src[k]) for k in rep["loaded"])
    assert rep["skipped"] and all(k.startswith("angle_head.") for k in rep["skipped"])
    assert all(torch.equal(got[k], fresh[k]) for k in rep["skipped"] + rep["missing"] + rep["mismatched"])
    # the nadir head gained GroupNorm layers the checkpoint lacks: those start fresh, the rest of it loads
    assert any(k.startswith("nadir_head.") for k in rep["missing"])
    assert any(k.startswith("nadir_head.") for k in rep["loaded"])
    # train() uses it: after 0 updates at lr 0 the backbone equals the checkpoint's
    out = tmp_path / "b"
    train(
        dataclasses.replace(_cfg(steps=1, lr=0.0), init_from=cfg.init_from),
        out,
        source=_source,
        progress=False,
    )
    b = torch.load(out / "last.pt", weights_only=False)["model"]
    k = next(k for k in b if k.startswith("backbone.") and b[k].dtype.is_floating_point)
    torch.testing.assert_close(b[k], src[k], rtol=0, atol=1e-6)


def test_init_from_missing_checkpoint_is_explained(tmp_path):
    with pytest.raises(InputError, match="init_from.*not found"):
        init_from_checkpoint(build_model(TINY), tmp_path / "nope.pt")


def test_checkpoint_config_without_pbc_norm_reads_as_trained():
    """Checkpoints from before ``pbc_norm`` existed were trained with GroupNorm in the PBC heads."""
    assert config_from_dict({}).model.pbc_norm is False
    assert config_from_dict({"model": {}}, legacy=True).model.pbc_norm is True
    assert config_from_dict({"model": {"pbc_norm": False}}, legacy=True).model.pbc_norm is False
    assert config_from_dict({"model": {}}, legacy=True).model.pbc_angle_tanh is True
    # written after pbc_norm existed but before pbc_angle_tanh: trained without the tanh
    assert config_from_dict({"model": {"pbc_norm": False}}, legacy=True).model.pbc_angle_tanh is False
    assert config_from_dict({}).model.pbc_angle_tanh is False
    assert config_from_dict({"model": {}}, legacy=True).model.pbc_leaky is False
