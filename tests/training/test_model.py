"""Network heads, pseudo boxes and multi-level loss gating."""

import numpy as np
import pytest
import torch
from mlsbrn_train import levels as lv
from mlsbrn_train.config import ModelConfig
from mlsbrn_train.data.targets import collate, to_targets
from mlsbrn_train.model import build_model
from mlsbrn_train.model import heads as H
from train_fixtures import toy_sample, with_level

from mlsbrn_geo.view import ViewGeometry

TINY = dict(
    backbone="tiny", fpn_channels=32, anchor_scale=4.0, roi_batch_per_image=64, rpn_batch_per_image=64
)


def test_rot90_feature_matches_torch_and_vector_rotation():
    x = torch.randn(2, 3, 9, 9)
    for k in range(4):
        assert torch.equal(H.rot90_feature(x, k), torch.rot90(x, k, dims=(2, 3)))
    # a vector between two marked pixels rotates like rotate_vectors says
    m = torch.zeros(1, 2, 9, 9)
    p0, d = np.array([2, 3]), np.array([4, 1])  # (x, y), (dx, dy)
    m[0, 0, p0[1], p0[0]] = 1
    m[0, 1, p0[1] + d[1], p0[0] + d[0]] = 1
    for k in range(4):
        r = H.rot90_feature(m, k)[0]
        a = np.argwhere(r[0].numpy())[0][::-1]  # (x, y)
        b = np.argwhere(r[1].numpy())[0][::-1]
        v = H.rotate_vectors(torch.tensor(d, dtype=torch.float32), k).numpy()
        np.testing.assert_allclose(b - a, v)


def test_offset_fusion_rule():
    t = torch.tensor([[0.3, -0.6], [-0.2, 0.1]])
    branches = torch.stack([H.rotate_vectors(t, k) for k in range(4)], 1)
    torch.testing.assert_close(H.OffsetHead.fuse(branches), t)
    # per axis: largest magnitude over branches, sign of the 0 deg branch
    b = branches.clone()
    b[0, 2] = H.rotate_vectors(torch.tensor([0.9, -0.1]), 2)  # branch 180 says |x| = 0.9
    fused = H.OffsetHead.fuse(b[:1])
    torch.testing.assert_close(fused, torch.tensor([[0.9, -0.6]]))


def test_encodings_round_trip():
    boxes = torch.tensor([[10.0, 20.0, 50.0, 100.0], [0.0, 0.0, 30.0, 30.0]])
    off = torch.tensor([[4.0, -12.0], [-3.0, 6.0]])
    enc = H.encode_offsets(off, boxes)
    torch.testing.assert_close(enc[0], torch.tensor([4 / 40 / 0.5, -12 / 80 / 0.5]))
    torch.testing.assert_close(H.decode_offsets(enc, boxes), off)
    h = torch.tensor([12.0, 30.0])
    gsd = torch.tensor([0.6, 0.5])
    torch.testing.assert_close(H.decode_heights(H.encode_heights(h, boxes, gsd), boxes, gsd), h)


def test_pseudo_boxes_match_view_geometry():
    heights = np.array([10.0, 25.0])
    view = ViewGeometry(off_nadir_deg=30.0, offset_angle_deg=120.0, gsd_m=0.5)
    phi = np.radians(view.offset_angle_deg)
    v = lv.pseudo_offsets_h(heights, view.gsd_m, view.tan_off_nadir, (np.sin(phi), np.cos(phi)))
    np.testing.assert_allclose(v, view.offset_px(heights), atol=1e-9)
    fb = torch.tensor([[50.0, 60.0, 80.0, 90.0], [5.0, 5.0, 25.0, 15.0]], dtype=torch.float64)
    boxes = lv.pseudo_boxes_h(fb, torch.as_tensor(v), (100, 100))
    for i in range(2):
        roof = fb[i].numpy() + np.tile(v[i], 2)
        exp = np.array(
            [min(fb[i, 0], roof[0]), min(fb[i, 1], roof[1]), max(fb[i, 2], roof[2]), max(fb[i, 3], roof[3])]
        )
        exp = np.clip(exp, 0, 100)
        np.testing.assert_allclose(boxes[i].numpy(), exp)
    n = lv.pseudo_boxes_n(fb, (1.2, 2.0), (100, 100))
    np.testing.assert_allclose(n[0].numpy(), [65 - 18, 75 - 30, 65 + 18, 100])  # 105 clipped
    assert float(n[1, 1]) == 0.0  # clipped


def test_level_and_gates():
    assert (
        lv.level_of(True, True) == "OH"
        and lv.level_of(False, True) == "H"
        and lv.level_of(False, False) == "N"
    )
    g = lv.gate_table(torch.tensor([0, 1, 2]))
    assert g["rofe"].tolist() == [1, 1, 1]
    assert g["rpn"].tolist() == [1, 1, 0] and g["height"].tolist() == [1, 1, 0]
    for term in ("box", "roof_mask", "offset", "off_nadir", "offset_angle"):
        assert g[term].tolist() == [1, 0, 0]


def _batch(levels, size=128):
    return collate([to_targets(with_level(toy_sample(i, size=size), lev)) for i, lev in enumerate(levels)])


ACTIVE = {
    "OH": {
        "rpn_objectness",
        "rpn_box",
        "box_cls",
        "box_reg",
        "roof_mask",
        "offset",
        "rofe",
        "height",
        "off_nadir",
        "offset_angle",
    },
    "H": {"rpn_objectness", "rpn_box", "rofe", "height"},
    "N": {"rofe"},
}


@pytest.mark.parametrize("level", ["OH", "H", "N"])
def test_loss_gating_gradients(level):
    torch.manual_seed(0)
    model = build_model(ModelConfig(**TINY)).train()
    losses = model(*_batch([level, level]))
    assert set(losses) == ACTIVE["OH"]
    params = [p for p in model.parameters() if p.requires_grad]
    for name, value in losses.items():
        grads = torch.autograd.grad(value, params, retain_graph=True, allow_unused=True)
        gnorm = sum(float(g.abs().sum()) for g in grads if g is not None)
        if name in ACTIVE[level]:
            assert torch.isfinite(value) and gnorm > 0, f"{level}: {name} should train"
        else:
            assert float(value.detach()) == 0.0 and gnorm == 0.0, f"{level}: {name} should be gated off"


def test_rofe_gradient_reaches_roof_and_offset_heads():
    torch.manual_seed(0)
    model = build_model(ModelConfig(**TINY)).train()
    losses = model(*_batch(["N"]))
    losses["rofe"].backward()
    roi = model.roi_heads
    assert any(float(p.grad.abs().sum()) > 0 for p in roi.roof_head.parameters() if p.grad is not None)
    assert any(float(p.grad.abs().sum()) > 0 for p in roi.offset_head.parameters() if p.grad is not None)


def test_mixed_batch_and_h_pseudo_boxes_use_detached_pbc():
    torch.manual_seed(0)
    model = build_model(ModelConfig(**TINY)).train()
    images, targets = _batch(["OH", "H", "N"])
    _, feats = model._features(images)
    tan, sc = model._image_heads(feats)
    det = lv.detection_targets(targets, tan, sc, (128, 128), model.cfg.pseudo_n_enlarge)
    assert not det[1]["boxes"].requires_grad
    v = lv.pseudo_offsets_h(
        targets[1]["heights"].numpy(), 0.6, float(tan[1].detach()), sc[1].detach().numpy()
    )
    exp = lv.pseudo_boxes_h(
        targets[1]["footprint_boxes"], torch.as_tensor(v, dtype=torch.float32), (128, 128)
    )
    torch.testing.assert_close(det[1]["boxes"], exp)
    torch.testing.assert_close(det[0]["boxes"], targets[0]["building_boxes"])
    losses = model(images, targets)
    assert all(torch.isfinite(v) for v in losses.values())
    assert float(losses["offset"]) > 0 and float(losses["height"]) > 0


def test_loft_foa_is_the_same_code_with_modules_off():
    cfg = ModelConfig(**TINY, pbc=False, rofe=False, height=False)
    model = build_model(cfg).train()
    losses = model(*_batch(["OH"]))
    assert set(losses) == {"rpn_objectness", "rpn_box", "box_cls", "box_reg", "roof_mask", "offset"}
    model.eval()
    with torch.no_grad():
        out = model(torch.rand(1, 3, 128, 128) * 255)[0]
    assert out["footprint_masks"].shape[1:] == (1, 28, 28) and out["off_nadir_tan"].shape == (1,)
    assert float(out["heights"].abs().sum()) == 0.0


def test_any_tile_size_and_outputs():
    model = build_model(ModelConfig(**TINY)).eval()
    for size in (96, 160):
        with torch.no_grad():
            out = model(torch.rand(1, 3, size, size) * 255)[0]
        k = out["boxes"].shape[0]
        assert out["scores"].shape == (k,) and out["offsets"].shape == (k, 2) and out["heights"].shape == (k,)
        assert out["offset_angle_sincos"].shape == (2,)
        if k:
            assert float(out["boxes"][:, 2].max()) <= size and float(out["roof_masks"].max()) <= 1.0


def test_bad_input_is_explained():
    model = build_model(ModelConfig(**TINY)).eval()
    with pytest.raises(ValueError, match=r"\[B, 3, H, W\]"):
        model(torch.zeros(3, 64, 64))


def test_roi_bucket_padding_leaves_losses_unchanged():
    batch = _batch(["OH", "H"])
    out = {}
    for bucket in (1, 32):
        torch.manual_seed(0)
        model = build_model(ModelConfig(**{**TINY, "roi_bucket": bucket})).train()
        torch.manual_seed(1)
        out[bucket] = {k: float(v.detach()) for k, v in model(*batch).items()}
    for k in out[1]:
        assert out[32][k] == pytest.approx(out[1][k], rel=1e-4, abs=1e-6), k


def test_pseudo_offsets_clamp_absurd_angles():
    v = lv.pseudo_offsets_h(np.array([10.0]), 0.5, 50.0, (0.0, 1.0))
    assert np.hypot(*v[0]) == pytest.approx(10.0 * lv.MAX_TAN / 0.5)
    assert np.allclose(lv.pseudo_offsets_h(np.array([10.0]), 0.5, -1.0, (0.0, 1.0)), 0.0)


@pytest.mark.parametrize("level", ["OH", "H", "N"])
def test_images_without_buildings_train(level):
    torch.manual_seed(0)
    model = build_model(ModelConfig(**TINY)).train()
    empty = toy_sample(0, size=96, n=1).copy(buildings=[])
    other = with_level(toy_sample(1, size=96, n=2, side=(20, 30)), level)
    for batch in ([empty, empty], [empty, other]):
        losses = model(*collate([to_targets(with_level(s, level)) for s in batch]))
        total = sum(losses.values())
        assert torch.isfinite(total)
        total.backward()


def test_pbc_heads_see_per_image_statistics_only_without_groupnorm():
    """The PBC heads end in a global pool: with GroupNorm before it, two images whose features differ by a
    per-image scale and shift pool to (almost) the same vector, so every image gets the same angles (the
    collapse of the first default model); without it the pooled vectors differ."""
    torch.manual_seed(0)
    f = torch.randn(1, 32, 32, 32)
    g = 3.0 * f + 0.5  # the same pattern, another per-image level and contrast
    for norm in (True, False):
        for head in (H.OffsetAngleHead(32, 16, 4, norm), H.OffNadirHead(32, 16, 6, norm)):
            with torch.no_grad():
                pf, pg = (head.body(x).mean((2, 3)) for x in (f, g))
            rel = float((pf - pg).norm() / pf.norm())
            assert (rel < 0.05) if norm else (rel > 0.5), (type(head).__name__, norm, rel)
    assert isinstance(build_model(ModelConfig(**TINY)).angle_head.body[1], torch.nn.ReLU)
    # no layer of the heads can go all dead: LeakyReLU between the FCs (ReLU as the legacy option)
    assert isinstance(build_model(ModelConfig(**TINY)).angle_head.fc[3], torch.nn.LeakyReLU)
    assert type(build_model(ModelConfig(**TINY, pbc_leaky=False)).nadir_head.fc[3]) is torch.nn.ReLU
    assert isinstance(build_model(ModelConfig(**TINY, pbc_norm=True)).angle_head.body[1], torch.nn.GroupNorm)


def test_rofe_warp_moves_the_roof_back_by_the_offset_and_trains_the_offset():
    m = 28
    roof = torch.zeros(1, 1, m, m)
    roof[0, 0, 10:16, 14:20] = 1.0  # rows y 10..15, columns x 14..19
    # roof = footprint + offset: an offset of +6 cells in x and -4 in y puts the footprint at x 8..13, y 14..19
    enc = torch.tensor([[2 * 6 / m, 2 * -4 / m]])
    out = H.warp_roof_to_footprint(roof, enc)[0, 0]
    want = torch.zeros(m, m)
    want[14:20, 8:14] = 1.0
    torch.testing.assert_close(out, want, atol=1e-5, rtol=0)
    # the roof at an encoded offset of (w/2, 0) in px: half the box (14 cells) in x
    half = H.warp_roof_to_footprint(
        roof, H.encode_offsets(torch.tensor([[10.0, 0.0]]), torch.tensor([[0, 0, 20.0, 30]]))
    )
    assert half[0, 0, 10:16, 0:6].min() > 0.99 and half[0, 0, :, 6:].max() < 1e-5
    head = H.RofeHead(2, 8, True, warp=True)
    enc = enc.clone().requires_grad_(True)
    logits = torch.full((1, 1, m, m), -4.0)
    logits[0, 0, 10:16, 14:20] = 4.0
    H.mask_loss(head(enc, logits), want[None], torch.ones(1)).backward()
    assert enc.grad is not None and float(enc.grad.abs().sum()) > 0  # through the broadcast offset channels
    assert H.RofeHead(2, 8, True).body[0].in_channels == 3 and head.body[0].in_channels == 4
    # the warped channel is a detached hint: with the other input channels cut, no gradient reaches either input
    with torch.no_grad():
        head.body[0].weight[:, :3] = 0.0
    enc.grad = None
    logits.requires_grad_(True)
    loss = H.mask_loss(head(enc, logits), want[None], torch.ones(1))
    assert not loss.requires_grad or all(
        g is None or float(g.abs().sum()) == 0.0
        for g in torch.autograd.grad(loss, [enc, logits], allow_unused=True)
    )


def test_loss_weights_apply_once_per_term():
    """Every loss term is its part's unweighted loss times its LossWeights field (the one place weights apply)."""
    from mlsbrn_train.config import LOSS_TERMS, TERM_WEIGHTS, LossWeights

    assert set(TERM_WEIGHTS) == set(LOSS_TERMS)
    images, targets = _batch(["OH", "H"])

    def losses(weights):
        torch.manual_seed(0)
        model = build_model(ModelConfig(**TINY, offset_field=True, loss_weights=weights)).train()
        torch.manual_seed(1)
        return model(images, targets)

    one = losses(LossWeights(**{f: 1.0 for f in set(TERM_WEIGHTS.values())}))
    default = losses(LossWeights())
    assert set(one) == set(default) == set(LOSS_TERMS)
    for term, v in default.items():
        torch.testing.assert_close(v, LossWeights().weight_of(term) * one[term])


def test_ignore_regions_mark_background_anchors_and_proposals_ignored():
    """Background anchors / proposals lying mostly inside an ignore box get label -1 (neither positive
    nor negative); ones matching a building, or outside, keep their labels."""
    model = build_model(ModelConfig(**TINY)).train()
    building = torch.tensor([[10.0, 10.0, 40.0, 40.0]])
    region = torch.tensor([[60.0, 60.0, 120.0, 120.0]])
    boxes = torch.tensor(
        [
            [10.0, 10.0, 40.0, 40.0],
            [70.0, 70.0, 90.0, 90.0],
            [100.0, 100.0, 140.0, 140.0],
            [150.0, 10.0, 170.0, 30.0],
        ]
    )
    target = {"boxes": building, "labels": torch.ones(1, dtype=torch.int64), "rpn_on": torch.tensor(1.0)}
    labels, _ = model.rpn.assign_targets_to_anchors([boxes], [{**target, "ignore_boxes": region}])
    assert labels[0].tolist() == [1.0, -1.0, 0.0, 0.0]  # the third lies a quarter inside: still negative
    plain, _ = model.rpn.assign_targets_to_anchors([boxes], [target])
    assert plain[0].tolist() == [1.0, 0.0, 0.0, 0.0]
    model.roi_heads._ignore_boxes = [region]
    _, lab = model.roi_heads.assign_targets_to_proposals(
        [boxes], [building], [torch.ones(1, dtype=torch.int64)]
    )
    assert lab[0].tolist() == [1, -1, 0, 0]
    model.roi_heads._ignore_boxes = None
    _, lab = model.roi_heads.assign_targets_to_proposals(
        [boxes], [building], [torch.ones(1, dtype=torch.int64)]
    )
    assert lab[0].tolist() == [1, 0, 0, 0]


def test_a_batch_with_ignore_regions_trains_and_keeps_the_regions_per_image():
    torch.manual_seed(0)
    model = build_model(ModelConfig(**TINY)).train()
    a = toy_sample(0, size=96, n=2, side=(20, 30))
    b = toy_sample(1, size=96, n=2, side=(20, 30))
    region = np.array([[50.0, 50.0], [90.0, 50.0], [90.0, 90.0], [50.0, 90.0]])
    a = a.copy(ignore_regions=[region, region + 200.0])  # the second lies off the tile: dropped
    ta, tb = to_targets(a)[1], to_targets(b)[1]
    assert ta["ignore_boxes"].tolist() == [[50.0, 50.0, 90.0, 90.0]] and tb["ignore_boxes"].shape == (0, 4)
    for level in ("OH", "H", "N"):
        losses = model(*collate([to_targets(with_level(s, level)) for s in (a, b)]))
        total = sum(losses.values())
        assert torch.isfinite(total)
        total.backward()
    assert model.roi_heads._ignore_boxes is None


def test_ignore_boxes_survive_degenerate_pseudo_box_filtering():
    """The per-building filter of :func:`levels.detection_targets` leaves ``ignore_boxes`` alone even when
    they happen to be as many as the buildings."""
    s = toy_sample(0, size=96, n=2, side=(20, 30))
    region = np.array([[50.0, 50.0], [90.0, 50.0], [90.0, 90.0], [50.0, 90.0]])
    _, t = to_targets(s.copy(ignore_regions=[region, region - 40.0]))
    t["footprint_boxes"][1] = torch.tensor([5.0, 5.0, 5.0, 5.0])  # degenerate: dropped
    t["level"] = torch.tensor(lv.LEVEL_INDEX["N"])
    out = lv.detection_targets([t], None, None, (96, 96), (1.2, 2.0))[0]
    assert out["boxes"].shape[0] == 1 and out["ignore_boxes"].shape == (2, 4)
