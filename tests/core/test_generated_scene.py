"""The project's generator's scenes (GeoTIFF tags, truth.gpkg) through the oracle and the real pipeline."""

from __future__ import annotations

import geopandas as gpd
import numpy as np
import pytest
import rasterio
from _scenes import Oracle, Truth, match_ious

synthetic = pytest.importorskip("mlsbrn_geo.synthetic")

from mlsbrn_geo.api import reconstruct  # noqa: E402


@pytest.mark.parametrize(
    "spec_kw",
    [
        dict(gsd_m=0.5, style="suburb"),
        dict(gsd_m=0.4, bands="pan", dtype="uint16", crs="EPSG:32633", style="midrise"),
    ],
)
def test_generated_scene_reproduced(tmp_path, spec_kw):
    spec = synthetic.SceneSpec(size=512, seed=3, off_nadir_deg=22.0, offset_angle_deg=70.0, **spec_kw)
    scene = synthetic.render_scene(spec)
    files = synthetic.write_scene(scene, tmp_path / "scene")
    with rasterio.open(files["image"]) as ds:
        az = float(ds.tags()["sensor_azimuth_deg"])
    bs = list(scene.buildings)
    truth = Truth(
        [b.footprint for b in bs],
        [b.roof for b in bs],
        np.array([b.height_m for b in bs]),
        np.array([b.offset_px for b in bs]),
        files["image"],
        None,
        scene.transform,
        22.0,
        az,
    )
    # the tile overlap must hold the largest building box of this scene (its content varies with the generator)
    big = int(
        np.ceil(
            max(
                max(b.building_bbox[2] - b.building_bbox[0], b.building_bbox[3] - b.building_bbox[1])
                for b in bs
            )
        )
    )
    oracle = Oracle(truth, tile_size=max(256, 2 * big + 32), gsd_m=0.5, max_building_px=big + 4)
    # exact offsets: no floor (the generator's lowest houses are 3 m, under the default min_height_m)
    res = reconstruct(files["image"], oracle, min_area_m2=1.0, tolerance_m=0.2, min_height_m=0.0)
    assert res.angle_source == "metadata" and res.run["metadata_view_source"] == "tags"
    assert abs(res.view.offset_angle_deg - 70.0) < 0.5 and abs(res.view.off_nadir_deg - 22.0) < 1e-6
    t = gpd.read_file(files["truth"], layer="buildings")
    whole = t[~t["truncated"].astype(bool)]
    assert len(whole) >= 3
    ious = match_ious(res.buildings.geometry, whole.geometry, res.buildings.crs, res.metric_crs, t.crs)
    assert ious.min() > 0.95, np.sort(ious)[:5]
    b = res.buildings
    for g, h in zip(whole.geometry, whole["height_m"]):
        k = int(np.argmax([g.intersection(p).area for p in b.geometry]))
        assert abs(b["height_m"].iloc[k] - h) < 0.1 and abs(b["height_geom_m"].iloc[k] - h) < 0.1
