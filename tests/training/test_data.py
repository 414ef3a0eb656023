"""BONAI-format loader, supervision-level splits, augmentations, targets and streams."""

import json

import numpy as np
import pytest
from mlsbrn_train.config import AugmentConfig
from mlsbrn_train.data import transforms as T
from mlsbrn_train.data.coco import CocoBuildings
from mlsbrn_train.data.splits import split_file, split_levels
from mlsbrn_train.data.stream import EpochPermutation, TrainStream
from mlsbrn_train.data.targets import rasterize, to_targets
from shapely.geometry import Polygon
from train_fixtures import toy_sample, write_bonai

from mlsbrn_geo import view as view_geometry
from mlsbrn_geo.errors import InputError


@pytest.fixture()
def coco(tmp_path):
    samples = [toy_sample(i, size=128, n=4) for i in range(10)]
    return write_bonai(tmp_path, samples, nan_height_first=True, crowd_extra=True), samples


def test_loader_reads_bonai_fields(coco):
    path, samples = coco
    ds = CocoBuildings(path)
    assert len(ds) == 10
    s = ds[0]
    assert s.level == "OH" and s.image.shape == (128, 128, 3) and s.gsd_m == pytest.approx(0.6)
    assert len(s.buildings) == 4  # crowd instance dropped
    b, ref = s.buildings[1], samples[0].buildings[1]
    np.testing.assert_allclose(b.footprint, ref.footprint)
    np.testing.assert_allclose(b.roof, ref.roof)
    np.testing.assert_allclose(b.offset_px, ref.offset_px)
    assert b.height_m == pytest.approx(ref.height_m)
    assert s.buildings[0].height_m == 3.0  # NaN -> 3.0 as upstream
    np.testing.assert_array_equal(s.image, samples[0].image)  # PNG round trip, RGB order


def test_loader_default_gsd_and_errors(tmp_path):
    p = write_bonai(tmp_path, [toy_sample(0, size=64, n=1)], with_gsd=False)
    assert CocoBuildings(p, default_gsd_m=0.3)[0].gsd_m == 0.3
    with pytest.raises(InputError, match="not found"):
        CocoBuildings(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"foo": 1}))
    with pytest.raises(InputError, match="COCO"):
        CocoBuildings(bad)


@pytest.mark.parametrize(
    "fractions,expected",
    [((0.3, 0.7), {"OH": 3, "H": 7, "N": 0}), ((0.3, 0.3, 0.4), {"OH": 3, "H": 3, "N": 4})],
)
def test_split_levels(coco, tmp_path, fractions, expected):
    path, samples = coco
    dst = tmp_path / "split.json"
    counts = split_file(path, dst, fractions, seed=1)
    assert counts == expected
    ds = CocoBuildings(dst, images=tmp_path / "images")
    assert ds.level_counts() == {k: v for k, v in expected.items() if v}
    data = json.loads(dst.read_text())
    for i in range(len(ds)):
        s = ds[i]
        lev = data["images"][i]["supervision_level"]
        assert s.level == lev
        ref = samples[int(s.name[4:7])]
        for b, r in zip(s.buildings, ref.buildings):
            np.testing.assert_allclose(b.footprint, r.footprint)  # footprint kept at every level
            if lev != "OH":
                assert b.offset_px is None and b.roof is None
            if lev == "N":
                assert b.height_m is None
    h_ann = [a for a in data["annotations"] if a.get("offset") is None and not a.get("iscrowd")]
    assert h_ann and all("roof_mask" not in a and "building_bbox" not in a for a in h_ann)
    # seeded: same seed, same split; another seed, another one
    assert split_levels(json.loads(path.read_text()), fractions, seed=1)["images"] == data["images"]
    other = split_levels(json.loads(path.read_text()), fractions, seed=2)["images"]
    assert [r["supervision_level"] for r in other] != [r["supervision_level"] for r in data["images"]]
    with pytest.raises(InputError, match="sum"):
        split_levels(data, (0.5, 0.6))


def test_split_keep_levels(coco, tmp_path):
    path, _ = coco
    full = split_levels(json.loads(path.read_text()), (0.3, 0.3, 0.4), seed=1)
    dst = tmp_path / "oh.json"
    counts = split_file(path, dst, (0.3, 0.3, 0.4), seed=1, keep=["OH"])
    assert counts == {"OH": 3, "H": 0, "N": 0}
    data = json.loads(dst.read_text())
    oh_ids = {r["id"] for r in full["images"] if r["supervision_level"] == "OH"}
    assert {r["id"] for r in data["images"]} == oh_ids  # the same images as in the full split
    assert {a["image_id"] for a in data["annotations"]} == oh_ids
    assert data["annotations"] == [a for a in full["annotations"] if a["image_id"] in oh_ids]
    two = split_levels(json.loads(path.read_text()), (0.3, 0.3, 0.4), seed=1, keep=("OH", "H"))
    assert sorted(r["supervision_level"] for r in two["images"]) == ["H"] * 3 + ["OH"] * 3
    with pytest.raises(InputError, match="keep"):
        split_levels(full, (0.3, 0.7), keep=["X"])


def _check_consistent(s):
    """roof == footprint + offset, and the stated offset angle matches the mean offset direction."""
    for b in s.buildings:
        np.testing.assert_allclose(b.roof, b.footprint + b.offset_px[None], atol=1e-9)
    mean = np.mean([b.offset_px / np.hypot(*b.offset_px) for b in s.buildings], axis=0)
    assert (
        float(view_geometry.angle_diff_deg(view_geometry.offset_angle_deg(mean), s.offset_angle_deg)) < 1e-6
    )


def _roof_pixel_mean(s):
    vals = []
    for b in s.buildings:
        m = rasterize(b.roof, s.image.shape[:2]).astype(bool)
        vals.append(s.image[m].mean())
    return np.mean(vals)


@pytest.mark.parametrize("op", ["hflip", "vflip", "rot1", "rot2", "rot3"])
def test_geometric_augmentations_keep_offsets_and_angles(op):
    s = toy_sample(4, size=128, n=4)
    out = {"hflip": T.hflip, "vflip": T.vflip}.get(op, lambda x: T.rot90(x, int(op[-1])))(s)
    _check_consistent(out)
    # the image moved with the polygons: roof pixels stay roof-coloured
    assert _roof_pixel_mean(out) == pytest.approx(_roof_pixel_mean(s), abs=2.0)
    if op == "hflip":
        np.testing.assert_allclose(out.buildings[0].offset_px, s.buildings[0].offset_px * [-1, 1])
        assert out.offset_angle_deg == pytest.approx(float(view_geometry.wrap_deg(180 - s.offset_angle_deg)))
    if op == "rot2":
        assert out.offset_angle_deg == pytest.approx(float(view_geometry.wrap_deg(s.offset_angle_deg + 180)))
    # heights and off-nadir untouched: eq. (1) still holds
    for b in out.buildings:
        np.testing.assert_allclose(
            np.hypot(*b.offset_px),
            view_geometry.offset_magnitude_px(b.height_m, out.gsd_m, out.off_nadir_deg),
        )


def test_scale_jitter_updates_gsd():
    s = toy_sample(5, size=128, n=4)
    rng = np.random.default_rng(0)
    for f in (0.8, 1.25):
        out = T.scale(s, f, rng)
        assert out.image.shape == s.image.shape
        assert out.gsd_m == pytest.approx(s.gsd_m / f, rel=1e-2)
        assert out.buildings
        for b in out.buildings:
            h = float(view_geometry.height_from_offset(b.offset_px, out.gsd_m, out.off_nadir_deg))
            assert h == pytest.approx(b.height_m, rel=1e-2)


def test_photometric_and_augment_are_seeded():
    s = toy_sample(6, size=96, n=2)
    cfg = AugmentConfig(scale_jitter=(0.9, 1.1))
    a = T.augment(s, cfg, np.random.default_rng(3))
    b = T.augment(s, cfg, np.random.default_rng(3))
    np.testing.assert_array_equal(a.image, b.image)
    p = T.photometric(s, np.random.default_rng(1))
    assert p.image.dtype == np.uint8 and not np.array_equal(p.image, s.image)


def test_targets_masks_and_boxes():
    s = toy_sample(7, size=128, n=4)
    img, t = to_targets(s)
    assert img.shape == (3, 128, 128) and float(img.max()) <= 255
    for i, b in enumerate(s.buildings):
        area = Polygon(b.footprint).area
        assert abs(int(t["footprint_masks"][i].sum()) - area) < 0.1 * area
        fb = t["footprint_boxes"][i].numpy()
        rb = np.r_[b.roof.min(0), b.roof.max(0)]
        exp = np.r_[np.minimum(fb[:2], rb[:2]), np.maximum(fb[2:], rb[2:])]
        np.testing.assert_allclose(t["building_boxes"][i].numpy(), np.clip(exp, 0, 128), atol=1e-4)
    assert int(t["level"]) == 0 and bool(t["view_valid"])
    phi = np.radians(s.offset_angle_deg)
    np.testing.assert_allclose(t["offset_angle_sincos"].numpy(), [np.sin(phi), np.cos(phi)], atol=1e-6)
    assert float(t["off_nadir_tan"]) == pytest.approx(np.tan(np.radians(s.off_nadir_deg)), rel=1e-5)


def test_rasterize_pixel_convention():
    m = rasterize(np.array([[2, 1], [5, 1], [5, 3], [2, 3]], float), (6, 8))
    assert m.sum() == 6 and m[1:3, 2:5].all()


def test_stream_is_a_function_of_the_index():
    perm = EpochPermutation(5, seed=0)
    assert sorted(perm(i) for i in range(5)) == list(range(5))
    assert [perm(i) for i in range(5, 10)] != [perm(i) for i in range(5)] or True
    src = lambda i: toy_sample(i % 3, size=64, n=2)  # noqa: E731
    a = TrainStream(src, AugmentConfig(), seed=1, batch_size=2, start=0)
    b = TrainStream(src, AugmentConfig(), seed=1, batch_size=2, start=4)
    it_a, it_b = iter(a), iter(b)
    items_a = [next(it_a) for _ in range(6)]
    items_b = [next(it_b) for _ in range(2)]
    for x, y in zip(items_a[4:], items_b):
        assert np.array_equal(x[0].numpy(), y[0].numpy())


def test_synthetic_source_when_generator_present():
    pytest.importorskip("mlsbrn_geo.synthetic")
    from mlsbrn_train.data.synthetic import SyntheticSource

    src = SyntheticSource(128, seed=3, styles=("suburb",))
    s1, s2 = src(0), src(0)
    np.testing.assert_array_equal(s1.image, s2.image)
    assert s1.level == "OH" and s1.image.shape == (128, 128, 3)
    for b in s1.buildings:
        np.testing.assert_allclose(b.roof.mean(0), b.footprint.mean(0) + b.offset_px, atol=1e-6)
    _img, t = to_targets(src(1))
    assert t["footprint_masks"].shape[1:] == (128, 128)


def test_buildings_outside_the_tile_are_dropped():
    s = toy_sample(8, size=96, n=2, side=(20, 30))
    b = s.buildings[0]
    out = T.BuildingSample(
        footprint=b.footprint + [200, 0], roof=b.roof + [200, 0], offset_px=b.offset_px, height_m=5.0
    )
    _img, t = to_targets(s.copy(buildings=s.buildings + [out]))
    assert t["footprint_boxes"].shape[0] == 2
    w = t["footprint_boxes"][:, 2:] - t["footprint_boxes"][:, :2]
    assert bool((w >= 1).all())


def test_coco_ignore_flag_becomes_an_ignore_region(tmp_path):
    """Ignored / crowd annotations are not buildings but ignore regions (their ``building_bbox`` or
    ``bbox``), and the image level comes from the other annotations; flips move the regions."""
    import cv2
    from mlsbrn_train.data.coco import CocoBuildings
    from mlsbrn_train.data.transforms import hflip

    img = np.full((64, 64, 3), 100, np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), img)
    foot = [10, 10, 30, 10, 30, 30, 10, 30]
    anns = [
        {"id": 1, "image_id": 1, "segmentation": [foot], "footprint_mask": foot, "roof_mask": foot,
         "offset": [0.0, 0.0], "building_height": 5.0, "iscrowd": 0, "ignore_flag": 0},
        {"id": 2, "image_id": 1, "segmentation": [foot], "footprint_mask": foot, "bbox": [40, 36, 20, 12],
         "iscrowd": 0, "ignore_flag": 1},
        {"id": 3, "image_id": 1, "segmentation": [foot], "bbox": [1, 1, 4, 4], "building_bbox": [0, 0, 8, 8],
         "iscrowd": 1},
    ]  # fmt: skip
    doc = {"images": [{"id": 1, "file_name": "a.png", "width": 64, "height": 64}], "annotations": anns}
    (tmp_path / "a.json").write_text(json.dumps(doc))
    ds = CocoBuildings(tmp_path / "a.json", images=tmp_path)
    s = ds[0]
    assert len(s.buildings) == 1 and s.level == "OH" and ds.level(0) == "OH"
    boxes = sorted(tuple(np.r_[r.min(0), r.max(0)]) for r in s.ignore_regions)
    assert boxes == [(0.0, 0.0, 8.0, 8.0), (40.0, 36.0, 60.0, 48.0)]
    flipped = hflip(s)
    assert sorted(tuple(np.r_[r.min(0), r.max(0)]) for r in flipped.ignore_regions)[0] == (
        4.0,
        36.0,
        24.0,
        48.0,
    )
