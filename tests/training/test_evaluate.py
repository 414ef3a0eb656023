"""Evaluation through the core's pipeline: ONNX, checkpoint and benchmarks/accuracy.py agree; dataset
tiles scored against their annotations (an oracle predictor through the real post-processing)."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from mlsbrn_train.checkpoints import save_checkpoint
from mlsbrn_train.config import DataConfig, ModelConfig, ScheduleConfig, TrainConfig
from mlsbrn_train.evaluate import evaluate_model, sample_truth, score_samples, summary_of
from mlsbrn_train.export import export_model
from mlsbrn_train.model import build_model
from mlsbrn_train.run_setup import make_optimizer
from train_fixtures import toy_sample, write_bonai

from mlsbrn_geo.contract import ModelMetadata
from mlsbrn_geo.errors import InputError
from mlsbrn_geo.model import TileDetections

pytest.importorskip("mlsbrn_geo.synthetic")
ROOT = Path(__file__).resolve().parents[2]


def _confident_tiny(seed: int = 0):
    """An untrained tiny network made to answer: every box scores ~1 and its masks cover the box."""
    torch.manual_seed(seed)
    cfg = TrainConfig(
        name="fixture",
        model=ModelConfig(backbone="tiny", fpn_channels=32, anchor_scale=4.0, detections_per_img=30),
        data=DataConfig(tile_size=128, gsd_m=0.5),
        schedule=ScheduleConfig(steps=1, batch_size=1, warmup_iters=1),
    )
    model = build_model(cfg.model, gsd_m=0.5).eval()
    with torch.no_grad():
        model.roi_heads.box_predictor.cls_score.bias.copy_(torch.tensor([-6.0, 6.0]))
        for head in (model.roi_heads.roof_head, model.roi_heads.rofe_head):
            last = [m for m in head.modules() if isinstance(m, torch.nn.Conv2d)][-1]
            last.bias.fill_(6.0)
    return model, cfg


@pytest.fixture(scope="module")
def fixture_model(tmp_path_factory):
    d = tmp_path_factory.mktemp("fixture")
    model, cfg = _confident_tiny()
    opt, sched = make_optimizer(model, cfg)
    save_checkpoint(d / "last.pt", model, opt, sched, 1, cfg)
    export_model(model, cfg, d / "m.onnx", step=1)
    return d


def _accuracy_main():
    spec = importlib.util.spec_from_file_location("accuracy", ROOT / "benchmarks" / "accuracy.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.main


def _counts(section):
    return {k: section[k] for k in ("tp", "fp", "fn")}


@pytest.mark.slow
def test_onnx_checkpoint_and_accuracy_benchmark_report_the_same_counts(fixture_model, tmp_path, capsys):
    kw = dict(n_synthetic=2, seed=900_000, styles=("suburb", "midrise"), off_nadir_deg=(10.0, 30.0))
    kw.update(score_threshold=0.5, progress=False)
    onnx = evaluate_model(fixture_model / "m.onnx", **kw)
    ckpt = evaluate_model(fixture_model / "last.pt", **kw)
    args = ["--model", str(fixture_model / "m.onnx"), "--scenes", "2", "--size", "128", "--gsd", "0.5"]
    args += ["--styles", "suburb,midrise", "--off-nadir", "10,30", "--first-seed", "900000"]
    args += ["--score-threshold", "0.5", "--json", str(tmp_path / "acc.json")]
    assert _accuracy_main()(args) == 0
    capsys.readouterr()
    acc = json.loads((tmp_path / "acc.json").read_text())
    assert onnx["counts"]["tp"] + onnx["counts"]["fp"] > 0  # the model answers: the counts mean something
    for proto in ("strict", "reference"):
        assert _counts(onnx[proto]) == _counts(acc["overall"][proto])
        # torch and onnxruntime agree to float rounding on this model: the same counts
        assert _counts(ckpt[proto]) == _counts(onnx[proto])
    assert onnx["per_style"].keys() == acc["per_style"].keys()
    assert onnx["error_budget"] == acc["error_budget"]
    assert onnx["offset_epe_px"] == acc["overall"]["offset_epe_px"]


class TruthPredictor:
    """Answers each dataset tile with its own truth (box-frame masks), through the core's predictor
    interface; ``drop`` buildings of each tile are left out, ``shift`` px moves the footprints."""

    def __init__(self, samples, drop=0, shift=0.0, tile=128):
        self.samples, self.drop, self.shift = list(samples), drop, shift
        self.metadata = ModelMetadata(
            model_name="truth",
            model_version="test",
            tile_size=tile,
            gsd_m=0.6,
            mask_size=28,
            max_building_px=64,
            score_threshold=0.5,
        )
        self.i = -1

    def predict(self, image, job=None):
        self.i += 1
        s = self.samples[self.i]
        boxes, masks, offs, hts = [], [], [], []
        for b in s.buildings[self.drop :]:
            p = np.asarray(b.footprint) + [self.shift, 0.0]
            x1, y1 = p.min(0) - 2
            x2, y2 = p.max(0) + 2
            yy, xx = np.mgrid[0:28, 0:28]
            px, py = x1 + (xx + 0.5) * (x2 - x1) / 28, y1 + (yy + 0.5) * (y2 - y1) / 28
            inside = (
                (px >= p[:, 0].min()) & (px <= p[:, 0].max()) & (py >= p[:, 1].min()) & (py <= p[:, 1].max())
            )
            boxes.append([x1, y1, x2, y2])
            masks.append(inside.astype(np.float32))
            offs.append(b.offset_px)
            hts.append(b.height_m)
        n = len(boxes)
        m = np.array(masks, np.float32).reshape(n, 28, 28)
        phi = np.radians(s.offset_angle_deg)
        return TileDetections(
            boxes=np.array(boxes, np.float32).reshape(n, 4),
            scores=np.full(n, 0.9, np.float32),
            roof_masks=m,
            footprint_masks=m,
            offsets=np.array(offs, np.float32).reshape(n, 2),
            heights=np.array(hts, np.float32),
            off_nadir_tan=float(np.tan(np.radians(s.off_nadir_deg))),
            offset_angle_sincos=(float(np.sin(phi)), float(np.cos(phi))),
        )


def _tiles():
    return [toy_sample(i, size=128, n=4, side=(30, 40)) for i in range(3)]


def test_dataset_tiles_are_scored_through_the_core():
    s = _tiles()
    perfect = summary_of(score_samples(TruthPredictor(s), s, regularise="none"))
    assert _counts(perfect["strict"]) == {"tp": 12, "fp": 0, "fn": 0}
    assert perfect["offset_epe_px"] == pytest.approx(0.0, abs=0.05)
    assert perfect["height_mae_m"] == pytest.approx(0.0, abs=0.05)
    assert perfect["offset_angle_mae_deg"] == pytest.approx(0.0, abs=0.1)
    missing = summary_of(score_samples(TruthPredictor(s, drop=1), s, regularise="none"))
    assert _counts(missing["strict"]) == {"tp": 9, "fp": 0, "fn": 3}
    shifted = summary_of(score_samples(TruthPredictor(s, shift=30.0), s, regularise="none"))
    assert shifted["strict"]["tp"] < 6


def test_truth_of_a_sample_is_clipped_to_the_image():
    s = toy_sample(0, size=128, n=1)
    s.buildings[0].footprint = s.buildings[0].footprint + [200.0, 0.0]  # outside the tile
    t = sample_truth(s)
    assert t.footprints[0].is_empty and t.view is not None


def test_evaluate_on_a_coco_file_with_the_checkpoint(fixture_model, tmp_path):
    ann = write_bonai(tmp_path, [toy_sample(i, size=128) for i in range(2)])
    r = evaluate_model(fixture_model / "last.pt", data=str(ann), progress=False, score_threshold=0.5)
    assert r["n_images"] == 2 and r["data"] == str(ann)
    assert r["counts"]["tp"] + r["counts"]["fp"] > 0 and "per_style" not in r


def test_inference_options_are_for_checkpoints(fixture_model):
    with pytest.raises(InputError, match="--inference applies to a checkpoint"):
        evaluate_model(fixture_model / "m.onnx", inference={"offset_project": True}, progress=False)
    with pytest.raises(InputError, match="not found"):
        evaluate_model(fixture_model / "nope.pt", progress=False)
