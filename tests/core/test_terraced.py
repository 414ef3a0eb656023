"""The terraced style of the generator: attached houses in rows, one building each, exact truth."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from mlsbrn_geo.errors import InputError
from mlsbrn_geo.synthetic import SceneSpec, render_scene
from mlsbrn_geo.synthetic.spec import ALL_STYLES, STYLES
from mlsbrn_geo.view import ViewGeometry


@pytest.fixture(scope="module")
def scene():
    return render_scene(SceneSpec(size=512, seed=11, style="terraced", gsd_m=0.5, off_nadir_deg=25))


def test_houses_are_attached_in_rows(scene):
    houses = [b for b in scene.buildings if not b.truncated]
    assert len(houses) > 60 and all(b.style == "terraced" for b in houses)
    polys = [b.footprint for b in houses]
    tree = shapely.STRtree(polys)
    gsd = scene.spec.gsd_m
    with_neighbour, height_steps = 0, []
    for i, p in enumerate(polys):
        near = [j for j in tree.query(p.buffer(0.05)) if j != i and polys[j].distance(p) < 0.05]
        # attached, not overlapping: neighbours share an edge, never area
        assert all(polys[j].intersection(p).area < 1e-6 for j in near)
        if near:
            with_neighbour += 1
            height_steps += [abs(houses[j].height_m - houses[i].height_m) for j in near]
    assert with_neighbour / len(houses) > 0.8
    # a row shares its height (within about half a metre from house to house)
    assert max(height_steps) <= 1.0 + 1e-9
    # house widths (the short side) of a terraced house, depths of a row
    sides = []
    for p in polys:
        r = shapely.minimum_rotated_rectangle(p)
        xy = np.asarray(r.exterior.coords)[:4]
        e = np.linalg.norm(np.diff(np.vstack([xy, xy[:1]]), axis=0), axis=1)[:2] * gsd
        sides.append(sorted(e))
    sides = np.asarray(sides)
    assert np.median(sides[:, 0]) == pytest.approx(5.75, abs=1.0)
    assert np.all(sides[:, 1] <= 12.0 + 1e-6)


def test_truth_follows_the_view(scene):
    view = scene.view
    assert isinstance(view, ViewGeometry) and view.off_nadir_deg == pytest.approx(25)
    for b in scene.buildings[:50]:
        np.testing.assert_allclose(b.offset_px, view.offset_px(b.height_m), atol=1e-6)
        assert shapely.equals_exact(
            shapely.affinity.translate(b.footprint, *b.offset_px), b.roof, tolerance=1e-6
        )
    kinds = {b.roof_type for b in scene.buildings}
    assert kinds <= {"gable", "flat"} and len(scene.buildings) > 0


def test_style_is_selectable_but_not_in_the_benchmark_splits():
    assert "terraced" in ALL_STYLES and "terraced" not in STYLES
    with pytest.raises(InputError, match="terraced"):
        render_scene(SceneSpec(size=64, seed=0, style="no-such-style"))
