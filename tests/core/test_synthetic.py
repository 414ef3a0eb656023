"""Synthetic off-nadir generator: exact labels, rendering checks, writers, CLI, determinism."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
import rasterio
import shapely
from affine import Affine
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.affinity import translate
from shapely.geometry import Polygon, box
from shapely.strtree import STRtree

from mlsbrn_geo.errors import InputError, OutputError
from mlsbrn_geo.synthetic import (
    CLASS_FACADE,
    CLASS_ROOF,
    CLASS_SHADOW,
    STYLES,
    TAG_NAMESPACE,
    SceneSpec,
    build_model,
    collect_truth,
    render_large,
    render_scene,
    render_window,
    write_dataset,
    write_scene,
)
from mlsbrn_geo.view import angle_diff_deg, map_vector_to_pixel, offset_angle_deg

CASES = [
    (0, "suburb", 0.3, 12.0),
    (1, "midrise", 0.5, 25.0),
    (2, "highrise", 0.8, 40.0),
    (3, "mixed", 1.0, 5.0),
    (4, "highrise", 0.4, 45.0),
]


@pytest.fixture(scope="module", params=CASES, ids=[f"{c[1]}-{c[0]}" for c in CASES])
def scene(request):
    seed, style, gsd, off = request.param
    return render_scene(
        SceneSpec(size=384, seed=seed, style=style, gsd_m=gsd, off_nadir_deg=off), buffers=True
    )


def _apply(t: Affine, xy: np.ndarray) -> np.ndarray:
    return np.stack([t.a * xy[:, 0] + t.b * xy[:, 1] + t.c, t.d * xy[:, 0] + t.e * xy[:, 1] + t.f], axis=1)


def _ext(poly: Polygon) -> np.ndarray:
    return np.asarray(poly.exterior.coords)


def test_labels_exact(scene):
    assert scene.buildings, "a scene of 384 px should hold buildings"
    v = scene.view
    for b in scene.buildings:
        dx, dy = b.offset_px
        moved = translate(b.footprint, dx, dy)
        assert np.abs(_ext(moved) - _ext(b.roof)).max() < 0.01
        assert len(b.roof.interiors) == len(b.footprint.interiors)
        mag = b.height_m * math.tan(math.radians(v.off_nadir_deg)) / v.gsd_m
        assert abs(math.hypot(dx, dy) - mag) < 0.01
        if mag > 1e-6:
            assert float(angle_diff_deg(offset_angle_deg([dx, dy]), v.offset_angle_deg)) < 1e-6
        fb, rb = b.footprint.bounds, b.roof.bounds
        union = (min(fb[0], rb[0]), min(fb[1], rb[1]), max(fb[2], rb[2]), max(fb[3], rb[3]))
        assert np.allclose(b.building_bbox, union)
        inside = union[0] >= 0 and union[1] >= 0 and union[2] <= scene.width and union[3] <= scene.height
        assert b.truncated == (not inside)
        assert b.footprint.is_valid and b.footprint.area > 4.0
    assert len({b.id for b in scene.buildings}) == len(scene.buildings)


def test_footprints_do_not_overlap(scene):
    polys = [b.footprint for b in scene.buildings]
    tree = STRtree(polys)
    left, right = tree.query(polys, predicate="intersects")
    for i, j in zip(left, right):
        if i < j:
            assert polys[i].intersection(polys[j]).area < 1e-6


def test_heights_follow_style():
    hs = {
        s: [b.height_m for b in render_scene(SceneSpec(size=512, seed=5, style=s, gsd_m=0.5)).buildings]
        for s in ("suburb", "midrise", "highrise")
    }
    assert max(hs["suburb"]) <= 14.0 and np.median(hs["suburb"]) < np.median(hs["midrise"])
    assert np.median(hs["midrise"]) < np.median(hs["highrise"]) and max(hs["highrise"]) <= 250.0
    shapes = {
        b.shape
        for s in ("midrise", "highrise")
        for b in render_scene(SceneSpec(size=1024, seed=6, style=s, gsd_m=0.5)).buildings
    }
    assert {"rect", "L", "round"} <= shapes and shapes & {"U", "courtyard", "T"}


def _swept_by(poly: Polygon, vec) -> Polygon:
    """``poly`` swept along ``vec``: itself, its translate and the quads its edges sweep."""
    parts = [poly, translate(poly, *vec)]
    for ring in [poly.exterior, *poly.interiors]:
        c = np.asarray(ring.coords)
        for a, e in zip(c[:-1], c[1:]):
            q = Polygon([a, e, e + vec, a + vec])
            if q.area > 1e-9:
                parts.append(q)
    return shapely.union_all(parts)


def _swept(b) -> Polygon:
    """The image area of the building prism (footprint swept along its offset)."""
    return _swept_by(b.footprint, np.asarray(b.offset_px))


def _pixel_centres(poly, h, w):
    x0, y0, x1, y1 = (int(math.floor(v)) for v in poly.bounds)
    x0, y0, x1, y1 = max(0, x0), max(0, y0), min(w, x1 + 1), min(h, y1 + 1)
    if x1 <= x0 or y1 <= y0:
        return np.zeros((0, 2), dtype=int)
    cols, rows = np.meshgrid(np.arange(x0, x1), np.arange(y0, y1))
    pts = shapely.points(cols.ravel() + 0.5, rows.ravel() + 0.5)
    ok = shapely.contains(poly, pts)
    return np.stack([cols.ravel()[ok], rows.ravel()[ok]], axis=1)


def _unoccluded(scene, model):
    """Buildings whose roof no building drawn later (nearer the sensor) covers, geometrically."""
    order = [model.layout.buildings[i].id for i in model.order]
    rank = {bid: k for k, bid in enumerate(order)}
    by_id = {b.id: b for b in scene.buildings}
    swept = {b.id: _swept(b) for b in scene.buildings}
    el = math.radians(scene.sun_elevation_deg)
    bearing = math.radians(scene.sun_azimuth_deg + 180.0)
    per_m = map_vector_to_pixel([math.sin(bearing), math.cos(bearing)], scene.transform) / math.tan(el)
    out = []
    for b in scene.buildings:
        later = [swept[o] for o in by_id if rank[o] > rank[b.id]]
        if any(s.intersects(b.roof) for s in later):
            continue
        # taller buildings shade lower roofs: their footprint swept by the shadow above the roof level
        shaded = False
        for o in scene.buildings:
            if o.height_m > b.height_m + 0.5:
                ds = per_m * (o.height_m - b.height_m)
                shade = _swept_by(o.footprint, ds)
                shaded |= translate(shade, *b.offset_px).intersects(b.roof)
        if not shaded:
            out.append(b)
    return out


def test_unoccluded_roofs_show_roof_colour():
    spec = SceneSpec(size=384, seed=11, style="midrise", gsd_m=0.6, off_nadir_deg=20.0)
    for clean, tol in ((True, 1.01), (False, 14.0)):
        s = spec.with_(clean=clean)
        model = build_model(s)
        scene = render_scene(s, buffers=True)
        checked = 0
        for b in _unoccluded(scene, model):
            if b.roof_type != "flat" or b.truncated:
                continue
            px = _pixel_centres(b.roof.buffer(-1.5), scene.height, scene.width)
            if len(px) < 30:
                continue
            assert (scene.class_map[px[:, 1], px[:, 0]] == CLASS_ROOF).all()
            assert (scene.id_map[px[:, 1], px[:, 0]] == b.id).all()
            vals = scene.image[px[:, 1], px[:, 0]].astype(np.float64)
            med = np.median(vals, axis=0)
            assert np.abs(med - np.asarray(b.roof_rgb)).max() <= tol, (b.id, med, b.roof_rgb)
            checked += 1
        assert checked >= 3


def test_facades_only_between_footprint_and_roof_on_sensor_side():
    spec = SceneSpec(
        size=320, seed=3, style="suburb", gsd_m=0.5, off_nadir_deg=35.0, offset_angle_deg=30.0, clean=True
    )
    fp = box(100, 100, 160, 140)
    scene = render_scene(spec, buffers=True, footprints=[(fp, 40.0)])
    (b,) = scene.buildings
    ys, xs = np.nonzero((scene.class_map == CLASS_FACADE) & (scene.id_map == b.id))
    assert len(xs) > 200
    facade_pts = shapely.points(xs + 0.5, ys + 0.5)
    between = _swept(b).difference(b.roof).buffer(1.0)
    assert shapely.contains(between, facade_pts).all()
    # sensor side: the walls whose outward normal points against the offset (toward the sensor)
    u = np.array(scene.view.offset_unit)
    c = np.asarray(shapely.geometry.polygon.orient(b.footprint, 1.0).exterior.coords)  # counter-clockwise
    front = []
    for a, e in zip(c[:-1], c[1:]):
        n = np.array([e[1] - a[1], -(e[0] - a[0])])  # outward for a ccw ring (in x-right, y-up sense)
        if n @ u < 0:
            front.append(Polygon([a, e, e + b.offset_px, a + b.offset_px]))
    assert len(front) == 2
    assert shapely.contains(shapely.union_all(front).buffer(1.0), facade_pts).all()
    # the far side (beyond the roof along +offset) shows no facade
    far = translate(b.roof, *(3 * u)).difference(_swept(b).buffer(0.5))
    far_px = _pixel_centres(far, scene.height, scene.width)
    assert len(far_px) > 20 and not (scene.class_map[far_px[:, 1], far_px[:, 0]] == CLASS_FACADE).any()


def _clean(**kw) -> SceneSpec:
    """A 320 px clean scene (no texture, noise or blur) for exact rendering checks."""
    return SceneSpec(size=320, gsd_m=0.5, clean=True, **{"style": "midrise", **kw})


def test_taller_building_nearer_sensor_hides_what_is_behind():
    # offset angle 0: roofs lean to +x, the sensor is toward -x. A tall tower at small x leans over
    # a low building at larger x, which is farther from the sensor.
    spec = _clean(
        seed=2, off_nadir_deg=30.0, offset_angle_deg=0.0, sun_azimuth_deg=180.0, sun_elevation_deg=60.0
    )
    tower = box(60, 140, 100, 180)
    low = box(130, 130, 190, 190)
    scene = render_scene(spec, buffers=True, footprints=[(tower, 60.0), (low, 6.0)])
    bt, bl = sorted(scene.buildings, key=lambda b: -b.height_m)
    overlap = _swept(bt).intersection(bl.roof).buffer(-1.0)
    assert overlap.area > 200
    px = _pixel_centres(overlap, scene.height, scene.width)
    assert (scene.id_map[px[:, 1], px[:, 0]] == bt.id).all()
    # ... and in the image: those pixels do not show the low roof's colour
    low_only = bl.roof.difference(_swept(bt)).buffer(-1.0)
    lp = _pixel_centres(low_only, scene.height, scene.width)
    low_rgb = np.median(scene.image[lp[:, 1], lp[:, 0]].astype(float), axis=0)
    hid = scene.image[px[:, 1], px[:, 0]].astype(float)
    assert np.abs(low_rgb - np.asarray(bl.roof_rgb)).max() <= 1.01
    assert np.abs(hid - low_rgb).max(axis=1).min() > 3.0


@pytest.mark.parametrize("sun_az", [45.0, 200.0])
def test_shadows_fall_away_from_the_sun(sun_az):
    spec = _clean(seed=4, style="suburb", off_nadir_deg=0.0, sun_azimuth_deg=sun_az, sun_elevation_deg=40.0)
    fp = box(140, 140, 180, 180)
    scene = render_scene(spec, buffers=True, footprints=[(fp, 20.0)])
    bare = render_scene(spec, footprints=[])
    ys, xs = np.nonzero(scene.class_map == CLASS_SHADOW)
    assert len(xs) > 300
    c = np.array([xs.mean() + 0.5, ys.mean() + 0.5]) - np.array(fp.centroid.coords[0])
    b = math.radians(sun_az + 180.0)
    expect = map_vector_to_pixel([math.sin(b), math.cos(b)], scene.transform)
    assert float(angle_diff_deg(offset_angle_deg(c), offset_angle_deg(expect))) < 3.0
    # shadow length: h / tan(elevation) metres
    far = np.hypot(xs + 0.5 - 160, ys + 0.5 - 160).max()
    assert far == pytest.approx(20.0 / math.tan(math.radians(40.0)) / 0.5 + 20 * math.sqrt(2), rel=0.1)
    lit = bare.image[ys, xs].astype(float).mean()
    dark = scene.image[ys, xs].astype(float).mean()
    assert dark < 0.8 * lit


def test_taller_building_shades_a_lower_roof():
    # sun in the west (azimuth 270): shadows point east (+x). The low building east of the tower is
    # shaded on the rows the tower covers, lit on the others; it stays "roof" in the class buffer.
    spec = _clean(seed=6, off_nadir_deg=0.0, sun_azimuth_deg=270.0, sun_elevation_deg=45.0)
    tower, low = box(100, 140, 140, 180), box(150, 120, 210, 200)
    scene = render_scene(spec, buffers=True, footprints=[(tower, 60.0), (low, 6.0)])
    img = scene.image.astype(float).mean(axis=2)
    shaded = img[145:175, 155:205]
    lit = np.concatenate([img[123:137, 155:205], img[183:197, 155:205]])
    assert shaded.mean() < 0.8 * lit.mean()
    assert (scene.class_map[145:175, 155:205] == CLASS_ROOF).all()
    assert np.ptp(shaded) <= 1 and np.ptp(lit) <= 1  # clean mode: flat colours


def test_deterministic_and_seed_dependent():
    spec = SceneSpec(size=256, seed=7, style="mixed", gsd_m=0.5, off_nadir_deg=20.0)
    a, b = render_scene(spec), render_scene(spec)
    assert a.image.tobytes() == b.image.tobytes()
    assert [x.footprint.wkb for x in a.buildings] == [x.footprint.wkb for x in b.buildings]
    c = render_scene(spec.with_(seed=8))
    assert a.image.tobytes() != c.image.tobytes()


def test_random_view_varies_with_seed():
    views = {round(render_scene(SceneSpec(size=64, seed=s)).view.offset_angle_deg, 3) for s in range(6)}
    assert len(views) == 6


def test_pan_and_uint16():
    s = render_scene(SceneSpec(size=200, seed=1, bands="pan", dtype="uint16"))
    assert s.image.shape == (200, 200, 1) and s.image.dtype == np.uint16
    assert 2047 >= s.image.max() > 255
    s8 = render_scene(SceneSpec(size=200, seed=1))
    assert s8.image.shape == (200, 200, 3) and s8.image.dtype == np.uint8
    assert s8.image.std() > 10


@pytest.mark.parametrize(
    "kw,word",
    [
        ({"style": "downtown"}, "style"),
        ({"gsd_m": 2.0}, "gsd_m"),
        ({"off_nadir_deg": 60.0}, "off_nadir"),
        ({"bands": "nir"}, "bands"),
        ({"crs": "EPSG:4326"}, "UTM"),
        ({"size": 4}, "size"),
        ({"dtype": "f4"}, "dtype"),
    ],
)
def test_bad_spec_is_a_clear_error(kw, word):
    with pytest.raises(InputError, match=word):
        render_scene(SceneSpec(**kw))


def test_write_scene_georeference_truth_and_coco_agree(tmp_path):
    scene = render_scene(
        SceneSpec(size=300, seed=9, style="midrise", gsd_m=0.5, off_nadir_deg=30.0, crs="EPSG:32633")
    )
    paths = write_scene(scene, tmp_path / "out")
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted(
        ["image.tif", "truth.gpkg", "annotations.json", "preview.png"]
    )
    with rasterio.open(paths["image"]) as src:
        assert src.crs.to_epsg() == 32633
        assert src.transform.almost_equals(scene.transform)
        assert (src.width, src.height, src.count) == (300, 300, 3)
        assert np.array_equal(np.moveaxis(src.read(), 0, -1), scene.image)
        for tags in (src.tags(ns=TAG_NAMESPACE), src.tags()):
            assert float(tags["off_nadir_deg"]) == pytest.approx(30.0)
            assert float(tags["offset_angle_deg"]) == pytest.approx(scene.view.offset_angle_deg, abs=1e-5)
            assert float(tags["gsd_m"]) == pytest.approx(0.5)
            assert float(tags["sun_elevation_deg"]) == pytest.approx(scene.sun_elevation_deg, abs=1e-5)
        transform = src.transform
    import geopandas as gpd
    import pyogrio

    assert {name for name, _ in pyogrio.list_layers(paths["truth"])} == {"buildings", "roofs"}
    gdf = gpd.read_file(paths["truth"], layer="buildings")
    roofs = gpd.read_file(paths["truth"], layer="roofs")
    assert gdf.crs.to_epsg() == 32633 and len(gdf) == len(scene.buildings) == len(roofs)
    inv = ~transform
    by_id = {b.id: b for b in scene.buildings}
    for row, roof_row in zip(gdf.itertuples(), roofs.itertuples()):
        b = by_id[row.id]
        back = shapely.transform(row.geometry, lambda xy: _apply(inv, xy))
        assert np.abs(np.asarray(back.exterior.coords) - _ext(b.footprint)).max() < 1e-6
        back_r = shapely.transform(roof_row.geometry, lambda xy: _apply(inv, xy))
        assert np.abs(np.asarray(back_r.exterior.coords) - _ext(b.roof)).max() < 1e-6
        assert row.height_m == pytest.approx(b.height_m)
        assert (row.offset_dx_px, row.offset_dy_px) == pytest.approx(b.offset_px)
    coco = json.loads(paths["annotations"].read_text())
    (img,) = coco["images"]
    assert img["file_name"] == "image.tif" and (img["width"], img["height"]) == (300, 300)
    for k in (
        "gsd_m",
        "off_nadir_deg",
        "offset_angle_deg",
        "sun_azimuth_deg",
        "sun_elevation_deg",
        "style",
        "seed",
    ):
        assert k in img
    assert coco["categories"] == [{"id": 1, "name": "building", "supercategory": "building"}]
    assert len(coco["annotations"]) == len(scene.buildings)
    for ann in coco["annotations"]:
        b = by_id[ann["building_id"]]
        roof = np.asarray(ann["roof_mask"]).reshape(-1, 2)
        foot = np.asarray(ann["footprint_mask"]).reshape(-1, 2)
        assert ann["segmentation"] == [ann["roof_mask"]]
        assert np.abs(roof - foot - np.asarray(ann["offset"])).max() < 0.01
        assert ann["building_height"] == pytest.approx(b.height_m, abs=1e-3)
        x, y, w, h = ann["bbox"]
        assert ann["bbox"] == ann["roof_bbox"]
        assert (x, y, x + w, y + h) == pytest.approx(b.roof.bounds, abs=1e-3)
        bx, by, bw, bh = ann["building_bbox"]
        assert (bx, by, bx + bw, by + bh) == pytest.approx(b.building_bbox, abs=1e-3)
        assert ann["area"] == pytest.approx(b.roof.area, rel=1e-4)
        assert ann["iscrowd"] == 0 and ann["ignore_flag"] == 0 and ann["category_id"] == 1
        assert len(ann["footprint_holes"]) == len(b.footprint.interiors)
    with pytest.raises(OutputError, match="overwrite"):
        write_scene(scene, tmp_path / "out")
    write_scene(scene, tmp_path / "out", overwrite=True)


def test_courtyard_holes_reach_coco(tmp_path):
    for seed in range(40):
        scene = render_scene(SceneSpec(size=512, seed=seed, style="midrise", gsd_m=0.4))
        holed = [b for b in scene.buildings if b.footprint.interiors]
        if holed:
            break
    assert holed, "some midrise scene should hold a courtyard"
    write_scene(scene, tmp_path)
    anns = json.loads((tmp_path / "annotations.json").read_text())["annotations"]
    with_holes = [a for a in anns if a["footprint_holes"]]
    assert len(with_holes) == len(holed)
    a = with_holes[0]
    hole_r = np.asarray(a["roof_holes"][0]).reshape(-1, 2)
    hole_f = np.asarray(a["footprint_holes"][0]).reshape(-1, 2)
    assert np.abs(hole_r - hole_f - np.asarray(a["offset"])).max() < 0.01


def test_render_large_matches_in_memory(tmp_path):
    spec = SceneSpec(size=(300, 420), seed=5, style="highrise", gsd_m=0.5, off_nadir_deg=30.0, clean=True)
    mem = render_scene(spec)
    large = render_large(spec, tmp_path / "big.tif", block=128)
    with rasterio.open(tmp_path / "big.tif") as src:
        img = np.moveaxis(src.read(), 0, -1)
        assert src.transform.almost_equals(mem.transform)
    # no noise in clean mode: blocks match except for rare edge pixels (OpenCV clips polygons per block)
    differ = (img != mem.image).any(axis=2)
    assert differ.mean() < 0.003
    assert [b.footprint.wkb for b in large.buildings] == [b.footprint.wkb for b in mem.buildings]
    noisy = spec.with_(clean=False)
    render_large(noisy, tmp_path / "n.tif", block=128)
    with rasterio.open(tmp_path / "n.tif") as src:
        img = np.moveaxis(src.read(), 0, -1).astype(np.float32)
    ref = render_scene(noisy).image.astype(np.float32)
    # only the per-block sensor noise and grain differ: local means agree
    diff = np.abs(cv2.blur(img, (9, 9)) - cv2.blur(ref, (9, 9)))
    assert diff.mean() < 1.5


def test_write_dataset(tmp_path):
    paths = write_dataset(
        tmp_path / "ds", 3, size=128, seed=1, style=["suburb", "highrise"], off_nadir_deg=(10.0, 40.0)
    )
    files = sorted(p.name for p in paths["images"].iterdir())
    assert files == ["000000.tif", "000001.tif", "000002.tif"]
    coco = json.loads(paths["annotations"].read_text())
    assert [i["file_name"] for i in coco["images"]] == [f"images/{f}" for f in files]
    assert all(
        10.0 <= i["off_nadir_deg"] <= 40.0 and i["style"] in ("suburb", "highrise") for i in coco["images"]
    )
    assert len({i["seed"] for i in coco["images"]}) == 3
    ids = [a["id"] for a in coco["annotations"]]
    assert ids == list(range(1, len(ids) + 1)) and {a["image_id"] for a in coco["annotations"]} <= {1, 2, 3}
    with pytest.raises(InputError, match="unknown"):
        write_dataset(tmp_path / "ds2", 1, size=64, colour="red")


def test_cli_writes_the_four_files_and_dataset(tmp_path, capsys):
    from mlsbrn_geo.cli import main

    out = tmp_path / "scene"
    assert (
        main(
            [
                "synth",
                str(out),
                "--size",
                "192",
                "--seed",
                "1",
                "--style",
                "suburb",
                "--gsd",
                "0.4",
                "--off-nadir",
                "30",
                "--quiet",
            ]
        )
        == 0
    )
    assert sorted(p.name for p in out.iterdir()) == [
        "annotations.json",
        "image.tif",
        "preview.png",
        "truth.gpkg",
    ]
    with rasterio.open(out / "image.tif") as src:
        assert float(src.tags()["off_nadir_deg"]) == 30.0 and src.res == (0.4, 0.4)
    assert main(["synth", str(out), "--size", "192", "--quiet"]) != 0
    assert "overwrite" in capsys.readouterr().err
    assert main(["synth", str(out), "--size", "192", "--quiet", "--overwrite", "--bands", "pan"]) == 0
    ds = tmp_path / "ds"
    assert main(["synth", str(ds), "--size", "96", "--tiles", "2", "--gsd", "0.5,0.9", "--quiet"]) == 0
    assert len(list((ds / "images").glob("*.tif"))) == 2 and (ds / "annotations.json").exists()
    assert main(["synth", str(tmp_path / "bad"), "--style", "nowhere", "--quiet"]) != 0


def test_all_styles_render():
    for k, style in enumerate(STYLES):
        s = render_scene(SceneSpec(size=128, seed=k, style=style))
        assert s.image.shape == (128, 128, 3)


def test_window_renders_are_seamless_in_clean_mode():
    spec = SceneSpec(size=256, seed=12, style="midrise", clean=True)
    model = build_model(spec)
    full, _, _ = render_window(model, (0, 0, 256, 256))
    part, _, _ = render_window(model, (64, 96, 100, 80))
    assert (full[64:164, 96:176] != part).any(axis=2).mean() < 0.01
    assert len(collect_truth(model)) > 0


def test_custom_transform_used_for_map_polygons():
    s = render_scene(SceneSpec(size=64, seed=1, origin=(500000.0, 4000000.0), gsd_m=0.5))
    assert s.transform == Affine(0.5, 0, 500000.0, 0, -0.5, 4000000.0)


def test_large_path_writes_four_files_and_cancels_cleanly(tmp_path, monkeypatch):
    from mlsbrn_geo.errors import Cancelled
    from mlsbrn_geo.progress import CancelToken
    from mlsbrn_geo.synthetic import io as synth_io

    monkeypatch.setattr(synth_io, "IN_MEMORY_MAX_PIXELS", 100 * 100)
    calls = []
    spec = SceneSpec(size=(256, 320), seed=3, style="midrise", gsd_m=0.5, off_nadir_deg=20.0)
    paths = synth_io.write_scene_from_spec(
        spec, tmp_path / "big", block=128, progress=lambda d, t, m: calls.append(d)
    )
    assert sorted(p.name for p in paths.values()) == [
        "annotations.json",
        "image.tif",
        "preview.png",
        "truth.gpkg",
    ]
    assert calls[-1] == 6  # 2 x 3 blocks
    with rasterio.open(paths["image"]) as src:
        assert (src.height, src.width) == (256, 320) and src.tags(ns=TAG_NAMESPACE)["style"] == "midrise"
    n_ann = len(json.loads(paths["annotations"].read_text())["annotations"])
    assert n_ann == len(render_scene(spec).buildings) > 0
    token = CancelToken()

    def cancel_after_first(done, total, msg):
        token.cancel()

    with pytest.raises(Cancelled):
        render_large(spec, tmp_path / "c.tif", block=128, progress=cancel_after_first, cancel=token)
    assert not (tmp_path / "c.tif").exists() and not list(tmp_path.glob(".c.tif*"))


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    style=st.sampled_from(STYLES),
    gsd=st.floats(0.3, 1.0),
    off=st.floats(0.0, 45.0),
    angle=st.floats(0.0, 360.0, exclude_max=True),
)
def test_labels_exact_for_any_view(seed, style, gsd, off, angle):
    s = render_scene(
        SceneSpec(size=160, seed=seed, style=style, gsd_m=gsd, off_nadir_deg=off, offset_angle_deg=angle)
    )
    t = math.tan(math.radians(off)) / gsd
    for b in s.buildings:
        v = np.asarray(b.offset_px)
        assert np.abs(_ext(b.roof) - _ext(b.footprint) - v).max() < 0.01
        assert abs(np.hypot(*v) - b.height_m * t) < 0.01
        if np.hypot(*v) > 1e-6:
            assert float(angle_diff_deg(offset_angle_deg(v), angle)) < 1e-6
        assert b.footprint.is_valid
