"""Held-out scoring (mlsbrn_geo.heldout): the split's scenes, and the scene loop through the real
post-processing with an oracle predictor that answers from each scene's truth."""

from __future__ import annotations

import numpy as np
import pytest
from _scenes import Oracle, Truth

from mlsbrn_geo.heldout import (
    FIRST_SEED,
    HeldOutScores,
    HeldOutSplit,
    ImageTruth,
    score_held_out,
    score_image,
)
from mlsbrn_geo.synthetic import render_scene


def test_split_specs_are_seeded_and_take_the_styles_in_turn():
    split = HeldOutSplit(scenes=5, size=256, gsd_m=0.5, styles=("suburb", "midrise"), off_nadir_deg=(10, 20))
    specs = split.specs()
    assert [s.seed for s in specs] == [FIRST_SEED + i for i in range(5)]
    assert [s.style for s in specs] == ["suburb", "midrise", "suburb", "midrise", "suburb"]
    draws = np.random.default_rng(FIRST_SEED).uniform(10, 20, 5)
    assert [s.off_nadir_deg for s in specs] == pytest.approx(list(draws))
    assert [
        s.off_nadir_deg for s in HeldOutSplit(scenes=5, styles=("suburb",), off_nadir_deg=(10, 20)).specs()
    ] == [s.off_nadir_deg for s in specs]
    assert split.min_area == pytest.approx(125.0)
    assert len(HeldOutSplit(scenes=1).styles) == 4  # every style by default


class SplitOracle:
    """Answers every tile of scene k from scene k's truth (a run's first tile has index 0)."""

    def __init__(self, split: HeldOutSplit) -> None:
        self.oracles = []
        for spec in split.specs():
            sc = render_scene(spec)
            truth = Truth(
                footprints_px=[b.footprint for b in sc.buildings],
                roofs_px=[b.roof for b in sc.buildings],
                heights=np.array([b.height_m for b in sc.buildings]),
                offsets_px=np.array([b.offset_px for b in sc.buildings]).reshape(-1, 2),
                path=None,
                crs=sc.crs,
                transform=sc.transform,
                off_nadir_deg=sc.view.off_nadir_deg,
                sensor_azimuth_deg=0.0,
            )
            self.oracles.append(Oracle(truth, tile_size=256, gsd_m=split.gsd_m))
        self.metadata = self.oracles[0].metadata
        self.scene = -1

    def predict(self, image, job):
        if job.index == 0:
            self.scene += 1
        return self.oracles[self.scene].predict(image, job)


def test_the_scene_loop_scores_truth_through_the_pipeline():
    split = HeldOutSplit(scenes=2, size=256, gsd_m=0.5, styles=("suburb", "midrise"), off_nadir_deg=(10, 25))
    lines = []
    scores = score_held_out(
        SplitOracle(split), split, log=lines.append, regularise="none", angle_mode="metadata"
    )
    assert len(lines) == 2 and lines[0].startswith("scene 0 suburb")
    c = scores.counts()
    # truth through the real post-processing: most found (buildings cut by the scene edge are missed),
    # nearly nothing else
    assert c["tp"] > 0 and c["fp"] <= 0.1 * (c["tp"] + c["fp"]) and c["tp"] >= 0.75 * (c["tp"] + c["fn"])
    s = scores.summaries()
    assert set(s["per_style"]) == {"suburb", "midrise"} and s["per_style"]["suburb"]["n_images"] == 1
    assert s["overall"]["offset_epe_px"] < 0.5 and s["overall"]["height_mae_m"] < 0.5
    assert s["error_budget"]["overall"]["footprint_recall"] >= 0.75
    assert scores.footprint_source == "rofe" and scores.tta == 1


def test_score_image_without_roofs_or_offsets_counts_footprints_only():
    geopandas = pytest.importorskip("geopandas")
    from affine import Affine
    from shapely.geometry import box

    from mlsbrn_geo.view import ViewGeometry

    transform = Affine(0.5, 0, 1000.0, 0, -0.5, 2000.0)
    px = [box(10, 10, 60, 50), box(100, 100, 150, 160)]
    to_map = (transform.a, transform.b, transform.d, transform.e, transform.xoff, transform.yoff)
    from shapely import affinity

    frame = geopandas.GeoDataFrame(
        {
            "score": [0.9],
            "offset_dx_px": [1.0],
            "offset_dy_px": [2.0],
            "height_m": [10.0],
            "geometry": [affinity.affine_transform(px[0], to_map)],
        },
        crs="EPSG:32631",
    )

    class Res:
        buildings = frame
        roofs = frame
        view = ViewGeometry(20.0, 30.0, 0.5)
        run = {"parameters": {"footprint_source": "roof_offset", "tta": 2}, "view_predicted": None}

    scores = HeldOutScores(min_area=100.0)
    view = score_image(scores, Res(), ImageTruth(footprints=px), "EPSG:32631", transform)
    assert scores.counts() == {"tp": 1, "fp": 0, "fn": 1} and np.isnan(view.offset_angle_deg)
    assert scores.budget["overall"].summary()["n_true"] == 0  # no roofs in the truth: no budget
    assert scores.summaries()["overall"]["offset_epe_px"] is None
