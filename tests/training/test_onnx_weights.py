"""``mlsbrn-train import-onnx``: a training checkpoint rebuilt from an exported model's initializers."""

from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest
import torch
from mlsbrn_train.cli import main as train_main
from mlsbrn_train.config import load_config, packaged_config
from mlsbrn_train.export import export_model
from mlsbrn_train.model.mlsbrn import build_model
from mlsbrn_train.onnx_weights import checkpoint_from_onnx
from train_fixtures import tiny_model_with_distinct_norms

from mlsbrn_geo.api import DEFAULT_MODEL
from mlsbrn_geo.errors import InputError


@pytest.fixture(scope="module")
def tiny_export(tmp_path_factory):
    """A tiny GroupNorm model with non-trivial norm weights, exported with int8 conv kernels."""
    d = tmp_path_factory.mktemp("onnxw")
    cfg_path = packaged_config("tiny")
    model, cfg = tiny_model_with_distinct_norms(3)
    path = d / "tiny.onnx"
    export_model(model, cfg, path, int8_conv_weights=True)
    return d, cfg_path, model, path


def _read(path):
    st = torch.load(path, weights_only=False)
    assert st["format"] == "mlsbrn_train/1"
    return st


def _model_of(path, cfg_path):
    cfg = load_config(cfg_path)
    model = build_model(cfg.model, gsd_m=cfg.data.gsd_m, load_pretrained=False)
    model.load_state_dict(_read(path)["model"])
    return model.eval()


def test_rebuilt_weights_equal_the_exported_ones(tiny_export):
    d, cfg_path, model, path = tiny_export
    report = checkpoint_from_onnx(path, d / "tiny.pt", config=cfg_path)
    own = model.state_dict()
    state = _read(d / "tiny.pt")["model"]
    assert report.norms, "no GroupNorm weight was traced through the graph"
    for key in report.norms:  # stored as float32 constants: exact
        assert torch.equal(state[key], own[key]), key
    for key in report.named:
        scale = (
            own[key].abs().reshape(own[key].shape[0], -1).max(1).values / 127 if own[key].ndim == 4 else None
        )
        tol = float(scale.max()) / 2 + 1e-7 if scale is not None else 1e-3 * float(own[key].abs().max() + 1)
        assert float((state[key] - own[key]).abs().max()) <= tol, key
    # every GroupNorm of the backbone and the RoI heads that the graph runs came back
    gn = [n for n, m in model.named_modules() if isinstance(m, torch.nn.GroupNorm)]
    traced = {k.rpartition(".")[0] for k in report.norms}
    assert traced and traced <= set(gn)
    assert not report.unused


def test_rebuilt_model_reproduces_the_onnx_outputs(tiny_export):
    d, cfg_path, _, path = tiny_export
    checkpoint_from_onnx(path, d / "tiny2.pt", config=cfg_path)
    from mlsbrn_train.export import ContractWrapper

    wrapper = ContractWrapper(_model_of(d / "tiny2.pt", cfg_path)).eval()
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    inp = sess.get_inputs()[0]
    size = int(inp.shape[-1])
    x = np.random.default_rng(0).integers(0, 255, (1, 3, size, size)).astype(np.float32)
    ref = sess.run(None, {inp.name: x})
    with torch.no_grad():
        got = [t.numpy() for t in wrapper(torch.from_numpy(x))]
    names = [o.name for o in sess.get_outputs()]
    for name, a, b in zip(names, ref, got):
        assert a.shape == b.shape, name
        np.testing.assert_allclose(a, b, atol=2e-3, rtol=1e-3, err_msg=name)


def test_default_model_rebuilds_with_only_unused_heads_fresh(tmp_path, capsys):
    out = tmp_path / "base.pt"
    assert train_main(["import-onnx", str(DEFAULT_MODEL), "-o", str(out)]) == 0
    line = capsys.readouterr().out
    assert "weights by name" in line
    st = _read(out)
    assert st["source_onnx"]["model_name"] == "mlsbrn-default"
    # the parts the product runs all came from the file: only unused heads start fresh
    assert st["source_onnx"]["fresh"]
    assert all(
        k.startswith(("roi_heads.offset_head.", "angle_head.", "offset_field_encoder.fpn.layer_blocks."))
        for k in st["source_onnx"]["fresh"]
    )
    # a second run without --overwrite refuses, the first file untouched
    assert train_main(["import-onnx", str(DEFAULT_MODEL), "-o", str(out)]) == 2
    assert "exists" in capsys.readouterr().err


def test_bad_inputs_say_what_to_do(tiny_export, tmp_path):
    d, _, _, path = tiny_export
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(InputError, match="not a valid ONNX file"):
        checkpoint_from_onnx(bad, tmp_path / "x.pt")
    with pytest.raises(InputError, match="--config"):  # a model whose recipe is unknown
        checkpoint_from_onnx(path, tmp_path / "y.pt")
    assert not (tmp_path / "x.pt").exists() and not (tmp_path / "y.pt").exists()
