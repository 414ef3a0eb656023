"""The dense offset field (heads.OffsetFieldHead), frozen-trunk stages (train_only, loss_terms) and
data.levels."""

import math

import pytest
import torch
from mlsbrn_train.checkpoints import init_from_checkpoint, load_model
from mlsbrn_train.cli import main
from mlsbrn_train.config import (
    DataConfig,
    ModelConfig,
    ScheduleConfig,
    TrainConfig,
    apply_inference_options,
    config_from_dict,
    parse_inference_options,
)
from mlsbrn_train.data.targets import collate, to_targets
from mlsbrn_train.model import build_model
from mlsbrn_train.model import heads as H
from mlsbrn_train.run_setup import freeze_except, make_source
from mlsbrn_train.train import train
from train_fixtures import toy_sample, with_level, write_bonai

from mlsbrn_geo.contract import ModelMetadata
from mlsbrn_geo.errors import InputError

TINY = dict(
    backbone="tiny", fpn_channels=32, anchor_scale=4.0, roi_batch_per_image=64, rpn_batch_per_image=64
)
FIELD = dict(TINY, offset_field=True, offset_field_channels=16, offset_field_dilations=(1, 2))


def _train_toy(cfg, out):
    train(
        cfg,
        out,
        source=lambda i: toy_sample(i, size=96, n=2, side=(20, 30)),
        progress=False,
        tensorboard=False,
    )


def _batch(levels, size=128):
    return collate([to_targets(with_level(toy_sample(i, size=size), lev)) for i, lev in enumerate(levels)])


def test_field_targets_cover_roof_cells_with_their_building_offset():
    masks = torch.zeros((2, 16, 16), dtype=torch.uint8)
    masks[0, 0:8, 0:8] = 1  # building 0: top-left quarter
    masks[1, 4:12, 4:12] = 1  # building 1 overlaps it, painted later
    offs = torch.tensor([[16.0, -32.0], [8.0, 4.0]])
    tgt, cells = H.field_targets(masks, offs, (4, 4))  # 4 px cells
    assert cells.tolist() == [[1, 1, 0, 0], [1, 1, 1, 0], [0, 1, 1, 0], [0, 0, 0, 0]]
    assert tgt[:, 0, 0].tolist() == [1.0, -2.0]  # offset / FIELD_SCALE (16 px)
    assert tgt[:, 1, 1].tolist() == [0.5, 0.25]  # the later building wins where roofs overlap
    assert float(tgt[:, 3, 3].abs().sum()) == 0.0
    empty_t, empty_c = H.field_targets(masks[:0], offs[:0], (4, 4))
    assert float(empty_t.abs().sum()) == 0.0 and float(empty_c.sum()) == 0.0


def test_image_offset_and_angle_follow_the_roof_weighted_field():
    pred = torch.zeros((1, 3, 8, 8))
    pred[0, 2] = -20.0  # no roof ...
    pred[0, 2, :4] = 20.0  # ... except the top half, whose field says (3, 4) px
    pred[0, 0, :4], pred[0, 1, :4] = 3.0 / H.FIELD_SCALE, 4.0 / H.FIELD_SCALE
    pred[0, 0, 4:], pred[0, 1, 4:] = -50.0, 50.0  # ignored: no roof there
    v = H.field_image_offset(pred)
    assert torch.allclose(v, torch.tensor([[3.0, 4.0]]), atol=1e-4)
    sc = H.offset_to_sincos(v)[0]
    assert math.isclose(
        math.degrees(math.atan2(float(sc[0]), float(sc[1]))), math.degrees(math.atan2(4, 3)), abs_tol=1e-3
    )
    # the same convention as the training targets: the toy sample's offsets point along its offset angle
    _, t = to_targets(toy_sample(0, offset_angle_deg=130.0))
    assert torch.allclose(H.offset_to_sincos(t["offsets"].mean(0)), t["offset_angle_sincos"], atol=1e-4)


def test_roi_offsets_average_the_field_over_the_roof_mask():
    pred = torch.zeros((1, 3, 16, 16))  # stride 4: a 64 x 64 image
    pred[0, 0, :, :8] = 10.0 / H.FIELD_SCALE  # left half of the image: dx 10 px
    pred[0, 1, :, 8:] = -6.0 / H.FIELD_SCALE  # right half: dy -6 px
    boxes = [torch.tensor([[0.0, 0.0, 64.0, 64.0]])]
    left = torch.zeros((1, 1, 8, 8))
    left[..., :, :3] = 1.0
    right = torch.zeros((1, 1, 8, 8))
    right[..., :, 5:] = 1.0
    assert torch.allclose(H.field_roi_offsets(pred, boxes, left), torch.tensor([[10.0, 0.0]]), atol=0.05)
    assert torch.allclose(H.field_roi_offsets(pred, boxes, right), torch.tensor([[0.0, -6.0]]), atol=0.05)


def test_project_offsets_keeps_the_length_along_the_direction():
    d = H.sincos_to_direction(torch.tensor([[1.0, 0.0], [0.0, 1.0]]))  # 90 deg: +y; 0 deg: +x
    assert d.tolist() == [[0.0, 1.0], [1.0, 0.0]]
    v = H.project_offsets(torch.tensor([[3.0, 4.0], [-2.0, 5.0]]), d)
    assert v.tolist() == [[0.0, 4.0], [0.0, 0.0]]  # the second one points against the image's lean


@pytest.mark.parametrize("level", ["OH", "H", "N"])
def test_field_loss_trains_on_oh_images_only(level):
    torch.manual_seed(0)
    model = build_model(ModelConfig(**FIELD)).train()
    losses = model(*_batch([level, level]))
    assert "offset_field" in losses
    params = list(model.offset_field_head.parameters())
    grads = torch.autograd.grad(losses["offset_field"], params, allow_unused=True)
    gnorm = sum(float(g.abs().sum()) for g in grads if g is not None)
    if level == "OH":
        assert float(losses["offset_field"].detach()) > 0 and gnorm > 0
    else:
        assert float(losses["offset_field"].detach()) == 0.0 and gnorm == 0.0


def test_loss_terms_skip_the_detection_heads(monkeypatch):
    model = build_model(ModelConfig(**FIELD)).train()

    def boom(*a, **k):
        raise AssertionError("the RPN ran although no detection term was asked for")

    monkeypatch.setattr(model.rpn, "forward", boom)
    losses = model(*_batch(["OH"]), loss_terms=("offset_field",))
    assert set(losses) == {"offset_field"}
    with pytest.raises(AssertionError, match="RPN ran"):
        model(*_batch(["OH"]), loss_terms=("offset_field", "box_cls"))


def test_inference_angle_and_roi_offsets_come_from_the_field():
    torch.manual_seed(0)
    model = build_model(ModelConfig(**FIELD, score_thresh=0.0)).eval()
    image = torch.rand(1, 3, 128, 128) * 255
    angle_calls = []
    hook = model.angle_head.register_forward_hook(lambda *a: angle_calls.append(1))
    with torch.no_grad():
        _, feats = model._features(image)
        field = model.offset_field_head(feats["0"])
        out = model(image)[0]
        assert not angle_calls  # the field supplies the angle: the PBC angle head is not run
        hook.remove()
        want = H.offset_to_sincos(H.field_image_offset(field))[0]
        assert torch.allclose(out["offset_angle_sincos"], want, atol=1e-5)
        assert not torch.allclose(
            out["offset_angle_sincos"], H.OffsetAngleHead.unit(model.angle_head(feats["0"]))[0]
        )
        k = out["boxes"].shape[0]
        assert k > 0
        rois = H.field_roi_offsets(field, [out["boxes"]], out["roof_masks"])
        assert not torch.allclose(out["offsets"], rois, atol=1e-3)  # off: the RoI offset head's
        model.cfg.offset_field_rois = True
        out2 = model(image)[0]
        model.cfg.offset_field_gain = 1.5
        out_gain = model(image)[0]
        model.cfg.offset_field_gain = 1.0
        model.cfg.offset_project = True
        out3 = model(image)[0]
    assert torch.allclose(out2["offsets"], rois, atol=1e-3)
    # the gain scales the field's per-building offsets and nothing else
    assert torch.allclose(out_gain["offsets"], 1.5 * rois, atol=1e-3)
    assert torch.equal(out_gain["boxes"], out2["boxes"]) and torch.equal(out_gain["heights"], out2["heights"])
    # projected: every offset lies along the image direction the model outputs, with its length there
    d = H.sincos_to_direction(out3["offset_angle_sincos"])
    assert torch.allclose(out3["offsets"], H.project_offsets(rois, d.expand(k, 2)), atol=1e-3)
    cross = out3["offsets"][:, 0] * d[1] - out3["offsets"][:, 1] * d[0]
    assert float(cross.abs().max()) < 1e-3 and float((out3["offsets"] @ d).min()) >= 0


@pytest.mark.parametrize("levels, runs", [(["OH", "N"], False), (["OH", "H"], True)])
def test_a_detector_stage_skips_the_field_unless_x_h_pseudo_boxes_need_its_angle(levels, runs):
    model = build_model(ModelConfig(**FIELD)).train()
    calls = []
    model.offset_field_head.register_forward_hook(lambda *a: calls.append(1))
    losses = model(*_batch(levels), loss_terms=("box_cls", "box_reg"))
    assert set(losses) == {"box_cls", "box_reg"} and float(losses["box_cls"].detach()) > 0
    assert bool(calls) == runs
    calls.clear()
    model(*_batch(levels))  # all terms: the field's own loss needs it
    assert calls
    model.eval()
    calls.clear()
    with torch.no_grad():
        model(_batch(levels)[0])
    assert calls  # inference always runs it


def test_freeze_except_and_a_frozen_trunk_stage(tmp_path):
    model = build_model(ModelConfig(**FIELD))
    n = freeze_except(model, ("offset_field_head.",))
    trains = [name for name, p in model.named_parameters() if p.requires_grad]
    assert n == len(trains) > 0 and all(t.startswith("offset_field_head.") for t in trains)
    with pytest.raises(InputError, match="matches no parameter"):
        freeze_except(model, ("rofe_head.",))  # the ROFE head is roi_heads.rofe_head.
    cfg = TrainConfig(
        model=ModelConfig(**FIELD),
        data=DataConfig(tile_size=96),
        schedule=ScheduleConfig(steps=3, batch_size=2, warmup_iters=1, optimizer="adamw", lr=1e-2),
        train_only=("offset_field_head.",),
        loss_terms=("offset_field",),
    )
    torch.manual_seed(0)
    before = build_model(cfg.model, gsd_m=0.6).state_dict()
    _train_toy(cfg, tmp_path)
    after = torch.load(tmp_path / "last.pt", weights_only=False)["model"]
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and all(k.startswith("offset_field_head.") for k in changed)
    header = (tmp_path / "losses.csv").read_text().splitlines()[0]
    assert "offset_field" in header and "box_cls" not in header


def test_config_checks_for_the_new_keys():
    with pytest.raises(InputError, match="loss_terms"):
        config_from_dict({"loss_terms": ["offset_feild"]})
    with pytest.raises(InputError, match="offset_field_rois needs"):
        config_from_dict({"model": {"offset_field_rois": True}})
    with pytest.raises(InputError, match="data.levels"):
        config_from_dict({"data": {"kind": "coco", "annotations": "a.json", "levels": ["X"]}})
    # older stored configs (no field keys) load with the field off
    assert config_from_dict({"model": {"pbc_norm": False}}, legacy=True).model.offset_field is False


def test_data_levels_draws_only_those_images(tmp_path):
    samples = [toy_sample(i, size=96, n=2, side=(20, 30)) for i in range(8)]
    ann = write_bonai(tmp_path, samples)
    split = tmp_path / "split.json"
    assert main(["split", str(ann), "-o", str(split), "--fractions", "0.25", "0.5", "0.25"]) == 0
    base = {"kind": "coco", "annotations": str(split), "images": str(tmp_path / "images"), "tile_size": 96}
    src = make_source(config_from_dict({"data": {**base, "levels": ["OH"]}}))
    drawn = [src(i) for i in range(12)]
    assert all(s.has_offsets and s.has_heights for s in drawn)
    assert len({s.name for s in drawn}) == 2  # the two X^OH images of the 8, again and again
    src_h = make_source(config_from_dict({"data": {**base, "levels": ["H"]}}))
    assert all(not s.has_offsets and s.has_heights for s in (src_h(i) for i in range(8)))


def test_inference_options_parse_apply_and_reach_the_checkpoint_and_export(tmp_path):
    assert parse_inference_options(
        ["offset_project=true", "offset_field_rois=off", "offset_field_gain=1.4"]
    ) == {
        "offset_project": True,
        "offset_field_rois": False,
        "offset_field_gain": 1.4,
    }
    for bad in ("offset_project", "height=true", "offset_project=maybe", "offset_field_gain=big"):
        with pytest.raises(InputError, match="--inference"):
            parse_inference_options([bad])
    with pytest.raises(InputError, match="offset_field_gain must be a positive number"):
        apply_inference_options(ModelConfig(**FIELD), {"offset_field_gain": 0.0})
    cfg = TrainConfig(
        model=ModelConfig(**FIELD),
        data=DataConfig(tile_size=96),
        schedule=ScheduleConfig(steps=1, batch_size=1, warmup_iters=1),
    )
    _train_toy(cfg, tmp_path)
    plain = load_model(tmp_path / "last.pt")
    assert not plain.model.cfg.offset_project
    projected = load_model(tmp_path / "last.pt", inference={"offset_project": True})
    assert projected.model.cfg.offset_project and projected.config.model.offset_project
    out = tmp_path / "m.onnx"
    args = ["export", str(tmp_path / "last.pt"), "-o", str(out), "--inference", "offset_project=true"]
    args += ["--inference", "offset_field_gain=1.25"]
    assert main(args + ["--footprint-source", "roof_offset", "--tta", "4", "--score-threshold", "0.35"]) == 0
    import onnx

    meta = ModelMetadata.from_props({p.key: p.value for p in onnx.load(str(out)).metadata_props})
    assert meta.architecture["inference"] == {
        "offset_field_angle": True,
        "offset_field_rois": False,
        "offset_project": True,
        "offset_field_gain": 1.25,
    }
    assert meta.architecture["heads"]["offset_field"] is True
    assert meta.footprint_source == "roof_offset" and meta.tta == 4 and meta.score_threshold == 0.35
    no_field = TrainConfig(model=ModelConfig(**TINY))
    with pytest.raises(InputError, match="needs a model with the offset field"):
        apply_inference_options(no_field.model, {"offset_field_rois": True})


def test_fuse_levels_upsamples_and_concatenates_onto_level_0():
    feats = {"0": torch.rand(2, 4, 16, 16), "1": torch.rand(2, 4, 8, 8), "2": torch.rand(2, 4, 4, 4)}
    assert H.fuse_levels(feats, ("0",)) is feats["0"]
    fused = H.fuse_levels(feats, ("0", "2"))
    assert fused.shape == (2, 8, 16, 16)
    assert torch.equal(fused[:, :4], feats["0"])
    # a constant coarse map stays that constant once upsampled
    feats["2"] = torch.full((2, 4, 4, 4), 3.0)
    assert torch.allclose(H.fuse_levels(feats, ("0", "2"))[:, 4:], torch.full((2, 4, 16, 16), 3.0))


def test_field_levels_feed_the_head_and_are_checked():
    torch.manual_seed(0)
    model = build_model(ModelConfig(**FIELD, offset_field_levels=("0", "2"))).eval()
    image = torch.rand(1, 3, 128, 128) * 255
    with torch.no_grad():
        il, feats = model._features(image)
        field = model.offset_field(il, feats)
        assert field.shape == (1, 3, 32, 32)
        feats2 = dict(feats, **{"2": feats["2"] + 1.0})  # a coarse level alone changes the field
        assert not torch.allclose(model.offset_field(il, feats2), field)
    with pytest.raises(InputError, match="offset_field_levels"):
        config_from_dict({"model": {"offset_field": True, "offset_field_levels": ["0", "pool"]}})


def test_own_field_encoder_skips_the_trunk_in_a_field_stage_and_starts_as_its_copy(tmp_path, monkeypatch):
    cfg = TrainConfig(
        model=ModelConfig(**FIELD, offset_field_encoder=True),
        data=DataConfig(tile_size=96),
        schedule=ScheduleConfig(steps=2, batch_size=2, warmup_iters=1, optimizer="adamw", lr=1e-2),
        train_only=("offset_field_head.", "offset_field_encoder."),
        loss_terms=("offset_field",),
    )
    torch.manual_seed(0)
    base = build_model(ModelConfig(**FIELD))
    torch.save({"format": "mlsbrn_train/1", "model": base.state_dict(), "config": {}}, tmp_path / "base.pt")
    model = build_model(cfg.model)
    rep = init_from_checkpoint(model, tmp_path / "base.pt", alias=("offset_field_encoder.=backbone.",))
    enc = model.offset_field_encoder.state_dict()
    assert rep["aliased"] and all(n.startswith("offset_field_encoder.") for n in rep["aliased"])
    assert all(torch.equal(v, base.backbone.state_dict()[k]) for k, v in enc.items())
    assert not any(n.startswith("offset_field_encoder.") for n in rep["missing"])
    # field-only training: the shared trunk does not run; inference: the field comes from the encoder
    model.train()

    def boom(*a, **k):
        raise AssertionError("the shared backbone ran in a field-only stage")

    monkeypatch.setattr(model.backbone, "forward", boom)
    losses = model(*_batch(["OH"]), loss_terms=("offset_field",))
    assert set(losses) == {"offset_field"} and torch.isfinite(losses["offset_field"])
    monkeypatch.undo()
    model.eval()
    image = torch.rand(1, 3, 128, 128) * 255
    with torch.no_grad():
        il, feats = model._features(image)
        want = model.offset_field_head(model.offset_field_encoder(il.tensors)["0"])
        assert torch.allclose(model.offset_field(il, feats), want)
    with pytest.raises(InputError, match="init_alias"):
        config_from_dict({"init_alias": ["offset_field_encoder."]})
