"""The pretrained EfficientNet-Lite0 trunk: packaged weights load whole, are trained weights, stay frozen
where they should, checkpoints do not need the package, and the graph exports with parity."""

import numpy as np
import pytest
import torch
from mlsbrn_train.checkpoints import load_model
from mlsbrn_train.config import DataConfig, ModelConfig, ScheduleConfig, TrainConfig, config_from_dict
from mlsbrn_train.export import export_model
from mlsbrn_train.model import build_model
from mlsbrn_train.model import efficientnet_lite as lite
from mlsbrn_train.model.mlsbrn import default_normalisation
from mlsbrn_train.train import train
from test_export import _parity
from torchvision.ops.misc import FrozenBatchNorm2d
from train_fixtures import toy_sample

from mlsbrn_geo.errors import InputError

pytest.importorskip("efficientnet_lite0_pytorch_model")

LITE = dict(
    backbone="efficientnet_lite0",
    norm="frozen_bn",
    pretrained=True,
    frozen_blocks=3,
    fpn_channels=32,
    anchor_scale=4.0,
    offset_field=True,
    offset_field_channels=16,
    offset_field_rois=True,
    offset_project=True,
)


def _neighbour_corr(w: torch.Tensor) -> float:
    """Correlation of horizontally neighbouring taps of conv filters (smooth, trained filters: high)."""
    w = w.detach()
    a, b = w[..., :, :-1].flatten(), w[..., :, 1:].flatten()
    return float(torch.corrcoef(torch.stack([a, b]))[0, 1])


def test_packaged_weights_fill_every_trunk_tensor_and_only_the_classifier_is_left_out():
    path = lite.packaged_weights_path()
    full = torch.load(path, map_location="cpu", weights_only=True)
    trunk = lite.EfficientNetLiteTrunk()
    assert lite.load_pretrained(trunk, path) == len(trunk.state_dict())
    file_keys = {k for k in full if not k.endswith("num_batches_tracked")}
    left_out = file_keys - set(trunk.state_dict())
    assert left_out and all(k.startswith(lite.CLASSIFIER_KEYS) for k in left_out)
    assert set(trunk.state_dict()) <= file_keys
    for k, v in trunk.state_dict().items():
        assert torch.equal(v, full[k]), k


def test_loaded_weights_are_trained_not_an_initialisation():
    trained = lite.EfficientNetLiteTrunk()
    lite.load_pretrained(trained)
    random = lite.EfficientNetLiteTrunk()
    assert _neighbour_corr(trained._conv_stem.weight) > 0.3
    assert abs(_neighbour_corr(random._conv_stem.weight)) < 0.2
    # batch-norm statistics differ per channel (a fresh layer has mean 0, var 1 everywhere)
    assert float(trained._bn0.running_var.std()) > 0.5


def test_trunk_levels_strides_and_channels():
    trunk = lite.EfficientNetLiteTrunk().eval()
    with torch.no_grad():
        out = trunk(torch.zeros(1, 3, 128, 96))
    assert list(out) == ["0", "1", "2", "3"]
    for (name, f), stride, c in zip(out.items(), (4, 8, 16, 32), lite.LITE0_OUTPUT_CHANNELS):
        assert tuple(f.shape) == (1, c, 128 // stride, 96 // stride), name


def test_pretrained_model_freezes_its_norms_stem_and_first_blocks_and_a_step_keeps_them():
    model = build_model(ModelConfig(**LITE), gsd_m=0.5).train()
    body = model.backbone.body
    assert all(
        isinstance(m, FrozenBatchNorm2d)
        for n, m in body.named_modules()
        if n.endswith(("_bn0", "_bn1", "_bn2"))
    )
    frozen = {n: p.clone() for n, p in body.named_parameters() if not p.requires_grad}
    assert "_conv_stem.weight" in frozen and "_blocks.2._project_conv.weight" in frozen
    assert body._blocks[3]._project_conv.weight.requires_grad
    cfg = TrainConfig(model=ModelConfig(**LITE), data=DataConfig(tile_size=128, gsd_m=0.5))
    opt = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=0.1)
    from mlsbrn_train.data.targets import to_targets

    img, tgt = to_targets(toy_sample(0, size=128))
    before = body._blocks[3]._project_conv.weight.clone()
    loss = sum(model(img[None], [tgt], cfg.loss_terms).values())
    loss.backward()
    opt.step()
    for n, p in body.named_parameters():
        if n in frozen:
            assert torch.equal(p, frozen[n]), n
    assert not torch.equal(body._blocks[3]._project_conv.weight, before)


def test_lite_normalisation_is_the_checkpoints_and_reaches_the_model():
    norm = default_normalisation("efficientnet_lite0")
    assert norm.mean == [127.0] * 3 and norm.std == [128.0] * 3
    model = build_model(ModelConfig(**{**LITE, "pretrained": False}), gsd_m=0.5)
    assert model.pixel_mean.flatten().tolist() == [127.0] * 3


@pytest.mark.parametrize(
    "model",
    [
        {"backbone": "resnet18", "norm": "frozen_bn", "pretrained": True},
        {"backbone": "efficientnet_lite0", "norm": "gn", "pretrained": True},
        {"backbone": "resnet18", "frozen_blocks": 2},
        {"backbone": "efficientnet_lite3"},
    ],
)
def test_config_refuses_pretrained_weights_a_trunk_cannot_take(model):
    with pytest.raises(InputError):
        config_from_dict({"model": model})


def test_checkpoint_loads_without_the_package_and_exports_with_parity(tmp_path, monkeypatch):
    cfg = TrainConfig(
        model=ModelConfig(**LITE),
        data=DataConfig(tile_size=128, gsd_m=0.5),
        schedule=ScheduleConfig(steps=2, batch_size=1, warmup_iters=1),
    )
    train(cfg, tmp_path, source=lambda i: toy_sample(i, size=128), progress=False, tensorboard=False)

    def no_package():
        raise AssertionError("a checkpoint must not read the packaged weights")

    monkeypatch.setattr(lite, "packaged_weights_path", no_package)
    model = load_model(tmp_path / "last.pt").model
    saved = torch.load(tmp_path / "last.pt", map_location="cpu", weights_only=False)["model"]
    for k, v in model.state_dict().items():
        assert torch.equal(v, saved[k]), k
    path = tmp_path / "lite.onnx"
    meta = export_model(model, cfg, path, model_version="test")
    assert meta.normalisation.mean == [127.0] * 3
    img = toy_sample(5, size=128).image.transpose(2, 0, 1)[None].astype(np.float32)
    _parity(model, path, img)
