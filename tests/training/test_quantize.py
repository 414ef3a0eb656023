"""Static int8 quantisation at export (``mlsbrn-train export --int8-activations``) and its round trip."""

from __future__ import annotations

import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from mlsbrn_train.config import load_config, packaged_config
from mlsbrn_train.export import export_model
from mlsbrn_train.onnx_weights import checkpoint_from_onnx
from mlsbrn_train.quantize import WEIGHTS_DTYPE, calibration_tiles, dataset_tiles
from train_fixtures import tiny_model_with_distinct_norms

from mlsbrn_geo.contract import METADATA_KEY
from mlsbrn_geo.errors import InputError


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A tiny GroupNorm model with distinct norm weights, exported float32 and statically quantised."""
    d = tmp_path_factory.mktemp("quant")
    cfg_path = packaged_config("tiny")
    model, cfg = tiny_model_with_distinct_norms(5)
    export_model(model, cfg, d / "f32.onnx")
    export_model(model, cfg, d / "q8.onnx", int8_activations=True, calibration_tiles=4)
    return d, cfg_path, model


def test_calibration_tiles_are_core_inputs_and_repeatable():
    a = calibration_tiles(128, 0.5, n_tiles=5)
    b = calibration_tiles(128, 0.5, n_tiles=5)
    assert len(a) == 5 and all(t.shape == (1, 3, 128, 128) and t.dtype == np.float32 for t in a)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert all(0.0 <= t.min() and t.max() <= 255.0 and t.std() > 1.0 for t in a)


def test_dataset_tiles_fit_the_exported_input_side(tmp_path):
    """Training tiles smaller than the exported graph's input are padded with zeros at the bottom and right
    (as the core pads edge tiles); larger ones are cropped."""
    from affine import Affine

    from mlsbrn_geo.raster import write_rgb_geotiff

    (tmp_path / "images").mkdir()
    rng = np.random.default_rng(0)
    pix = rng.integers(1, 255, (3, 48, 48)).astype(np.float32)
    write_rgb_geotiff(tmp_path / "images" / "a.tif", pix, "EPSG:32633", Affine(0.5, 0, 0, 0, -0.5, 0))
    (tmp_path / "train.json").write_text(json.dumps({"images": [{"id": 1, "file_name": "images/a.tif"}]}))
    same = dataset_tiles(tmp_path / "train.json", tmp_path)
    padded = dataset_tiles(tmp_path / "train.json", tmp_path, tile=64)
    cropped = dataset_tiles(tmp_path / "train.json", tmp_path, tile=32)
    assert same[0].shape == (1, 3, 48, 48) and np.array_equal(same[0][0], pix)
    assert padded[0].shape == (1, 3, 64, 64) and np.array_equal(padded[0][0, :, :48, :48], pix)
    assert not padded[0][0, :, 48:, :].any() and not padded[0][0, :, :, 48:].any()
    assert cropped[0].shape == (1, 3, 32, 32) and np.array_equal(cropped[0][0], pix[:, :32, :32])


def test_quantised_graph_runs_int8_convs_and_says_so(tiny):
    d, _, _ = tiny
    f32 = onnx.load(str(d / "f32.onnx"))
    q8 = onnx.load(str(d / "q8.onnx"))
    n_conv = sum(n.op_type == "Conv" for n in f32.graph.node)
    ops = [n.op_type for n in q8.graph.node]
    assert ops.count("QuantizeLinear") >= n_conv and "DequantizeLinear" in ops
    meta = json.loads({p.key: p.value for p in q8.metadata_props}[METADATA_KEY])
    assert meta["architecture"]["weights_dtype"] == WEIGHTS_DTYPE
    assert meta["architecture"]["quantization"]["convs"] == n_conv
    # every Conv kernel is stored as int8 (the file shrinks by the kernels' three quarters)
    inits = {i.name: i for i in q8.graph.initializer}
    producer = {o: n for n in q8.graph.node for o in n.output}
    kernels = {producer[n.input[1]].input[0] for n in q8.graph.node if n.op_type == "Conv"}
    assert kernels and all(inits[k].data_type == onnx.TensorProto.INT8 for k in kernels)
    assert (d / "q8.onnx").stat().st_size < (d / "f32.onnx").stat().st_size
    # onnxruntime runs it and it computes nearly what the float model computes
    x = calibration_tiles(128, 0.5, n_tiles=1, first_seed=123)[0]
    outs = {}
    for name in ("f32", "q8"):
        sess = ort.InferenceSession(str(d / f"{name}.onnx"), providers=["CPUExecutionProvider"])
        outs[name] = dict(zip([o.name for o in sess.get_outputs()], sess.run(None, {"image": x})))
    for key in ("off_nadir_tan", "offset_angle_sincos"):
        np.testing.assert_allclose(outs["q8"][key], outs["f32"][key], atol=0.05, err_msg=key)


def test_import_onnx_reads_a_quantised_graph(tiny, tmp_path):
    d, cfg_path, model = tiny
    report = checkpoint_from_onnx(d / "q8.onnx", tmp_path / "q8.pt", config=cfg_path)
    ref = checkpoint_from_onnx(d / "f32.onnx", tmp_path / "f32.pt", config=cfg_path)
    assert sorted(report.norms) == sorted(ref.norms) and report.norms
    assert sorted(report.named) == sorted(ref.named) and not report.unused
    own = model.state_dict()
    state = torch.load(tmp_path / "q8.pt", weights_only=False)["model"]
    for key in report.norms:  # float32 in both graphs: exact
        assert torch.equal(state[key], own[key]), key
    for key in report.named:  # int8 per output channel: within half a step of the channel's scale
        w = own[key]
        if w.ndim == 4:
            tol = float(w.abs().reshape(w.shape[0], -1).max(1).values.max()) / 127 / 2 + 1e-6
        else:
            tol = 1e-3 * float(w.abs().max() + 1)
        assert float((state[key] - w).abs().max()) <= tol, key


def test_int8_activations_refuse_the_weight_storage_options(tiny, tmp_path):
    d, cfg_path, model = tiny
    cfg = load_config(cfg_path)
    with pytest.raises(InputError, match="--int8-conv-weights"):
        export_model(model, cfg, tmp_path / "x.onnx", int8_activations=True, int8_conv_weights=True)
    assert not (tmp_path / "x.onnx").exists()
