"""Domain randomisation toward real sensors (mlsbrn_train.data.sensor) and GSD resampling of generated
scenes (mlsbrn_train.data.synthetic.resample): the look changes, the geometry never does."""

import cv2
import numpy as np
import pytest
from mlsbrn_train.config import AugmentConfig, SensorConfig, config_from_dict
from mlsbrn_train.data import sensor as S
from mlsbrn_train.data.synthetic import SyntheticSource, resample
from mlsbrn_train.data.targets import rasterize
from mlsbrn_train.data.transforms import augment
from train_fixtures import toy_sample

from mlsbrn_geo.errors import InputError

ALL_ON = SensorConfig(roofs=1, trees=1, tree_groups=1, clutter=1, pan=1, haze=1, blur=1, noise=1, jpeg=1)


def _same_geometry(a, b):
    assert len(a.buildings) == len(b.buildings)
    for x, y in zip(a.buildings, b.buildings):
        assert np.array_equal(x.footprint, y.footprint) and np.array_equal(x.roof, y.roof)
        assert np.array_equal(x.offset_px, y.offset_px) and x.height_m == y.height_m


def test_all_parts_off_is_the_identity():
    s = toy_sample(0)
    out = S.sensor_look(s, SensorConfig(), np.random.default_rng(0))
    assert np.array_equal(out.image, s.image)


def test_all_parts_on_change_the_image_only_and_are_seeded():
    s = toy_sample(1, size=160)
    a = S.sensor_look(s, ALL_ON, np.random.default_rng(3))
    b = S.sensor_look(s, ALL_ON, np.random.default_rng(3))
    assert a.image.dtype == np.uint8 and a.image.shape == s.image.shape
    assert np.array_equal(a.image, b.image)
    assert np.abs(a.image.astype(int) - s.image.astype(int)).mean() > 5
    _same_geometry(a, s)
    assert a.gsd_m == s.gsd_m and a.offset_angle_deg == s.offset_angle_deg


def test_pan_is_one_band_stretched_like_the_core():
    rng = np.random.default_rng(0)
    x = np.random.default_rng(1).uniform(0, 255, (64, 64, 3)).astype(np.float32)
    pan = S.to_pan(x, rng)
    assert np.array_equal(pan[..., 0], pan[..., 1]) and np.array_equal(pan[..., 0], pan[..., 2])
    # 2-98 % stretch: about 2 % of the pixels at each end are clipped to 0 and 255
    assert 0.01 < (pan[..., 0] <= 0).mean() < 0.05 and 0.01 < (pan[..., 0] >= 255).mean() < 0.05


def test_recoloured_roofs_change_inside_the_roofs_only():
    s = toy_sample(2, size=160)
    x = s.image.astype(np.float32)
    out = S.recolour_roofs(x.copy(), s, np.random.default_rng(0), fraction=1.0)
    roofs = np.zeros(x.shape[:2], bool)
    for b in s.buildings:
        roofs |= rasterize(b.roof, x.shape[:2]).astype(bool)
    changed = np.abs(out - x).max(2) > 0
    assert changed[roofs].mean() > 0.9 and not changed[~roofs].any()


def test_trees_darken_and_texture_the_ground_near_buildings():
    s = toy_sample(3, size=160)
    x = s.image.astype(np.float32)
    out = S.add_trees(x.copy(), s, np.random.default_rng(0), density=4.0)
    assert (np.abs(out - x).max(2) > 10).mean() > 0.05


@pytest.mark.parametrize("seed", range(6))
def test_tree_groups_are_large_canopy_on_open_ground(seed):
    """Crowns 10-22 m across, in groups: far larger than any crown the generator or add_trees draws
    (at most 10 m), and kept off the labels (only a tree's shadow may reach a building)."""
    s = toy_sample(3, size=320, n=4)
    x = s.image.astype(np.float32)
    built = np.zeros(x.shape[:2], bool)
    for b in s.buildings:
        built |= rasterize(b.footprint, x.shape[:2]).astype(bool) | rasterize(b.roof, x.shape[:2]).astype(bool)
    out = S.add_tree_groups(x.copy(), s, np.random.default_rng(seed))
    changed = np.abs(out - x).max(2) > 10
    n, _, stats, _ = cv2.connectedComponentsWithStats(changed.astype(np.uint8))
    largest = stats[1:, cv2.CC_STAT_AREA].max() if n > 1 else 0
    one_big_crown = np.pi * (5.0 / s.gsd_m) ** 2  # px, a 10 m crown
    assert largest > 4 * one_big_crown
    assert (changed & built).sum() < 0.1 * built.sum()


def test_sensor_section_reads_from_yaml_and_rejects_unknown_parts():
    cfg = config_from_dict({"data": {"augment": {"sensor": {"pan": 0.5, "jpeg": 0.2}}}})
    assert cfg.data.augment.sensor.pan == 0.5 and cfg.data.augment.sensor.trees == 0.0
    with pytest.raises(InputError):
        config_from_dict({"data": {"augment": {"sensor": {"fog": 1.0}}}})


def test_augment_applies_the_sensor_look():
    s = toy_sample(4)
    cfg = AugmentConfig(hflip=0, vflip=0, rot90=0, photometric=0, sensor=SensorConfig(pan=1.0))
    out = augment(s, cfg, np.random.default_rng(0))
    assert np.array_equal(out.image[..., 0], out.image[..., 1])
    assert not np.array_equal(s.image[..., 0], s.image[..., 1])


def test_resample_scales_polygons_offsets_and_sets_the_gsd():
    s = toy_sample(5, size=100, gsd_m=1.0)
    out = resample(s, 200, 0.5)
    assert out.image.shape[:2] == (200, 200) and out.gsd_m == 0.5
    for a, b in zip(s.buildings, out.buildings):
        assert np.allclose(b.footprint, a.footprint * 2) and np.allclose(b.offset_px, a.offset_px * 2)
        assert b.height_m == a.height_m


def test_synthetic_source_renders_at_native_gsds_and_resamples_to_the_model_gsd():
    src = SyntheticSource(128, 0, ("suburb",), 0.5, (20, 20), native_gsd_m=(0.35, 0.9))
    gsds = [src.spec(i).gsd_m for i in range(8)]
    assert min(gsds) >= 0.35 and max(gsds) <= 0.9 and np.ptp(gsds) > 0.1
    sides = [src.spec(i).shape[0] for i in range(8)]
    assert all(abs(side - 128 * 0.5 / g) <= 1 for side, g in zip(sides, gsds))
    s = src(0)
    assert s.image.shape[:2] == (128, 128) and s.gsd_m == 0.5
    # offsets are metric: at 0.5 m/px an offset is height * tan(off-nadir) / 0.5 px long
    b = max(s.buildings, key=lambda b: b.height_m)
    assert np.hypot(*b.offset_px) == pytest.approx(b.height_m * np.tan(np.radians(20)) / 0.5, rel=0.02)


@pytest.mark.parametrize("seed", range(4))
def test_a_pan_tile_stays_grey_through_the_whole_augmentation(seed):
    # at inference a panchromatic image reaches the model as its band repeated: every augmentation after
    # the pan look (noise, haze, blur, JPEG, photometric gain and noise) must keep the bands equal
    s = toy_sample(10 + seed, size=128)
    cfg = AugmentConfig(photometric=1.0, sensor=ALL_ON)
    out = augment(s, cfg, np.random.default_rng(seed))
    img = out.image.astype(int)
    assert np.array_equal(img[..., 0], img[..., 1]) and np.array_equal(img[..., 0], img[..., 2])
    assert np.abs(img - s.image.astype(int)).mean() > 5


def test_a_colour_tile_keeps_its_per_band_gain_and_noise():
    s = toy_sample(20, size=128)
    out = augment(s, AugmentConfig(photometric=1.0, sensor=SensorConfig(noise=1.0)), np.random.default_rng(0))
    img = out.image.astype(int)
    assert not np.array_equal(img[..., 0] - s.image[..., 0], img[..., 1] - s.image[..., 1])
    assert S.is_grey(np.repeat(img[..., :1], 3, axis=2)) and not S.is_grey(img)
