"""Roof offsets from image evidence (:mod:`mlsbrn_geo.roof_search`) and ``prepare --offsets-from-image``."""

from __future__ import annotations

import json

import geopandas as gpd
import numpy as np
import pytest
from rasterio import features
from shapely import affinity
from shapely.geometry import Polygon, box

from mlsbrn_geo import roof_search
from mlsbrn_geo.cli import main
from mlsbrn_geo.prepare import prepare_dataset
from mlsbrn_geo.synthetic import SceneSpec, render_scene
from mlsbrn_geo.synthetic.io import write_geotiff

U = (1.2, 0.8)  # px of offset per metre of height


def _drawn(footprint: Polygon, height_m: float, size: int = 160, seed: int = 0) -> np.ndarray:
    """A textured ground, a dark facade band and a bright roof: the footprint moved by ``height * U``."""
    rng = np.random.default_rng(seed)
    img = 90 + rng.normal(0, 6, (size, size))
    roof = affinity.translate(footprint, height_m * U[0], height_m * U[1])
    facade = footprint.union(roof).convex_hull.difference(roof)

    def paint(poly, value):
        m = features.rasterize([(poly, 1)], out_shape=(size, size), fill=0, dtype="uint8").astype(bool)
        img[m] = value + rng.normal(0, 4, int(m.sum()))

    paint(facade, 55)
    paint(roof, 170)
    return img.astype(np.float32)


@pytest.mark.parametrize("height", [4.0, 12.0, 31.5])
def test_a_drawn_roof_is_found_at_its_height(height):
    fp = box(30, 30, 70, 62)
    fit = roof_search.fit_roofs(_drawn(fp, height), [fp], U, height_range_m=(2.0, 60.0))[0]
    assert fit.kept and fit.contrast >= roof_search.MIN_CONTRAST
    assert abs(fit.height_m - height) <= 0.5
    assert np.allclose(fit.offset_px, (fit.height_m * U[0], fit.height_m * U[1]))


def test_a_featureless_image_places_no_roof():
    fp = box(30, 30, 70, 62)
    flat = np.full((160, 160), 90.0, np.float32)
    fit = roof_search.fit_roofs(flat, [fp], U, height_range_m=(2.0, 60.0))[0]
    assert not fit.kept and fit.contrast == 0.0
    noise = np.random.default_rng(3).normal(90, 20, (160, 160)).astype(np.float32)
    assert not roof_search.fit_roofs(noise, [fp], U, height_range_m=(2.0, 60.0))[0].kept


def test_a_roof_moved_out_of_the_image_is_not_placed():
    fp = box(120, 120, 150, 150)  # the roof of a 30 m building would be 36 px further right and down
    img = _drawn(fp, 30.0)
    fit = roof_search.fit_roofs(img, [fp], U, height_range_m=(20.0, 60.0))[0]
    assert not fit.kept


def test_outline_samples_follow_the_ring():
    pts, nrm = roof_search.outline_samples(box(0, 0, 10, 4))
    assert len(pts) == 28
    assert np.allclose(np.hypot(nrm[:, 0], nrm[:, 1]), 1.0)
    on_edge = (
        np.isclose(pts[:, 0], 0)
        | np.isclose(pts[:, 0], 10)
        | np.isclose(pts[:, 1], 0)
        | np.isclose(pts[:, 1], 4)
    )
    assert on_edge.all()


def test_no_off_nadir_is_refused():
    with pytest.raises(ValueError, match="off-nadir 0"):
        roof_search.search_heights((2.0, 50.0), (0.0, 0.0))


def test_on_generated_scenes_most_placed_roofs_are_right():
    """The project's generator (RGB, 0.5 m, 38 deg): the share of footprints placed, and of those, the share
    within 2 px of the true offset. Small suburban houses are the hard case: their short outline also
    meets a fence, a road edge or another house far along the view."""
    placed = right = total = 0
    for seed, style in ((11, "suburb"), (12, "midrise")):
        sc = render_scene(SceneSpec(size=320, seed=seed, style=style, gsd_m=0.5, off_nadir_deg=38.0))
        inside = [b for b in sc.buildings if not b.truncated]
        fits = roof_search.fit_roofs(sc.image, [b.footprint for b in inside], sc.view.offset_px(1.0))
        for b, f in zip(inside, fits):
            total += 1
            if f.kept:
                placed += 1
                right += float(np.hypot(*(np.asarray(f.offset_px) - b.offset_px))) <= 2.0
    assert total >= 20
    assert placed >= 0.6 * total, (placed, total)
    assert right >= 0.7 * placed, (right, placed)  # 19 of 26 when written (benchmarks/roof_search.py)


# ------------------------------------------------------------------------------------------------------
# prepare --offsets-from-image
# ------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def scene_files(tmp_path_factory):
    """A generated 0.4 m scene at 35 deg written as a user has it: GeoTIFF with view tags + GeoJSON."""
    d = tmp_path_factory.mktemp("offsets_from_image")
    sc = render_scene(SceneSpec(size=400, seed=21, style="suburb", gsd_m=0.4, off_nadir_deg=35.0))
    write_geotiff(sc, d / "image.tif", overwrite=True)
    t = sc.transform
    to_map = (t.a, t.b, t.d, t.e, t.xoff, t.yoff)
    frame = gpd.GeoDataFrame(
        {"geometry": [affinity.affine_transform(b.footprint, to_map) for b in sc.buildings]}, crs=sc.crs
    )
    frame.to_crs("EPSG:4326").to_file(d / "footprints.geojson", driver="GeoJSON")
    return sc, d


def test_prepare_offsets_from_image_gives_oh_tiles_and_ignore_regions(scene_files, tmp_path):
    sc, d = scene_files
    rep = prepare_dataset(
        d / "image.tif", d / "footprints.geojson", tmp_path / "ds", val_fraction=0.0, offsets_from_image=True,
        tile_size=256, gsd_m=0.5, overlap_px=64,
    )  # fmt: skip
    o = rep.offsets_from_image
    assert o["searched"] == rep.buildings and o["placed"] + o["ignored"] == o["searched"]
    assert o["placed"] >= 0.6 * o["searched"]
    assert set(rep.tile_levels["train"]) == {"OH"}
    assert "roofs found in the image for" in rep.summary()
    coco = json.loads((tmp_path / "ds" / "train.json").read_text())
    images = {im["id"]: im for im in coco["images"]}
    errors = []
    scale = 0.4 / 0.5  # source px -> tile px
    for a in coco["annotations"]:
        b = sc.buildings[a["source_fid"]]
        if a["ignore_flag"]:
            assert a["supervision_level"] == "ignored" and "offset" not in a
            x, y, w, h = a["bbox"]
            fx, fy, fw, fh = a["footprint_bbox"]
            assert w > 0 and h > 0 and x <= fx + 1e-6 and y <= fy + 1e-6  # the region holds the footprint
            continue
        assert images[a["image_id"]]["supervision_level"] == "OH"
        assert a["offset_source"] == "image" and a["building_height"] > 0
        errors.append(np.hypot(*(np.asarray(a["offset"]) - np.asarray(b.offset_px) * scale)))
    errors = np.asarray(errors)
    assert len(errors) and np.mean(errors <= 2.0) >= 0.7, np.round(errors, 1)  # 0.80 when written


def test_offsets_from_image_without_view_angles_is_one_clear_line(scene_files, tmp_path, capsys):
    import rasterio

    sc, d = scene_files
    bare = tmp_path / "bare.tif"
    with rasterio.open(d / "image.tif") as src:
        prof, data = src.profile, src.read()
    with rasterio.open(bare, "w", **prof) as dst:
        dst.write(data)
    out = tmp_path / "out"
    code = main(["prepare", str(bare), "--footprints", str(d / "footprints.geojson"), "--offsets-from-image",
                 "--val-fraction", "0", "-o", str(out), "--quiet"])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "needs the view angles" in err[0], err
    assert not out.exists() and not [p for p in tmp_path.iterdir() if ".mlsbrn-" in p.name]


def test_offsets_from_image_at_nadir_is_one_clear_line(scene_files, tmp_path, capsys):
    import shutil

    sc, d = scene_files
    img = tmp_path / "nadir.tif"
    shutil.copy(d / "image.tif", img)
    (tmp_path / "nadir.tif.view.json").write_text(json.dumps({"off_nadir_deg": 0.0, "sensor_azimuth_deg": 90}))
    out = tmp_path / "out"
    code = main(["prepare", str(img), "--footprints", str(d / "footprints.geojson"), "--offsets-from-image",
                 "--val-fraction", "0", "-o", str(out), "--quiet"])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "not displaced" in err[0], err
    assert not out.exists()


def test_cli_offsets_from_image(scene_files, tmp_path, capsys):
    sc, d = scene_files
    out = tmp_path / "ds"
    code = main(["prepare", str(d / "image.tif"), "--footprints", str(d / "footprints.geojson"),
                 "--offsets-from-image", "--val-fraction", "0", "-o", str(out), "--quiet"])  # fmt: skip
    assert code == 0
    assert "roofs found in the image for" in capsys.readouterr().out
    doc = json.loads((out / "dataset.json").read_text())
    assert doc["offsets_from_image"]["placed"] > 0
