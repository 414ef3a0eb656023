"""Polygon metrics on hand-made cases: perfect, shifted, missing, extra, duplicates, the 360 deg wrap."""

import math

import pytest
from shapely.affinity import translate
from shapely.geometry import Polygon, box

from mlsbrn_geo.evaluate import FootprintEvaluator, iou_matrix, match_greedy
from mlsbrn_geo.view import ViewGeometry


def squares(n, size=40.0, gap=100.0):
    return [box(i * gap, 0, i * gap + size, size) for i in range(n)]


def test_perfect_match():
    gt = squares(5)
    ev = FootprintEvaluator()
    ev.add_image(gt, [0.9] * 5, gt, [[1, 2]] * 5, [[1, 2]] * 5, [10.0] * 5, [10.0] * 5)
    s = ev.summary()
    assert s["strict"]["f1"] == pytest.approx(1.0)
    assert s["reference"]["f1"] == pytest.approx(1.0)
    assert s["offset_epe_px"] == pytest.approx(0.0)
    assert s["height_mae_m"] == pytest.approx(0.0)


def test_shift_below_and_above_threshold():
    gt = [box(0, 0, 40, 40)]
    # shifted by 10 px: IoU = 30*40 / (2*1600 - 1200) = 0.6 -> match
    ev = FootprintEvaluator()
    ev.add_image([translate(gt[0], 10, 0)], [1.0], gt)
    assert ev.summary()["strict"]["tp"] == 1
    # shifted by 20 px: IoU = 20*40 / (3200 - 800) = 1/3 -> no match
    ev = FootprintEvaluator()
    ev.add_image([translate(gt[0], 20, 0)], [1.0], gt)
    s = ev.summary()["strict"]
    assert (s["tp"], s["fp"], s["fn"]) == (0, 1, 1)


def test_missing_and_extra():
    gt = squares(4)
    ev = FootprintEvaluator()
    pred = gt[:2] + [box(1000, 1000, 1040, 1040)]  # two found, one extra, two missed
    ev.add_image(pred, [0.9, 0.8, 0.7], gt)
    s = ev.summary()["strict"]
    assert (s["tp"], s["fp"], s["fn"]) == (2, 1, 2)
    assert s["precision"] == pytest.approx(2 / 3)
    assert s["recall"] == pytest.approx(0.5)
    assert s["f1"] == pytest.approx(2 * (2 / 3) * 0.5 / (2 / 3 + 0.5))


def test_duplicates_strict_vs_reference():
    gt = [box(0, 0, 40, 40)]
    pred = [box(0, 0, 40, 40), box(1, 0, 41, 40)]  # a duplicate detection of the same building
    ev = FootprintEvaluator()
    ev.add_image(pred, [0.5, 0.9], gt)
    s = ev.summary()
    assert (s["strict"]["tp"], s["strict"]["fp"], s["strict"]["fn"]) == (1, 1, 0)
    # the reference protocol counts both pairs as true positives
    assert s["reference"]["tp"] == 2 and s["reference"]["fp"] == 0
    # ... so its recall (TP / truth) exceeds 1: the flaw that the strict protocol removes
    assert s["reference"]["fn"] == -1 and s["reference"]["recall"] == pytest.approx(2.0)


def test_greedy_by_score_takes_best_first():
    gt = [box(0, 0, 40, 40)]
    pred = [box(5, 0, 45, 40), box(0, 0, 40, 40)]
    iou = iou_matrix(pred, gt)
    assert match_greedy(iou, [0.9, 0.1]) == [(0, 0)]  # higher score wins although its IoU is lower
    assert match_greedy(iou, [0.1, 0.9]) == [(1, 0)]


def test_empty_images_count_in_strict_only():
    ev = FootprintEvaluator()
    ev.add_image([box(0, 0, 40, 40)], [0.9], [])  # extra detection on an empty image
    ev.add_image([], [], [box(0, 0, 40, 40)])  # missed building on an image without predictions
    s = ev.summary()
    assert (s["strict"]["tp"], s["strict"]["fp"], s["strict"]["fn"]) == (0, 1, 1)
    assert (s["reference"]["tp"], s["reference"]["fp"], s["reference"]["fn"]) == (0, 0, 0)
    assert s["n_images"] == 2


def test_min_area_and_score_threshold_filter_both_sides():
    small = box(0, 0, 10, 10)  # 100 px^2 < 500
    big = box(100, 0, 140, 40)
    ev = FootprintEvaluator(score_threshold=0.4)
    ev.add_image([small, big, translate(big, 200, 0)], [0.9, 0.9, 0.3], [small, big])
    s = ev.summary()["strict"]
    assert (s["tp"], s["fp"], s["fn"]) == (1, 0, 0)


def test_invalid_polygon_repaired():
    bow = Polygon([(0, 0), (40, 40), (40, 0), (0, 40)])  # self-intersecting bow-tie
    ev = FootprintEvaluator(min_area=0)
    ev.add_image([bow], [1.0], [bow])
    assert ev.summary()["strict"]["tp"] == 1


def test_offset_epe_and_height_errors_over_matches():
    gt = squares(2)
    ev = FootprintEvaluator()
    ev.add_image(gt, [0.9, 0.8], gt, [[3, 4], [0, 0]], [[0, 0], [0, 0]], [12.0, 7.0], [10.0, 10.0])
    s = ev.summary()
    assert s["offset_epe_px"] == pytest.approx(2.5)  # (5 + 0) / 2
    assert s["height_mae_m"] == pytest.approx(2.5)
    assert s["height_rmse_m"] == pytest.approx(math.sqrt((4 + 9) / 2))


def test_offset_angle_error_wraps_at_360():
    ev = FootprintEvaluator()
    ev.add_image([], [], [], pred_view=ViewGeometry(20, 359.0, 0.5), gt_view=ViewGeometry(20, 1.0, 0.5))
    ev.add_image([], [], [], pred_view=ViewGeometry(30, 90.0, 0.5), gt_view=ViewGeometry(20, 80.0, 0.5))
    s = ev.summary()
    assert s["offset_angle_mae_deg"] == pytest.approx(6.0)  # (2 + 10) / 2, not (358 + 10) / 2
    expected_tan = abs(math.tan(math.radians(30)) - math.tan(math.radians(20))) / 2
    assert s["off_nadir_error_tan"] == pytest.approx(expected_tan)


def test_error_budget_splits_recall_into_roofs_offsets_and_footprints():
    from mlsbrn_geo.evaluate import ErrorBudget

    def square(x, y, s=40.0):
        return box(x, y, x + s, y + s)

    # three true buildings (footprint = roof moved back by the offset); the third is too small to count
    offsets = [(10.0, -20.0), (0.0, 30.0), (1.0, 1.0)]
    gt_roofs = [square(100, 100), square(300, 100), square(500, 500, 5)]
    gt_feet = [translate(r, -dx, -dy) for r, (dx, dy) in zip(gt_roofs, offsets)]
    # building 0: roof right, offset far too short (footprint IoU < 0.5); building 1: roof right, offset
    # right; and a false roof nowhere near a building
    pred_roofs = [square(101, 100), square(300, 101), square(800, 800)]
    pred_feet = [
        translate(pred_roofs[0], -2.0, 4.0),
        translate(pred_roofs[1], 0.0, -30.0),
        square(800, 800),
    ]
    eb = ErrorBudget(min_area=100.0)
    eb.add_image(pred_roofs, pred_feet, gt_roofs, gt_feet, offsets)
    s = eb.summary()
    assert s["n_true"] == 2
    assert s["roof_recall"] == 1.0 and s["oracle_offset_recall"] == 1.0 and s["footprint_recall"] == 0.5
    # an image with nothing predicted loses everything; a mismatched call is refused
    eb.add_image([], [], [square(0, 0)], [square(0, 0)], [(0.0, 0.0)])
    assert eb.summary()["n_true"] == 3 and eb.summary()["roof_recall"] == 2 / 3
    with pytest.raises(ValueError, match="pairs"):
        eb.add_image(pred_roofs, pred_feet[:1], gt_roofs, gt_feet, offsets)
