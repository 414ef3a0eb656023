"""A small model overfits one synthetic image: strict F1 @ IoU 0.5 > 0.9 and offsets within 2 px."""

import pytest
from mlsbrn_train.config import AugmentConfig, DataConfig, ModelConfig, ScheduleConfig, TrainConfig
from mlsbrn_train.evaluate import score_samples, summary_of
from mlsbrn_train.predictor import TorchPredictor
from mlsbrn_train.train import train

pytest.importorskip("mlsbrn_geo.synthetic")


def overfit_config(steps: int = 200) -> TrainConfig:
    return TrainConfig(
        name="overfit",
        model=ModelConfig(
            backbone="tiny",
            fpn_channels=64,
            anchor_scale=4.0,
            rpn_batch_per_image=128,
            roi_batch_per_image=64,
        ),
        data=DataConfig(
            tile_size=256, gsd_m=0.5, augment=AugmentConfig(hflip=0, vflip=0, rot90=0, photometric=0)
        ),
        schedule=ScheduleConfig(steps=steps, batch_size=1, lr=0.01, warmup_iters=20, milestones=(0.8,)),
        log_every=50,
        ckpt_every=10**6,
    )


def one_scene():
    """A 256 px scene rendered by the core generator with six hand-placed buildings (all well above the
    evaluator's 500 px^2 minimum, none touching the tile edge)."""
    from mlsbrn_train.data.synthetic import scene_to_sample
    from shapely.geometry import Polygon, box

    from mlsbrn_geo.synthetic import SceneSpec, render_scene

    lshape = Polygon([(150, 30), (200, 30), (200, 60), (175, 60), (175, 85), (150, 85)])
    footprints = [
        (box(30, 30, 75, 70), 12.0),
        (lshape, 20.0),
        (box(40, 120, 95, 160), 8.0),
        (box(140, 125, 185, 185), 25.0),
        (box(30, 195, 80, 235), 15.0),
        (box(175, 200, 225, 236), 10.0),
    ]
    spec = SceneSpec(size=256, seed=1, style="suburb", gsd_m=0.5, off_nadir_deg=25.0, offset_angle_deg=300.0)
    return scene_to_sample(render_scene(spec, footprints=footprints), name="overfit")


@pytest.mark.slow
def test_overfit_one_synthetic_image(tmp_path):
    scene = one_scene()
    train(overfit_config(), tmp_path, source=lambda i: scene, progress=False, tensorboard=False)
    # through the core's post-processing (tiling, vectorising, regularising), as users get it
    pred = TorchPredictor.from_checkpoint(tmp_path / "last.pt")
    summary = summary_of(score_samples(pred, [scene], score_threshold=0.5))
    assert summary["strict"]["tp"] >= 5
    assert summary["strict"]["f1"] > 0.9, summary
    assert summary["offset_epe_px"] < 2.0, summary
