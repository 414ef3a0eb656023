"""ONNX export of the contract: loads in onnxruntime, metadata validates, torch/onnxruntime parity."""

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from mlsbrn_train.config import (
    DataConfig,
    ModelConfig,
    ScheduleConfig,
    TrainConfig,
    load_config,
    packaged_config,
)
from mlsbrn_train.export import export_model, store_conv_weights_int8
from mlsbrn_train.model import build_model
from mlsbrn_train.train import train
from train_fixtures import toy_sample

from mlsbrn_geo.contract import INPUT_NAME, MIN_SCORE_NAME, OUTPUT_NAMES, ModelMetadata

# Parity tolerances (float32, same detections): boxes 1e-2 px, probabilities 1e-3, offsets 1e-2 px,
# heights 1e-2 m, image angles 1e-4.
TOL = {
    "boxes": 1e-2,
    "scores": 1e-3,
    "roof_masks": 1e-3,
    "footprint_masks": 1e-3,
    "offsets": 1e-2,
    "heights": 1e-2,
    "off_nadir_tan": 1e-4,
    "offset_angle_sincos": 1e-4,
}


def _parity(model, path, image):
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == [INPUT_NAME]
    assert [o.name for o in sess.get_outputs()] == OUTPUT_NAMES
    got = dict(zip(OUTPUT_NAMES, sess.run(OUTPUT_NAMES, {INPUT_NAME: image})))
    with torch.no_grad():
        ref = {k: v.numpy() for k, v in model.eval()(torch.from_numpy(image))[0].items()}
    assert got["boxes"].shape == ref["boxes"].shape, "different number of detections"
    for name in OUTPUT_NAMES:
        assert got[name].shape == ref[name].shape, name
        if got[name].size:
            assert np.abs(got[name] - ref[name]).max() <= TOL[name], name
    return got


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    d = tmp_path_factory.mktemp("exp")
    cfg = TrainConfig(
        # rofe_warp: the GridSample of the warped ROFE must export and match too; the offset field with
        # the image angle and the per-building offsets taken from it (RoIAlign of the field) and
        # projected onto that angle as well
        model=ModelConfig(
            backbone="tiny",
            fpn_channels=32,
            anchor_scale=4.0,
            rofe_warp=True,
            offset_field=True,
            offset_field_channels=16,
            offset_field_rois=True,
            offset_project=True,
        ),
        data=DataConfig(tile_size=128),
        schedule=ScheduleConfig(steps=3, batch_size=1, warmup_iters=1),
    )
    train(cfg, d, source=lambda i: toy_sample(i, size=128), progress=False, tensorboard=False)
    from mlsbrn_train.checkpoints import load_model

    model = load_model(d / "last.pt").model
    path = d / "m.onnx"
    meta = export_model(model, cfg, path, model_version="test")
    return model, cfg, path, meta


def test_export_metadata_validates(trained):
    _model, cfg, path, meta = trained
    props = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    back = ModelMetadata.from_props(props)
    assert back.tile_size == 128 and back.gsd_m == pytest.approx(0.6) and back.model_version == "test"
    assert back.modules == cfg.model.modules() and back.mask_size == 28
    assert onnx.load(str(path)).opset_import[0].version >= 17


def test_parity_random_and_scene(trained):
    model, _cfg, path, _meta = trained
    rng = np.random.default_rng(0)
    _parity(model, path, (rng.random((1, 3, 128, 128)) * 255).astype(np.float32))
    img = toy_sample(42, size=128).image.transpose(2, 0, 1)[None].astype(np.float32)
    got = _parity(model, path, img)
    assert got["scores"].shape[0] > 0
    assert got["roof_masks"].min() >= 0 and got["roof_masks"].max() <= 1


def test_min_score_drops_only_the_detections_below_it(trained):
    """The optional input defaults to the training threshold; a higher floor keeps exactly the detections
    scoring at or above it, each with the same masks, offsets and heights."""
    model, _cfg, path, _meta = trained
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (default,) = [i for i in onnx.load(str(path)).graph.initializer if i.name == MIN_SCORE_NAME]
    assert onnx.numpy_helper.to_array(default) == pytest.approx(model.roi_heads.score_thresh)
    assert [i.name for i in sess.get_overridable_initializers()] == [MIN_SCORE_NAME]
    img = toy_sample(42, size=128).image.transpose(2, 0, 1)[None].astype(np.float32)
    every = dict(zip(OUTPUT_NAMES, sess.run(OUTPUT_NAMES, {INPUT_NAME: img})))
    scores = every["scores"]
    assert len(scores) >= 4 and scores.max() > scores.min()
    floor = np.asarray(np.median(scores), dtype=np.float32)
    kept = dict(zip(OUTPUT_NAMES, sess.run(OUTPUT_NAMES, {INPUT_NAME: img, MIN_SCORE_NAME: floor})))
    keep = scores >= floor
    assert 0 < len(kept["scores"]) == int(keep.sum()) < len(scores)
    for name in OUTPUT_NAMES:
        want = every[name] if name in ("off_nadir_tan", "offset_angle_sincos") else every[name][keep]
        np.testing.assert_allclose(kept[name], want, atol=1e-5, err_msg=name)


@pytest.mark.slow
def test_cpu_small_config_exports_with_parity(tmp_path):
    cfg = load_config(packaged_config("cpu_small"))
    cfg.data.tile_size = 256  # same network; a smaller tile keeps the test quick
    torch.manual_seed(0)
    model = build_model(cfg.model, gsd_m=cfg.data.gsd_m).eval()
    path = tmp_path / "cpu_small.onnx"
    export_model(model, cfg, path)
    img = toy_sample(1, size=256, n=6).image.transpose(2, 0, 1)[None].astype(np.float32)
    _parity(model, path, img)


def test_evaluate_runs_on_the_onnx_model(trained):
    from mlsbrn_train.evaluate import load_predictor, score_samples, summary_of

    _model, _cfg, path, _meta = trained
    pred = load_predictor(path)
    assert pred.metadata.tile_size == 128 and pred.metadata.modules["rofe"]
    samples = [toy_sample(5, size=128), toy_sample(6, size=96)]
    summary = summary_of(score_samples(pred, samples, score_threshold=0.4))
    assert summary["n_images"] == 2 and set(summary["strict"]) >= {"f1", "precision", "recall"}


def _same_outputs(path_a, path_b, px: float, frac: float, mask_tol: float) -> None:
    """Both files give nearly the same outputs on one toy image.

    Near-tied scores of this barely trained model may swap ranks, and a detection on the NMS / score edge
    may be replaced by a neighbour: each box is paired with its nearest twin and almost all must match."""
    img = toy_sample(42, size=128).image.transpose(2, 0, 1)[None].astype(np.float32)
    runs = [
        ort.InferenceSession(str(p), providers=["CPUExecutionProvider"]).run(OUTPUT_NAMES, {INPUT_NAME: img})
        for p in (path_a, path_b)
    ]
    a, b = (dict(zip(OUTPUT_NAMES, r)) for r in runs)
    assert (
        a["boxes"].shape[0] > 0
        and abs(a["boxes"].shape[0] - b["boxes"].shape[0]) <= 0.05 * a["boxes"].shape[0]
    )
    d = np.abs(a["boxes"][:, None, :] - b["boxes"][None, :, :]).max(axis=2)
    twin, gap = d.argmin(axis=1), d.min(axis=1)
    same = gap < px
    assert same.mean() >= frac, np.sort(gap)[-5:]
    assert np.abs(a["roof_masks"][same] - b["roof_masks"][twin[same]]).max() < mask_tol
    assert np.abs(a["off_nadir_tan"] - b["off_nadir_tan"]).max() < 1e-2


@pytest.mark.parametrize(
    "options, dtype, stored, max_ratio, px, frac, mask_tol",
    [
        (dict(fp16_weights=True), "float16", onnx.TensorProto.FLOAT16, 0.6, 0.5, 0.95, 0.05),
        # conv kernels int8; the box head's FC weights stay float16 (half), so not quite a quarter
        (dict(int8_conv_weights=True), "int8", onnx.TensorProto.INT8, 0.5, 1.0, 0.9, 0.1),
    ],
    ids=["fp16", "int8"],
)
def test_smaller_weights_shrink_the_file_and_keep_the_outputs(
    trained, tmp_path, options, dtype, stored, max_ratio, px, frac, mask_tol
):
    model, cfg, path, _meta = trained
    small = tmp_path / f"{dtype}.onnx"
    meta = export_model(model, cfg, small, model_version="test", **options)
    assert meta.architecture["weights_dtype"].startswith(dtype)
    assert small.stat().st_size < max_ratio * path.stat().st_size
    proto = onnx.load(str(small))
    assert any(i.data_type == stored for i in proto.graph.initializer)
    # no large weight is left in float32
    big = [
        i.name
        for i in proto.graph.initializer
        if i.data_type == onnx.TensorProto.FLOAT and np.prod(i.dims) >= 4096
    ]
    assert big == []
    _same_outputs(path, small, px=px, frac=frac, mask_tol=mask_tol)  # px from weight rounding alone


def test_int8_conv_kernels_dequantize_per_channel():
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(0)
    w = (
        rng.normal(size=(8, 4, 3, 3)).astype(np.float32)
        * np.arange(1, 9, dtype=np.float32)[:, None, None, None]
    )
    small = rng.normal(size=(2, 4, 1, 1)).astype(np.float32)  # under min_elements: stays float32
    graph = helper.make_graph(
        [
            helper.make_node("Conv", ["x", "w"], ["y"], pads=[1, 1, 1, 1]),
            helper.make_node("Conv", ["x", "s"], ["z"]),
        ],
        "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 4, 6, 6])],
        [
            helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 8, 6, 6]),
            helper.make_tensor_value_info("z", TensorProto.FLOAT, [1, 2, 6, 6]),
        ],
        [numpy_helper.from_array(w, "w"), numpy_helper.from_array(small, "s")],
    )
    proto = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    assert store_conv_weights_int8(proto, min_elements=100) == 1
    onnx.checker.check_model(proto)
    inits = {i.name: i for i in proto.graph.initializer}
    assert inits["w__int8"].data_type == TensorProto.INT8 and inits["s"].data_type == TensorProto.FLOAT
    # what the graph dequantizes is the kernel to within half a step of its own channel's scale
    q, scale = numpy_helper.to_array(inits["w__int8"]), numpy_helper.to_array(inits["w__scale"]).reshape(-1)
    err = np.abs(q * scale[:, None, None, None] - w).reshape(8, -1).max(1)
    assert np.all(err <= scale / 2 + 1e-7) and np.allclose(scale, np.abs(w).reshape(8, -1).max(1) / 127)
    x = rng.normal(size=(1, 4, 6, 6)).astype(np.float32)
    y = ort.InferenceSession(proto.SerializeToString(), providers=["CPUExecutionProvider"]).run(
        ["y"], {"x": x}
    )[0]
    ref = torch.nn.functional.conv2d(torch.from_numpy(x), torch.from_numpy(w), padding=1).numpy()
    assert np.abs(y - ref).max() < 0.02 * np.abs(ref).max()


def test_export_at_a_larger_tile_than_training(trained, tmp_path):
    model, cfg, _path, _meta = trained  # trained on 128 px tiles
    path = tmp_path / "big.onnx"
    meta = export_model(model, cfg, path, tile_size=256, max_building_px=100)
    assert meta.tile_size == 256 and meta.max_building_px == 100
    assert meta.training["tile_size"] == 128
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert sess.get_inputs()[0].shape == [1, 3, 256, 256]
    assert model.roi_heads.detections_per_img == cfg.model.detections_per_img  # caller's model untouched
    # limits scale with the tile area (4x): same outputs as a torch copy with the scaled limits
    import copy

    from mlsbrn_train.export import scale_limits_to_tile

    big = copy.deepcopy(model)
    scale_limits_to_tile(big, 4.0)
    assert big.roi_heads.detections_per_img == 4 * cfg.model.detections_per_img
    assert big.rpn._post_nms_top_n["testing"] == 4 * cfg.model.rpn_post_nms_test
    img = np.concatenate(
        [np.concatenate([toy_sample(k + 2 * j, size=128).image for k in range(2)], 1) for j in range(2)], 0
    )
    x = img.transpose(2, 0, 1)[None].astype(np.float32)
    got = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(["boxes"], {INPUT_NAME: x})[
        0
    ]
    with torch.no_grad():
        ref = big.eval()(torch.from_numpy(x))[0]["boxes"].numpy()
    assert (
        got.shape == ref.shape and got.shape[0] > cfg.model.detections_per_img
    )  # more than one tile's limit
    # same set of boxes (an untrained net has many tied scores, so the order may differ)
    d = np.abs(got[:, None, :] - ref[None, :, :]).max(-1).min(1)
    assert d.max() <= TOL["boxes"]
    with pytest.raises(ValueError, match="multiple of 32"):
        export_model(model, cfg, tmp_path / "bad.onnx", tile_size=200)


def test_checkpoint_at_a_larger_tile_evaluates_like_its_export(trained, tmp_path):
    from mlsbrn_train.evaluate import evaluate_model
    from mlsbrn_train.predictor import TorchPredictor

    model, cfg, path, _meta = trained
    ckpt = path.parent / "last.pt"
    big = tmp_path / "big.onnx"
    export_model(model, cfg, big, tile_size=256)
    pred = TorchPredictor.from_checkpoint(ckpt, tile_size=256)
    assert (
        pred.metadata.tile_size == 256
        and pred.model.roi_heads.detections_per_img == 4 * cfg.model.detections_per_img
    )
    kw = dict(n_synthetic=2, progress=False, styles=("suburb", "mixed"), off_nadir_deg=(5.0, 40.0))
    a = evaluate_model(ckpt, tile_size=256, **kw)
    b = evaluate_model(big, **kw)
    assert "off-nadir 5-40 deg" in a["data"] and "suburb,mixed" in a["data"] and "256 px" in a["data"]
    for proto in ("strict", "reference"):
        assert {k: a[proto][k] for k in ("tp", "fp", "fn")} == {k: b[proto][k] for k in ("tp", "fp", "fn")}
    assert a["strict"]["tp"] + a["strict"]["fn"] > 0  # the split has buildings
