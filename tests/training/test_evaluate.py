"""Evaluation path: masks -> polygons, protocols on hand-made cases, the 360 deg wrap."""

import numpy as np
import pytest
from mlsbrn_train.evaluate import (
    evaluate_samples,
    footprints_from_outputs,
    mask_to_polygon,
    view_from_outputs,
)
from shapely.geometry import Polygon
from train_fixtures import toy_sample


def test_mask_to_polygon_box_frame():
    m = np.zeros((28, 28), np.float32)
    m[7:21, :] = 1.0  # middle half (rows) of the box
    poly = mask_to_polygon(m, (10, 20, 50, 60))
    target = Polygon([(10, 30), (50, 30), (50, 50), (10, 50)])
    assert poly.intersection(target).area / poly.union(target).area > 0.93
    assert mask_to_polygon(np.zeros((28, 28)), (0, 0, 10, 10)) is None


class FakePredictor:
    """Returns the truth of each sample, optionally shifted / with buildings dropped or added."""

    tile_size = 256
    gsd_m = 0.6
    modules = {"roof_mask": True, "offset": True, "rofe": True, "height": True, "pbc": True}

    def __init__(self, samples, shift=0.0, drop=0, extra=0, angle_bias=0.0, offset_bias=0.0):
        self.samples = {s.name: s for s in samples}
        self.shift, self.drop, self.extra, self.angle_bias, self.offset_bias = (
            shift,
            drop,
            extra,
            angle_bias,
            offset_bias,
        )
        self.order = iter(samples)

    def __call__(self, image):
        s = next(self.order)
        bs = s.buildings[self.drop :]
        boxes, masks, offs, hts = [], [], [], []
        polys = [b.footprint + [self.shift, 0] for b in bs]
        for k in range(self.extra):
            polys.append(
                np.array(
                    [[200, 200 + 30 * k], [240, 200 + 30 * k], [240, 225 + 30 * k], [200, 225 + 30 * k]],
                    float,
                )
            )
        for j, p in enumerate(polys):
            x1, y1 = p.min(0) - 2
            x2, y2 = p.max(0) + 2
            boxes.append([x1, y1, x2, y2])
            yy, xx = np.mgrid[0:28, 0:28]
            px = x1 + (xx + 0.5) * (x2 - x1) / 28
            py = y1 + (yy + 0.5) * (y2 - y1) / 28
            inside = (
                (px >= p[:, 0].min()) & (px <= p[:, 0].max()) & (py >= p[:, 1].min()) & (py <= p[:, 1].max())
            )
            masks.append(inside.astype(np.float32)[None])
            b = bs[j] if j < len(bs) else None
            offs.append((b.offset_px + self.offset_bias) if b is not None else [0, 0])
            hts.append(b.height_m if b is not None else 10.0)
        phi = np.radians(s.offset_angle_deg + self.angle_bias)
        n = len(boxes)
        return {
            "boxes": np.array(boxes, np.float32).reshape(n, 4),
            "scores": np.linspace(0.99, 0.9, n).astype(np.float32),
            "roof_masks": np.array(masks).reshape(n, 1, 28, 28),
            "footprint_masks": np.array(masks).reshape(n, 1, 28, 28),
            "offsets": np.array(offs, np.float32).reshape(n, 2),
            "heights": np.array(hts, np.float32),
            "off_nadir_tan": np.array([np.tan(np.radians(s.off_nadir_deg))], np.float32),
            "offset_angle_sincos": np.array([np.sin(phi), np.cos(phi)], np.float32),
        }


def _samples(angle=60.0):
    return [toy_sample(i, size=256, n=4, side=(30, 45), offset_angle_deg=angle) for i in range(3)]


def test_perfect_predictions():
    s = _samples()
    r = evaluate_samples(FakePredictor(s), s, score_threshold=0.4)
    assert r["strict"]["f1"] == pytest.approx(1.0) and r["reference"]["f1"] == pytest.approx(1.0)
    assert r["offset_epe_px"] == pytest.approx(0.0, abs=1e-4) and r["height_mae_m"] == pytest.approx(
        0.0, abs=1e-4
    )
    assert r["offset_angle_mae_deg"] == pytest.approx(0.0, abs=1e-3)


def test_shifted_missing_extra():
    s = _samples()
    shifted = evaluate_samples(FakePredictor(s, shift=25.0), s)
    assert shifted["strict"]["f1"] < 0.5
    missing = evaluate_samples(FakePredictor(s, drop=1), s)
    assert missing["strict"]["recall"] == pytest.approx(0.75) and missing["strict"][
        "precision"
    ] == pytest.approx(1.0)
    extra = evaluate_samples(FakePredictor(s, extra=2), s)
    assert extra["strict"]["precision"] == pytest.approx(12 / 18) and extra["strict"][
        "recall"
    ] == pytest.approx(1.0)
    off = evaluate_samples(FakePredictor(s, offset_bias=np.array([3.0, 4.0])), s)
    assert off["offset_epe_px"] == pytest.approx(5.0, abs=1e-3)


def test_offset_angle_wraps_at_360():
    s = _samples(angle=359.0)
    r = evaluate_samples(FakePredictor(s, angle_bias=2.0), s)  # predicted 1 deg
    assert r["offset_angle_mae_deg"] == pytest.approx(2.0, abs=1e-3)
    v = view_from_outputs(0.5, (np.sin(np.radians(-1)), np.cos(np.radians(-1))), 0.6)
    assert v.offset_angle_deg == pytest.approx(359.0)


def test_score_threshold_and_roof_fallback():
    s = _samples()[:1]
    out = FakePredictor(s)(None)
    out["scores"][:2] = 0.1
    polys, scores, offs, hts = footprints_from_outputs(out, 0.4)
    assert len(polys) == 2 and min(scores) >= 0.4
    polys_roof, *_ = footprints_from_outputs(out, 0.4, use_rofe=False)
    dx = polys[0].centroid.x - polys_roof[0].centroid.x
    assert dx == pytest.approx(float(out["offsets"][2, 0]), abs=0.5)
