"""Test-time augmentation (mlsbrn_geo.tta): the tile symmetries, their undo, the fusion and the wiring."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from _scenes import match_ious, write_scene

from mlsbrn_geo.api import reconstruct
from mlsbrn_geo.contract import ModelContractError, ModelMetadata
from mlsbrn_geo.errors import InputError
from mlsbrn_geo.model import TileDetections
from mlsbrn_geo.tta import (
    TestTimeAugmented,
    TileTransform,
    fuse,
    resample_box_mask,
    transforms_for,
    with_tta,
)


class BlobModel:
    """A model that reads the image: every bright blob is a building. Its box is the blob's bounding box,
    its roof mask the blob sampled at the mask cell centres, its offset 3x (blob centroid - box centre),
    its height a function of the blob's area; the image angle is the direction of the summed offsets.
    Mirroring or turning the tile mirrors or turns every output, so test-time copies must agree."""

    def __init__(self, mask_size: int = 12, tta: int = 1, tile_size: int = 256):
        self.metadata = ModelMetadata(
            model_name="blobs",
            model_version="test",
            tile_size=tile_size,
            gsd_m=0.5,
            mask_size=mask_size,
            max_building_px=110,
            tta=tta,
        )
        self.calls = 0

    def predict(self, image: np.ndarray, job=None) -> TileDetections:
        self.calls += 1
        m = self.metadata.mask_size
        band = image[0]
        lo, hi = float(band.min()), float(band.max())
        bright = (band > lo + 0.75 * (hi - lo)).astype(np.uint8) if hi > lo else np.zeros_like(band, np.uint8)
        n, labels, stats, centroids = cv2.connectedComponentsWithStats(bright, connectivity=4)
        boxes, masks, offs, hs = [], [], [], []
        for k in range(1, n):
            x, y, w, h, area = (int(v) for v in stats[k])
            if area < 20:
                continue
            b = np.array([x, y, x + w, y + h], np.float64)
            cols = np.floor(x + (np.arange(m) + 0.5) * w / m).astype(int)
            rows = np.floor(y + (np.arange(m) + 0.5) * h / m).astype(int)
            masks.append((labels[rows[:, None], cols[None, :]] == k).astype(np.float32))
            boxes.append(b)
            offs.append(3.0 * (centroids[k] + 0.5 - 0.5 * (b[:2] + b[2:])))  # pixel centres at +0.5
            hs.append(0.01 * area)
        if not boxes:
            return TileDetections.empty(m)
        off = np.array(offs, np.float32)
        total = off.sum(axis=0)
        length = float(np.hypot(*total))
        sincos = (float(total[1] / length), float(total[0] / length)) if length > 1e-9 else (0.0, 1.0)
        masks_ = np.array(masks, np.float32)
        return TileDetections(
            boxes=np.array(boxes, np.float32),
            scores=np.full(len(boxes), 0.9, np.float32),
            roof_masks=masks_,
            footprint_masks=masks_.copy(),
            offsets=off,
            heights=np.array(hs, np.float32),
            off_nadir_tan=0.3,
            offset_angle_sincos=sincos,
        )


def _l_tile(size: int = 64, m: int = 12) -> np.ndarray:
    """A tile with one L-shaped blob whose bounding box is m x m (mask cells = pixels: exact sampling)."""
    img = np.zeros((3, size, size), np.float32)
    x0, y0 = 9, 30
    img[:, y0 : y0 + m, x0 : x0 + 4] = 255  # the L's upright
    img[:, y0 + m - 4 : y0 + m, x0 : x0 + m] = 255  # its foot
    return img


def test_transforms_are_the_eight_symmetries_and_undo_inverts_each():
    assert [len(transforms_for(n)) for n in (1, 2, 4, 8)] == [1, 2, 4, 8]
    assert transforms_for(1) == [TileTransform()]
    img = _l_tile()
    copies = [t.apply(img) for t in transforms_for(8)]
    assert len({c.tobytes() for c in copies}) == 8  # an L has no symmetry: eight different copies
    model = BlobModel()
    ref = model.predict(img)
    assert len(ref) == 1 and np.hypot(*ref.offsets[0]) > 1.0  # the L's centroid is off its box centre
    for t, copy in zip(transforms_for(8), copies):
        back = t.undo(model.predict(copy), img.shape[-1])
        np.testing.assert_allclose(back.boxes, ref.boxes, atol=1e-5, err_msg=str(t))
        np.testing.assert_array_equal(back.roof_masks, ref.roof_masks, err_msg=str(t))
        np.testing.assert_allclose(back.offsets, ref.offsets, atol=1e-4, err_msg=str(t))
        np.testing.assert_allclose(back.offset_angle_sincos, ref.offset_angle_sincos, atol=1e-6)
        np.testing.assert_allclose(back.heights, ref.heights)


def test_a_turned_copy_is_not_the_same_as_the_tile():
    """Guards the test above: without undo, a turned copy's answer differs from the tile's."""
    img = _l_tile()
    model = BlobModel()
    t = TileTransform(turns=1)
    raw = model.predict(t.apply(img))
    assert not np.allclose(raw.boxes, model.predict(img).boxes)


def _det(boxes, scores, offsets, heights, sincos=(0.0, 1.0), tan=0.2, m=4):
    k = len(scores)
    masks = np.ones((k, m, m), np.float32)
    return TileDetections(
        np.array(boxes, np.float32).reshape(-1, 4),
        np.array(scores, np.float32),
        masks,
        masks.copy(),
        np.array(offsets, np.float32).reshape(-1, 2),
        np.array(heights, np.float32),
        tan,
        sincos,
    )


def test_fuse_means_scores_over_copies_and_weights_the_rest_by_score():
    a = [10, 10, 50, 50]
    b = [100, 100, 130, 140]
    copies = [
        _det([a, b], [0.9, 0.9], [[4, 0], [1, 1]], [10, 5], sincos=(0.0, 1.0), tan=0.2),
        _det([[12, 10, 52, 50], b], [0.6, 0.1], [[0, 4], [9, 9]], [20, 9], sincos=(1.0, 0.0), tan=0.4),
        _det([], [], [], [], sincos=(0.0, 1.0), tan=0.3),
        _det([[10, 12, 50, 52]], [0.3], [[2, 2]], [40], sincos=(1.0, 0.0), tan=0.3),
    ]
    out = fuse(copies, mask_size=4, min_score=0.2)
    assert len(out) == 2
    # building a: seen by three copies of four (0.9, 0.6, 0.3) -> mean over four copies
    assert out.scores[0] == pytest.approx((0.9 + 0.6 + 0.3) / 4)
    w = np.array([0.9, 0.6, 0.3])
    np.testing.assert_allclose(
        out.offsets[0], (w[:, None] * [[4, 0], [0, 4], [2, 2]]).sum(0) / w.sum(), rtol=1e-5
    )
    assert out.heights[0] == pytest.approx(float((w * [10, 20, 40]).sum() / w.sum()), rel=1e-5)
    np.testing.assert_allclose(
        out.boxes[0], (w[:, None] * [a, [12, 10, 52, 50], [10, 12, 50, 52]]).sum(0) / w.sum(), rtol=1e-5
    )
    # building b: one copy at 0.9 (the 0.1 of copy 2 is below min_score and takes no part)
    assert out.scores[1] == pytest.approx(0.9 / 4)
    np.testing.assert_allclose(out.offsets[1], [1, 1])
    # image angles: the mean tan and the mean (sin, cos) of the four copies
    assert out.off_nadir_tan == pytest.approx(0.3)
    s, c = out.offset_angle_sincos
    assert math.degrees(math.atan2(s, c)) == pytest.approx(45.0)
    assert out.roof_masks.shape == (2, 4, 4)


def test_fuse_of_nothing_is_empty_with_the_image_angles():
    out = fuse([_det([], [], [], [], tan=0.1), _det([], [], [], [], tan=0.3)], mask_size=4)
    assert len(out) == 0 and out.roof_masks.shape == (0, 4, 4)
    assert out.off_nadir_tan == pytest.approx(0.2)


def test_resample_box_mask_identity_and_a_zoom():
    rng = np.random.default_rng(0)
    mask = rng.random((8, 8)).astype(np.float32)
    box = [3.0, 5.0, 19.0, 21.0]
    np.testing.assert_allclose(resample_box_mask(mask, box, box), mask, atol=1e-6)
    left = np.zeros((8, 8), np.float32)
    left[:, :4] = 1.0  # the left half of the source box
    zoom = resample_box_mask(left, box, [3.0, 5.0, 11.0, 21.0])  # onto the left half's box
    assert zoom[:, :7].min() == pytest.approx(1.0)  # fills the new box, its edge column too
    out = resample_box_mask(mask, box, [100.0, 100.0, 116.0, 116.0])  # a box elsewhere: nothing
    assert out.max() == 0.0


def test_reconstruct_with_tta_agrees_with_an_equivariant_model_and_records_it(tmp_path):
    truth = write_scene(tmp_path / "a.tif", seed=3)
    plain = BlobModel(mask_size=28)
    res1 = reconstruct(truth.path, plain)
    assert res1.run["parameters"]["tta"] == 1  # the model names none: off
    calls1 = plain.calls
    four = BlobModel(mask_size=28, tta=4)  # the model's default: four copies
    res4 = reconstruct(truth.path, four)
    assert res4.run["parameters"]["tta"] == 4 and four.calls == 4 * calls1
    assert len(res1.buildings) == len(res4.buildings) >= 4
    crs = res1.buildings.crs
    ious = match_ious(list(res4.buildings.geometry), list(res1.buildings.geometry), crs, crs)
    assert min(ious) > 0.9
    np.testing.assert_allclose(
        np.sort(res4.buildings["height_pred_m"].to_numpy(float)),
        np.sort(res1.buildings["height_pred_m"].to_numpy(float)),
        rtol=1e-4,
    )
    off = reconstruct(truth.path, BlobModel(mask_size=28, tta=4), tta=1)  # the caller's choice wins
    assert off.run["parameters"]["tta"] == 1
    with pytest.raises(InputError, match="tta=3"):
        reconstruct(truth.path, plain, tta=3)


def test_with_tta_wraps_only_when_asked_and_the_contract_checks_the_value():
    model = BlobModel()
    assert with_tta(model, None) == (model, 1)
    wrapped, n = with_tta(model, 8, score_threshold=0.1)
    assert n == 8 and isinstance(wrapped, TestTimeAugmented) and wrapped.min_score == pytest.approx(0.1)
    assert wrapped.metadata is model.metadata
    with pytest.raises(ValueError, match="tta=5"):
        with_tta(model, 5)
    raw = ModelMetadata("m", "1", 256, 0.5).to_props()
    raw["mlsbrn_metadata"] = raw["mlsbrn_metadata"].replace('"tta": 1', '"tta": 3')
    with pytest.raises(ModelContractError, match="tta 3"):
        ModelMetadata.from_props(raw)
