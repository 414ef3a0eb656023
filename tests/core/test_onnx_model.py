"""ONNX session loading, metadata validation and clear errors for corrupt or foreign files."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("onnx")
from _scenes import fixture_onnx  # noqa: E402

from mlsbrn_geo.contract import SCHEMA_KEY, ModelMetadata  # noqa: E402
from mlsbrn_geo.errors import InputError  # noqa: E402
from mlsbrn_geo.model import OnnxModel, available_providers  # noqa: E402


def test_load_and_predict(tmp_path):
    p = fixture_onnx(tmp_path / "m.onnx", k=2)
    m = OnnxModel(p, threads=1)
    assert m.metadata.model_name == "fixture" and m.metadata.tile_size == 128
    assert m.providers == ["CPUExecutionProvider"]
    det = m.predict(np.zeros((3, 128, 128), np.float32))
    assert len(det) == 2 and det.roof_masks.shape == (2, 28, 28) and det.offsets.shape == (2, 2)
    assert det.heights.tolist() == [12.0, 12.0]
    assert abs(det.off_nadir_tan - 0.3) < 1e-6
    info = m.info()
    assert info["path"] == str(p) and json.dumps(info)


def test_min_score_input_is_fed_when_the_graph_has_it(tmp_path):
    from mlsbrn_geo.tta import MIN_SCORE, TestTimeAugmented, with_tta

    scores = np.array([0.9, 0.45, 0.15], np.float32)
    p = fixture_onnx(tmp_path / "floor.onnx", k=3, outputs={"scores": scores}, min_score=0.05)
    m = OnnxModel(p, threads=1)
    tile = np.zeros((3, 128, 128), np.float32)
    assert m.predict(tile).scores.tolist() == pytest.approx(scores.tolist())  # the graph's default
    assert m.with_min_score(0.4).predict(tile).scores.tolist() == pytest.approx([0.9, 0.45])
    assert m.min_score is None and len(m.predict(tile)) == 3  # the original is unchanged
    # a run asks for the lowest score it can keep: its threshold with one copy, the fusion's with more
    one, n = with_tta(m, 1, 0.5)
    assert n == 1 and one.min_score == 0.5 and one.predict(tile).scores.tolist() == [pytest.approx(0.9)]
    four, n = with_tta(m, 4, 0.5)
    assert isinstance(four, TestTimeAugmented) and four.predictor.min_score == MIN_SCORE
    assert with_tta(m, 4, 0.1)[0].predictor.min_score == pytest.approx(0.1)
    with pytest.raises(InputError, match="between 0 and 1"):
        m.with_min_score(1.5)
    # a graph without the input (exported before it existed) returns every detection at any floor
    old = OnnxModel(fixture_onnx(tmp_path / "old.onnx", k=3, outputs={"scores": scores}), threads=1)
    assert len(old.with_min_score(0.5).predict(tile)) == 3


def test_foreign_onnx_is_rejected(tmp_path):
    p = fixture_onnx(tmp_path / "foreign.onnx", props={"producer": "someone else"})
    with pytest.raises(InputError, match="not an mlsbrn model"):
        OnnxModel(p)


def test_unknown_schema_version(tmp_path):
    props = ModelMetadata("x", "1", 128, 0.5).to_props()
    props[SCHEMA_KEY] = "99"
    with pytest.raises(InputError, match="schema 99"):
        OnnxModel(fixture_onnx(tmp_path / "v99.onnx", props=props))


def test_invalid_metadata_values(tmp_path):
    props = ModelMetadata("x", "1", 128, 0.5).to_props()
    raw = json.loads(props["mlsbrn_metadata"])
    raw["score_threshold"] = 3.0
    props["mlsbrn_metadata"] = json.dumps(raw)
    with pytest.raises(InputError, match="score_threshold"):
        OnnxModel(fixture_onnx(tmp_path / "bad.onnx", props=props))


def test_corrupt_and_missing_files(tmp_path):
    p = tmp_path / "corrupt.onnx"
    p.write_bytes(b"\x08\x07garbage" * 100)
    with pytest.raises(InputError, match="not a valid ONNX file"):
        OnnxModel(p)
    good = fixture_onnx(tmp_path / "m.onnx").read_bytes()
    half = tmp_path / "half.onnx"
    half.write_bytes(good[: len(good) // 2])
    with pytest.raises(InputError, match="not a valid ONNX file|not an mlsbrn model"):
        OnnxModel(half)
    with pytest.raises(InputError, match="no such file"):
        OnnxModel(tmp_path / "nope.onnx")


def test_graph_without_contract_outputs(tmp_path):
    with pytest.raises(InputError, match="lacks outputs"):
        OnnxModel(fixture_onnx(tmp_path / "m.onnx", drop_output="heights"))


def test_providers_and_threads(tmp_path):
    p = fixture_onnx(tmp_path / "m.onnx")
    assert "CPUExecutionProvider" in available_providers()
    assert OnnxModel(p, providers=["cpu"]).providers == ["CPUExecutionProvider"]
    with pytest.raises(InputError, match="not available"):
        OnnxModel(p, providers=["NoSuchExecutionProvider"])
    with pytest.raises(InputError, match="positive"):
        OnnxModel(p, threads=0)
