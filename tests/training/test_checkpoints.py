"""Checkpoint files: the typed record reads files in today's format (written here literally, as the
training code before the checkpoints module wrote them), and what it writes is that format."""

import random

import numpy as np
import pytest
import torch
from mlsbrn_train.checkpoints import FORMAT, Checkpoint, load_model, read_checkpoint, save_checkpoint
from mlsbrn_train.config import DataConfig, ModelConfig, ScheduleConfig, TrainConfig
from mlsbrn_train.model import build_model
from mlsbrn_train.run_setup import make_optimizer
from mlsbrn_train.train import train
from train_fixtures import toy_sample

from mlsbrn_geo.errors import InputError

TINY = dict(backbone="tiny", fpn_channels=32, anchor_scale=4.0)


def _cfg(**model):
    return TrainConfig(
        name="ckpt-test",
        model=ModelConfig(**TINY, **model),
        data=DataConfig(tile_size=96),
        schedule=ScheduleConfig(steps=2, batch_size=1, warmup_iters=1),
        log_every=1,
    )


def _legacy_file(path, cfg, step=7):
    """A checkpoint exactly as ``train.save_checkpoint`` wrote it before this module existed."""
    torch.manual_seed(3)
    model = build_model(cfg.model)
    opt, sched = make_optimizer(model, cfg)
    state = {
        "model": model.state_dict(),
        "optimizer": opt.state_dict(),
        "scheduler": sched.state_dict(),
        "step": step,
        "rng": {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()},  # noqa: NPY002
        "config": cfg.to_dict(),
        "format": "mlsbrn_train/1",
    }
    torch.save(state, path)
    return model


def test_an_old_format_file_reads_and_loads(tmp_path):
    cfg = _cfg(offset_field=True, offset_field_channels=16)
    ref = _legacy_file(tmp_path / "old.pt", cfg)
    ck = read_checkpoint(tmp_path / "old.pt")
    assert isinstance(ck, Checkpoint) and ck.step == 7 and ck.path == tmp_path / "old.pt"
    assert ck.train_config().model.offset_field and ck.optimizer is not None and ck.rng is not None
    loaded = load_model(tmp_path / "old.pt")
    assert loaded.step == 7 and loaded.config.name == "ckpt-test" and not loaded.model.training
    # every key name of the state dict (= ONNX initializer names) loads unchanged
    assert list(loaded.model.state_dict()) == list(ref.state_dict())
    assert all(torch.equal(v, ref.state_dict()[k]) for k, v in loaded.model.state_dict().items())
    assert any(k.startswith("offset_field_head.") for k in ref.state_dict())
    # no attributes patched onto the network
    assert not hasattr(loaded.model, "cfg_full") and not hasattr(loaded.model, "train_step")


def test_saved_files_keep_the_format(tmp_path):
    cfg = _cfg()
    model = build_model(cfg.model)
    opt, sched = make_optimizer(model, cfg)
    save_checkpoint(tmp_path / "last.pt", model, opt, sched, 5, cfg)
    raw = torch.load(tmp_path / "last.pt", weights_only=False)
    assert set(raw) == {"model", "optimizer", "scheduler", "step", "rng", "config", "format"}
    assert raw["format"] == FORMAT == "mlsbrn_train/1" and raw["step"] == 5
    assert set(raw["rng"]) == {"python", "numpy", "torch"} and raw["config"] == cfg.to_dict()


def test_resume_from_an_old_format_file(tmp_path):
    cfg = _cfg()
    _legacy_file(tmp_path / "last.pt", cfg, step=1)
    last = train(
        cfg, tmp_path, resume=True, source=lambda i: toy_sample(i, size=96), progress=False, tensorboard=False
    )
    assert read_checkpoint(tmp_path / "last.pt").step == 2 and np.isfinite(last["total"])


def test_a_config_older_than_the_pbc_keys_loads_with_the_values_it_was_trained_with(tmp_path):
    cfg = _cfg()
    _legacy_file(tmp_path / "old.pt", cfg)
    raw = torch.load(tmp_path / "old.pt", weights_only=False)
    for k in ("pbc_norm", "pbc_angle_tanh", "pbc_leaky"):
        del raw["config"]["model"][k]
    torch.manual_seed(3)
    raw["model"] = build_model(
        ModelConfig(**TINY, pbc_norm=True, pbc_angle_tanh=True, pbc_leaky=False)
    ).state_dict()
    torch.save(raw, tmp_path / "older.pt")
    m = load_model(tmp_path / "older.pt").config.model
    assert m.pbc_norm and m.pbc_angle_tanh and not m.pbc_leaky


def test_foreign_files_are_explained(tmp_path):
    with pytest.raises(InputError, match="not found; train it first"):
        read_checkpoint(tmp_path / "nope.pt", prefix="init_from: ", hint="; train it first")
    torch.save({"weights": 1}, tmp_path / "other.pt")
    with pytest.raises(InputError, match="is not an mlsbrn_train checkpoint"):
        read_checkpoint(tmp_path / "other.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a pickle")
    with pytest.raises(InputError, match="is not an mlsbrn_train checkpoint"):
        load_model(tmp_path / "junk.pt")
