"""``mlsbrn prepare``: GIS layers -> a multi-level BONAI-format COCO dataset (issue 18).

The fixture: a 400 x 360 px UTM GeoTIFF at 0.4 m (resampled to the 0.5 m tiles) with view tags, and a
footprint GeoJSON in EPSG:4326 with a ``levels`` field (numbers, nulls, text).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import geopandas as gpd
import numpy as np
import pytest
import rasterio
import shapely
from affine import Affine
from shapely.geometry import Polygon, box

from mlsbrn_geo import view as view_geometry
from mlsbrn_geo.cli import main
from mlsbrn_geo.errors import Cancelled, InputError
from mlsbrn_geo.prepare import prepare_dataset
from mlsbrn_geo.progress import CancelToken

UTM = "EPSG:32633"
X0, Y0 = 500_000.0, 5_300_000.0  # top-left corner, metres
GSD = 0.4
W, H = 400, 360
OFF_NADIR, AZIMUTH = 25.0, 120.0
TILING = ["--tile-size", "128", "--gsd", "0.5", "--overlap", "32"]
KW = dict(tile_size=128, gsd_m=0.5, overlap_px=32)


def _image(path: Path, georef: bool = True, tags: bool = True) -> Path:
    rng = np.random.default_rng(0)
    data = rng.integers(0, 255, (3, H, W), dtype=np.uint8)
    prof = dict(driver="GTiff", width=W, height=H, count=3, dtype="uint8")
    if georef:
        prof.update(crs=UTM, transform=Affine(GSD, 0, X0, 0, -GSD, Y0))
    with rasterio.open(path, "w", **prof) as dst:
        dst.write(data)
        if tags:
            dst.update_tags(off_nadir_deg=str(OFF_NADIR), sensor_azimuth_deg=str(AZIMUTH))
    return path


def _footprints_utm():
    """(polygons in UTM, levels values): rectangles, an L shape, a courtyard, one on the image edge,
    a bow-tie (invalid), one far away."""
    polys, levels = [], []
    rng = np.random.default_rng(1)
    for k in range(24):
        cx = X0 + 10 + (k % 6) * 26 + rng.uniform(0, 4)
        cy = Y0 - 10 - (k // 6) * 34 - rng.uniform(0, 4)
        w, h = rng.uniform(6, 14), rng.uniform(6, 14)
        polys.append(box(cx, cy - h, cx + w, cy))
        levels.append(None if k % 5 == 0 else int(1 + k % 4))
    polys.append(
        Polygon(
            [
                (X0 + 20, Y0 - 120),
                (X0 + 40, Y0 - 120),
                (X0 + 40, Y0 - 130),
                (X0 + 30, Y0 - 130),
                (X0 + 30, Y0 - 140),
                (X0 + 20, Y0 - 140),
            ]
        )
    )  # L
    levels.append(3)
    outer = box(X0 + 60, Y0 - 140, X0 + 80, Y0 - 120)
    polys.append(outer.difference(box(X0 + 66, Y0 - 134, X0 + 74, Y0 - 126)))  # courtyard
    levels.append("2")
    polys.append(box(X0 + W * GSD - 5, Y0 - 60, X0 + W * GSD + 5, Y0 - 50))  # crosses the image's right edge
    levels.append(4)
    polys.append(
        Polygon([(X0 + 100, Y0 - 100), (X0 + 110, Y0 - 110), (X0 + 110, Y0 - 100), (X0 + 100, Y0 - 110)])
    )
    levels.append(2)  # bow-tie: repaired by make_valid into two triangles
    polys.append(box(X0 + 5000, Y0 - 5000, X0 + 5010, Y0 - 4990))  # outside the image
    levels.append(1)
    polys.append(box(X0 + 130, Y0 - 100, X0 + 140, Y0 - 90))
    levels.append("n/a")  # text: no height
    return polys, levels


def _geojson(path: Path, polys=None, levels=None, crs="EPSG:4326", **extra) -> Path:
    if polys is None:
        polys, levels = _footprints_utm()
    df = gpd.GeoDataFrame(
        {"levels": [str(v) if v is not None else None for v in levels], **extra},
        geometry=list(polys),
        crs=UTM,
    )
    df.to_crs(crs).to_file(path, driver="GeoJSON")
    return path


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    d = tmp_path_factory.mktemp("prep")
    return _image(d / "scene.tif"), _geojson(d / "footprints.geojson"), d


def _tile_polygon(a, key="footprint_mask", holes="footprint_holes") -> Polygon:
    ring = np.asarray(a[key], np.float64).reshape(-1, 2)
    inner = [np.asarray(h, np.float64).reshape(-1, 2) for h in a.get(holes, [])]
    return Polygon(ring, inner)


def _to_map(poly: Polygon, t) -> Polygon:
    t = Affine(*t)
    return shapely.transform(
        poly,
        lambda xy: np.column_stack(
            [t.a * xy[:, 0] + t.b * xy[:, 1] + t.c, t.d * xy[:, 0] + t.e * xy[:, 1] + t.f]
        ),
    )


def _polys(g):
    return [p for p in getattr(g, "geoms", [g]) if p.geom_type == "Polygon" and not p.is_empty]


def _read(ds: Path):
    out = {}
    for s in ("train", "val"):
        out[s] = json.loads((ds / f"{s}.json").read_text())
    return out


def test_alignment_levels_and_offsets(inputs):
    """Every annotation maps back to its source polygon (IoU > 0.99) and carries the specified level."""
    img, fp, d = inputs
    out = d / "ds"
    rep = prepare_dataset(img, fp, out, levels_field="levels", storey_m=3.0, val_fraction=0.25, **KW)
    src = gpd.read_file(fp).to_crs(UTM)
    levels = [float(v) if v not in (None, "n/a") and v == v else None for v in src["levels"]]
    coco = _read(out)
    assert rep.repaired == 1 and rep.outside_image == 1
    assert coco["train"]["images"] and coco["val"]["images"]
    n = 0
    seen = set()
    for split, c in coco.items():
        by_img = {r["id"]: r for r in c["images"]}
        for a in c["annotations"]:
            rec = by_img[a["image_id"]]
            assert rec["split"] == split and rec["crs"] == UTM and rec["width"] == 128
            fid = a["source_fid"]
            seen.add(fid)
            # the pixel polygon -> map -> IoU with the reprojected source clipped to the tile
            tile_map = _to_map(box(0, 0, rec["valid_shape"][1], rec["valid_shape"][0]), rec["transform"])
            got = _to_map(_tile_polygon(a), rec["transform"])
            source = src.geometry[fid]
            if not source.is_valid:  # the bow-tie: two buildings, one per part
                source = shapely.make_valid(source)
            source = max(_polys(source), key=lambda p: p.intersection(got).area)
            cut = source.intersection(tile_map)
            ref = max(_polys(cut), key=lambda p: p.area)
            iou = got.intersection(ref).area / got.union(ref).area
            assert iou > 0.99, (fid, iou)
            assert a["truncated"] == (cut.area < source.area * (1 - 1e-6))
            # the level its attributes support: levels -> height (x 3 m) -> with the view, an offset
            want = "N" if levels[fid] is None else "OH"
            assert a["supervision_level"] == want, fid
            # the image's level is the weakest of its annotations, and the trainer's fields agree
            assert rec["supervision_level"] == max(
                (b["supervision_level"] for b in c["annotations"] if b["image_id"] == rec["id"]),
                key="OH H N".split().index,
            )
            if rec["supervision_level"] != "N":
                assert a["building_height"] == pytest.approx(levels[fid] * 3.0)
            else:
                assert "building_height" not in a
            if rec["supervision_level"] == "OH":
                v = view_geometry.offset_from_view(
                    levels[fid] * 3.0, OFF_NADIR, AZIMUTH, (GSD, 0, X0, 0, -GSD, Y0)
                )
                sx = rec["transform"][0] / GSD
                assert a["offset"] == pytest.approx([v[0] / sx, v[1] / sx], abs=1e-3)
                roof = _tile_polygon(a, "roof_mask", "roof_holes")
                assert roof.is_valid and a["offset_source"] == "view"
                assert rec["off_nadir_deg"] == pytest.approx(OFF_NADIR)
            else:
                assert "offset" not in a and "roof_mask" not in a
            n += 1
    assert n == rep.annotations and n > len(seen)  # buildings in overlapping tiles appear more than once
    ids = [i for i, v in enumerate(src.geometry) if v.intersects(box(X0, Y0 - H * GSD, X0 + W * GSD, Y0))]
    train_val_ids = seen
    assert train_val_ids <= set(ids)
    assert rep.building_levels["N"] == sum(levels[i] is None for i in ids)
    assert rep.truncated > 0 and rep.val_tiles == len(coco["val"]["images"])
    # no validation tile overlaps a training tile
    for a in coco["val"]["images"]:
        for b in coco["train"]["images"]:
            ax, ay, aw, ah = a["window"]
            bx, by, bw, bh = b["window"]
            assert not (ax < bx + bw and bx < ax + aw and ay < by + bh and by < ay + ah)
    # tiles are 8-bit RGB GeoTIFFs with the tile's georeference
    rec = coco["train"]["images"][0]
    with rasterio.open(out / rec["file_name"]) as t:
        assert (t.count, t.dtypes[0], t.width) == (3, "uint8", 128)
        assert tuple(t.transform)[:6] == pytest.approx(rec["transform"])
    meta = json.loads((out / "dataset.json").read_text())
    assert meta["buildings"] == rep.buildings and meta["view"]["off_nadir_deg"] == OFF_NADIR


def test_levels_without_view_are_h_and_height_field(inputs, tmp_path):
    img, fp, d = inputs
    rep = prepare_dataset(
        img, fp, tmp_path / "a", levels_field="levels", storey_m=4.0, use_view=False, val_fraction=0, **KW
    )
    coco = _read(tmp_path / "a")
    assert rep.val_tiles == 0 and not coco["val"]["images"]
    anns = coco["train"]["annotations"]
    assert {a["supervision_level"] for a in anns} == {"H", "N"}
    assert all("offset" not in a for a in anns)
    src = gpd.read_file(fp)
    for a in anns:
        if a["supervision_level"] == "H" and "building_height" in a:
            assert a["building_height"] == pytest.approx(float(src["levels"][a["source_fid"]]) * 4.0)
    # a height field in metres, and no view angles in the image: X^H
    plain = _image(tmp_path / "plain.tif", tags=False)
    polys, _ = _footprints_utm()
    fp2 = _geojson(tmp_path / "h.geojson", polys[:8], [1] * 8, height=[7.5] * 8)
    rep = prepare_dataset(plain, fp2, tmp_path / "b", height_field="height", val_fraction=0, **KW)
    assert rep.building_levels == {"OH": 0, "H": 8, "N": 0} and rep.warnings
    assert {r["supervision_level"] for r in _read(tmp_path / "b")["train"]["images"]} == {"H"}


def test_roof_layer_gives_oh(inputs, tmp_path):
    img, _, _ = inputs
    plain = _image(tmp_path / "plain.tif", tags=False)
    polys, _ = _footprints_utm()
    feet = polys[1:5]
    roofs = [shapely.affinity.translate(p, 2.0, 1.2) for p in feet]  # metres east / north
    fp = _geojson(tmp_path / "f.geojson", feet, [2] * 4, h=[6.0] * 4)
    gpd.GeoDataFrame(geometry=roofs, crs=UTM).to_crs("EPSG:3857").to_file(tmp_path / "r.gpkg")
    rep = prepare_dataset(
        plain, fp, tmp_path / "ds", height_field="h", roofs=tmp_path / "r.gpkg", val_fraction=0, **KW
    )
    assert rep.roofs_matched == 4 and rep.building_levels["OH"] == 4
    coco = _read(tmp_path / "ds")["train"]
    for a in coco["annotations"]:
        rec = next(r for r in coco["images"] if r["id"] == a["image_id"])
        s = rec["transform"][0]
        assert a["offset_source"] == "roofs"
        assert a["offset"] == pytest.approx([2.0 / s, -1.2 / s], abs=0.05)


def _run(args, capsys):
    code = main(args)
    err = capsys.readouterr().err.strip().splitlines()
    return code, err


def _nothing_written(folder: Path, out: Path) -> None:
    assert not out.exists()
    assert not [p for p in folder.iterdir() if ".mlsbrn-" in p.name]


@pytest.mark.parametrize(
    "case",
    ["no_overlap", "no_crs", "empty", "missing_field", "text_field", "no_georef", "bad_layer", "not_vector"],
)
def test_bad_inputs_one_line_nothing_written(case, inputs, tmp_path, capsys):
    img, fp, _ = inputs
    args = ["prepare", str(img), "--footprints", str(fp), "--levels-field", "levels"]
    want = {
        "no_overlap": "overlaps",
        "no_crs": "no CRS",
        "empty": "empty",
        "missing_field": "not a field",
        "text_field": "holds no numbers",
        "no_georef": "no CRS / georeference",
        "bad_layer": "has no layer",
        "not_vector": "not a vector file",
    }[case]
    polys, levels = _footprints_utm()
    if case == "no_overlap":
        far = [shapely.affinity.translate(p, 50_000, 0) for p in polys]
        args[3] = str(_geojson(tmp_path / "far.geojson", far, levels))
    elif case == "no_crs":
        gpd.GeoDataFrame({"levels": [1] * 3}, geometry=polys[:3]).to_file(tmp_path / "x.shp")
        args[3] = str(tmp_path / "x.shp")
    elif case == "empty":
        (tmp_path / "e.geojson").write_text('{"type": "FeatureCollection", "features": []}')
        args[3] = str(tmp_path / "e.geojson")
    elif case == "missing_field":
        args[-1] = "storeys"
    elif case == "text_field":
        args[-1] = "name"
        args[3] = str(_geojson(tmp_path / "t.geojson", polys, levels, name=["a"] * len(polys)))
    elif case == "no_georef":
        args[1] = str(_image(tmp_path / "raw.tif", georef=False))
    elif case == "bad_layer":
        args += ["--layer", "roads"]
    elif case == "not_vector":
        args[3] = str(img)
    out = tmp_path / "out" / "ds"
    out.parent.mkdir()
    code, err = _run(args + TILING + ["-o", str(out), "--quiet"], capsys)
    assert code == 2 and len(err) == 1, err
    assert err[0].startswith("mlsbrn prepare: error:") and want in err[0], err
    _nothing_written(out.parent, out)


def test_cancel_and_existing_output(inputs, tmp_path, capsys):
    img, fp, _ = inputs
    token = CancelToken()
    calls = []

    def progress(done, total, msg):
        calls.append((done, total))
        if done >= 2:
            token.cancel()

    with pytest.raises(Cancelled):
        prepare_dataset(img, fp, tmp_path / "ds", val_fraction=0, progress=progress, cancel=token, **KW)
    assert calls and calls[-1][1] > 2
    _nothing_written(tmp_path, tmp_path / "ds")
    # an existing non-empty folder is refused without --overwrite; with it, only an earlier dataset is replaced
    old = tmp_path / "old"
    old.mkdir()
    (old / "keep.txt").write_text("x")
    base = ["prepare", str(img), "--footprints", str(fp), "--quiet", "--val-fraction", "0"] + TILING
    code, err = _run(base + ["-o", str(old)], capsys)
    assert code == 2 and "--overwrite" in err[0] and (old / "keep.txt").exists()
    code, err = _run(base + ["-o", str(old), "--overwrite"], capsys)
    assert code == 2 and "not a dataset written by mlsbrn prepare" in err[0] and (old / "keep.txt").exists()
    ds = tmp_path / "ds2"
    assert _run(base + ["-o", str(ds)], capsys)[0] == 0
    (ds / "images" / "stale.tif").write_text("x")
    assert _run(base + ["-o", str(ds), "--overwrite"], capsys)[0] == 0
    assert not (ds / "images" / "stale.tif").exists() and (ds / "train.json").is_file()
    _nothing_written(tmp_path, tmp_path / "none")
    # an input inside the output folder is refused (an --overwrite would remove it)
    code, err = _run(
        [
            "prepare",
            str(ds / "images" / "000001.tif"),
            "--footprints",
            str(fp),
            "-o",
            str(ds),
            "--overwrite",
            "--quiet",
        ]
        + TILING,
        capsys,
    )
    assert code == 2 and "lies in the output folder" in err[0] and (ds / "images" / "000001.tif").is_file()
    with pytest.raises(InputError, match="not both"):
        prepare_dataset(img, fp, tmp_path / "z", height_field="a", levels_field="b", **KW)


def test_prepare_runs_without_torch(inputs, tmp_path):
    """The CLI command in a process where torch and the training package cannot be imported."""
    img, fp, _ = inputs
    out = tmp_path / "ds"
    code = (
        "import sys\n"
        "sys.modules['torch'] = None; sys.modules['torchvision'] = None; sys.modules['mlsbrn_train'] = None\n"
        "from mlsbrn_geo.cli import main\n"
        f"rc = main(['prepare', {str(img)!r}, '--footprints', {str(fp)!r}, '--levels-field', 'levels', "
        f"'-o', {str(out)!r}, '--quiet', '--val-fraction', '0'])\n"
        "assert 'torch' not in sys.modules or sys.modules['torch'] is None\n"
        "sys.exit(rc)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith("wrote ") and "building levels: OH" in res.stdout
    meta = json.loads((out / "dataset.json").read_text())
    # the default model's tiling: its training tile and GSD
    assert meta["tiling_from"].startswith("mlsbrn-default") and meta["gsd_m"] == 0.5
    from mlsbrn_geo.api import DEFAULT_MODEL
    from mlsbrn_geo.model import OnnxModel

    trained_on = OnnxModel(DEFAULT_MODEL, threads=1).metadata.training["tile_size"]
    assert math.isclose(meta["tile_size"], trained_on)


def test_roofs_without_heights_take_the_view_height(inputs, tmp_path):
    """A matched roof and the image's view angles give an offset and the height eq. (1) implies."""
    img, _, _ = inputs
    polys, _ = _footprints_utm()
    feet = polys[1:4]
    v = view_geometry.offset_from_view(9.0, OFF_NADIR, AZIMUTH, (1, 0, 0, 0, 1, 0))  # metres east / north
    roofs = [shapely.affinity.translate(p, v[0], v[1]) for p in feet]
    fp = _geojson(tmp_path / "f.geojson", feet, [None] * 3)
    gpd.GeoDataFrame(geometry=roofs, crs=UTM).to_file(tmp_path / "r.geojson")
    rep = prepare_dataset(img, fp, tmp_path / "ds", roofs=tmp_path / "r.geojson", val_fraction=0, **KW)
    assert rep.roofs_matched == 3 and rep.building_levels == {"OH": 3, "H": 0, "N": 0}
    anns = _read(tmp_path / "ds")["train"]["annotations"]
    assert anns and all(a["building_height"] == pytest.approx(9.0, abs=1e-3) for a in anns)


def test_warnings_and_stale_temporaries(inputs, tmp_path):
    img, fp, _ = inputs
    # a folder left by a killed run of this host (its process is gone) is removed by the next run
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    )
    from mlsbrn_geo.prepare import _HOST

    stale = tmp_path / f".ds.mlsbrn-prepare-{_HOST}-{int(dead.stdout)}-0123abcd.part"
    (stale / "images").mkdir(parents=True)
    other = tmp_path / ".ds.mlsbrn-prepare-elsewhere-1-0123abcd.part"  # another host's: kept
    other.mkdir()
    rep = prepare_dataset(img, fp, tmp_path / "ds", levels_field="levels", val_fraction=0, **KW)
    assert not stale.exists() and other.exists()
    # the features without a usable value are counted: 5 nulls, 1 text ("n/a")
    assert any(w.startswith("6 of 30 features have no usable levels") for w in rep.warnings), rep.warnings


def test_failure_mid_way_leaves_nothing(inputs, tmp_path, monkeypatch, capsys):
    """A write that fails after some tiles (here: the disk fills up at the third) leaves no folder."""
    import mlsbrn_geo.prepare as prep

    img, fp, _ = inputs
    real = prep._write_tile
    calls = []

    def failing(path, *a, **k):
        calls.append(path)
        if len(calls) == 3:
            raise OSError(28, "No space left on device", str(path))
        return real(path, *a, **k)

    monkeypatch.setattr(prep, "_write_tile", failing)
    out = tmp_path / "ds"
    code, err = _run(
        ["prepare", str(img), "--footprints", str(fp), "-o", str(out), "--quiet", "--val-fraction", "0"]
        + TILING,
        capsys,
    )
    assert len(calls) == 3 and code == 2 and len(err) == 1 and "No space left" in err[0]
    _nothing_written(tmp_path, out)


def test_geographic_image_and_non_polygon_features(tmp_path):
    """An image in EPSG:4326 (degrees) and footprints in UTM with a point and a line among them: the
    annotations still map back to their polygons (IoU > 0.99); the point and the line are counted."""
    from rasterio.warp import transform_bounds

    left, bottom, right, top = transform_bounds(UTM, "EPSG:4326", X0, Y0 - H * GSD, X0 + W * GSD, Y0)
    img = tmp_path / "geo.tif"
    rng = np.random.default_rng(2)
    with rasterio.open(
        img,
        "w",
        driver="GTiff",
        width=W,
        height=H,
        count=3,
        dtype="uint8",
        crs="EPSG:4326",
        transform=rasterio.transform.from_bounds(left, bottom, right, top, W, H),
    ) as dst:
        dst.write(rng.integers(0, 255, (3, H, W), dtype=np.uint8))
    polys, _ = _footprints_utm()
    geoms = polys[:12] + [
        shapely.Point(X0 + 50, Y0 - 50),
        shapely.LineString([(X0 + 5, Y0 - 5), (X0 + 30, Y0 - 9)]),
    ]
    fp = tmp_path / "f.gpkg"
    gpd.GeoDataFrame({"h": [6.0] * len(geoms)}, geometry=geoms, crs=UTM).to_file(fp)
    rep = prepare_dataset(img, fp, tmp_path / "ds", height_field="h", val_fraction=0, **KW)
    assert rep.skipped_not_polygon == 2 and rep.buildings == 12
    src = gpd.read_file(fp).to_crs("EPSG:4326")
    coco = _read(tmp_path / "ds")["train"]
    by_img = {r["id"]: r for r in coco["images"]}
    assert coco["annotations"]
    for a in coco["annotations"]:
        rec = by_img[a["image_id"]]
        assert rec["crs"] == "EPSG:4326" and rec["gsd_m"] == pytest.approx(0.5, rel=0.02)
        tile_map = _to_map(box(0, 0, rec["valid_shape"][1], rec["valid_shape"][0]), rec["transform"])
        ref = max(_polys(src.geometry[a["source_fid"]].intersection(tile_map)), key=lambda p: p.area)
        got = _to_map(_tile_polygon(a), rec["transform"])
        assert got.intersection(ref).area / got.union(ref).area > 0.99
