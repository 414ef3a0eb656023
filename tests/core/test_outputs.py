"""GeoPackage and CityJSON outputs: readable by GIS tools, valid three ways, written atomically."""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess

import geopandas as gpd
import numpy as np
import pytest
import rasterio
from _scenes import Oracle, write_scene
from affine import Affine
from shapely.geometry import Polygon, box

from mlsbrn_geo.api import reconstruct
from mlsbrn_geo.errors import OutputError
from mlsbrn_geo.writers.cityjson import build_cityjson, check_solids, find_schema, validate_cityjson
from mlsbrn_geo.writers.gpkg import read_run_record

FIELDS = [
    "id",
    "height_m",
    "height_pred_m",
    "height_geom_m",
    "score",
    "offset_dx_px",
    "offset_dy_px",
    "offset_dx_m",
    "offset_dy_m",
    "area_m2",
    "roof_area_m2",
    "reg_status",
]


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    d = tmp_path_factory.mktemp("exp")
    truth = write_scene(d / "scene.tif", n=6, seed=4)
    return reconstruct(truth.path, Oracle(truth))


def test_gpkg_layers_crs_fields(result, tmp_path):
    out = tmp_path / "b.gpkg"
    result.to_gpkg(out)
    b = gpd.read_file(out, layer="buildings")
    r = gpd.read_file(out, layer="roofs")
    assert b.crs.to_epsg() == 32650 and r.crs.to_epsg() == 32650
    assert len(b) == len(result.buildings) == len(r) == 6
    for f in FIELDS:
        assert f in b.columns, f
    assert b["id"].tolist() == list(range(1, 7))
    run = read_run_record(out)
    assert run["model_name"] == "oracle" and run["angle_source"] == "metadata"
    assert run["view_used"]["off_nadir_deg"] == pytest.approx(20.0)
    assert not list(tmp_path.glob(".b.gpkg*"))


@pytest.mark.skipif(shutil.which("ogrinfo") is None, reason="ogrinfo not installed")
def test_ogrinfo_opens_gpkg(result, tmp_path):
    out = tmp_path / "b.gpkg"
    result.to_gpkg(out)
    listing = subprocess.run(
        ["ogrinfo", "-ro", "-q", str(out)], capture_output=True, text=True, check=True
    ).stdout
    assert "buildings (Polygon)" in listing and "roofs (Polygon)" in listing and "mlsbrn_run" in listing
    info = subprocess.run(
        ["ogrinfo", "-ro", "-so", str(out), "buildings"], capture_output=True, text=True, check=True
    ).stdout
    assert "Feature Count: 6" in info and 'ID["EPSG",32650]' in info
    for f in ("height_m: Real", "score: Real", "reg_status: String", "offset_dx_m: Real"):
        assert f in info


def test_empty_result_writes_typed_layers(tmp_path):
    truth = write_scene(tmp_path / "empty.tif", n=0)
    res = reconstruct(truth.path, Oracle(truth))
    assert len(res.buildings) == 0
    res.to_gpkg(tmp_path / "e.gpkg")
    assert len(gpd.read_file(tmp_path / "e.gpkg", layer="buildings")) == 0
    rep = res.to_cityjson(tmp_path / "e.city.json")
    assert rep["solids"] is True


def test_cityjson_three_checks(result, tmp_path):
    out = tmp_path / "b.city.json"
    rep = result.to_cityjson(out)
    doc = json.loads(out.read_text())
    assert rep["solids"] is True and rep["cityjson_lib"] in (True, None)
    assert rep["schema"] is True or (rep["schema"] is None and find_schema() is None)
    assert doc["version"] == "2.0" and doc["transform"]["scale"] == [0.001, 0.001, 0.001]
    assert doc["metadata"]["referenceSystem"] == "https://www.opengis.net/def/crs/EPSG/0/32650"
    assert len(doc["CityObjects"]) == 6
    for obj in doc["CityObjects"].values():
        g = obj["geometry"][0]
        assert g["type"] == "Solid" and g["lod"] == "1.2"
        vals = g["semantics"]["values"][0]
        assert vals[:2] == [0, 1] and set(vals[2:]) == {2}
        assert obj["attributes"]["measuredHeight"] > 0
        # top minus bottom == measuredHeight
        z = [doc["vertices"][i][2] for s in g["boundaries"][0] for r in s for i in r]
        assert abs((max(z) - min(z)) * 0.001 - obj["attributes"]["measuredHeight"]) < 0.002


def test_solid_checks_catch_bad_solids():
    court = Polygon(box(0, 0, 20, 20).exterior, [box(5, 5, 10, 10).exterior])
    doc = build_cityjson([court, box(30, 0, 40, 8)], [10.0, 5.0])
    assert check_solids(doc) == []
    v = validate_cityjson(doc)
    assert v["solids"] is True
    # flip one wall: orientation error
    bad = json.loads(json.dumps(doc))
    shell = bad["CityObjects"]["building-1"]["geometry"][0]["boundaries"][0]
    shell[3][0] = shell[3][0][::-1]
    assert check_solids(bad)
    # drop the roof: not closed
    open_ = json.loads(json.dumps(doc))
    del open_["CityObjects"]["building-2"]["geometry"][0]["boundaries"][0][1]
    assert any("edges" in p for p in check_solids(open_))
    # everything reversed: closed but inward, negative volume
    inv = json.loads(json.dumps(doc))
    for s in inv["CityObjects"]["building-2"]["geometry"][0]["boundaries"][0]:
        for k, r in enumerate(s):
            s[k] = r[::-1]
    assert any("volume" in p for p in check_solids(inv))


@pytest.mark.skipif(find_schema() is None, reason="CityJSON schema not available")
def test_schema_check_catches_errors():
    doc = build_cityjson([box(0, 0, 10, 10)], [5.0])
    doc["CityObjects"]["building-1"]["type"] = "NotAType"
    assert validate_cityjson(doc)["schema"] is not True


def test_dem_base_elevation(result, tmp_path):
    dem = tmp_path / "dem.tif"
    with rasterio.open(
        dem,
        "w",
        driver="GTiff",
        width=10,
        height=10,
        count=1,
        dtype="float32",
        crs="EPSG:32650",
        transform=Affine(100, 0, 499500, 0, -100, 2500500),
    ) as ds:
        ds.write(np.full((1, 10, 10), 42.5, np.float32))
    out = tmp_path / "b.city.json"
    rep = result.to_cityjson(out, dem=dem)
    assert rep["solids"] is True
    doc = json.loads(out.read_text())
    zmin = min(v[2] for v in doc["vertices"]) * 0.001 + doc["transform"]["translate"][2]
    assert abs(zmin - 42.5) < 1e-6


def test_obj_export(result, tmp_path):
    out = tmp_path / "b.obj"
    result.to_obj(out)
    text = out.read_text()
    assert text.count("\no ") == 6 and "\nf " in text


def test_no_overwrite_without_consent(result, tmp_path):
    out = tmp_path / "b.gpkg"
    result.to_gpkg(out)
    before = out.stat().st_mtime_ns
    with pytest.raises(OutputError, match="overwrite"):
        result.to_gpkg(out)
    assert out.stat().st_mtime_ns == before
    result.to_gpkg(out, overwrite=True)
    with pytest.raises(OutputError, match="overwrite"):
        result.to_cityjson(out)


def test_output_folder_missing_or_read_only(result, tmp_path, monkeypatch):
    with pytest.raises(OutputError, match="does not exist"):
        result.to_gpkg(tmp_path / "nope" / "b.gpkg")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        if os.access(ro, os.W_OK):  # root ignores permissions: simulate the read-only folder
            real = os.access
            monkeypatch.setattr(os, "access", lambda p, m: False if str(p) == str(ro) else real(p, m))
        with pytest.raises(OutputError, match="not writable"):
            result.to_gpkg(ro / "b.gpkg")
        with pytest.raises(OutputError, match="not writable"):
            result.to_cityjson(ro / "b.city.json")
    finally:
        ro.chmod(0o755)


def test_disk_full_leaves_nothing(result, tmp_path, monkeypatch):
    def full(self, *a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(gpd.GeoDataFrame, "to_file", full)
    with pytest.raises(OutputError, match="disk full"):
        result.to_gpkg(tmp_path / "b.gpkg")
    assert list(tmp_path.iterdir()) == []
    monkeypatch.undo()

    real_dump = json.dump

    def dump_then_fail(obj, fh, **kw):
        real_dump({"partial": True}, fh)
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(json, "dump", dump_then_fail)
    with pytest.raises(OutputError, match="disk full"):
        result.to_cityjson(tmp_path / "b.city.json")
    assert list(tmp_path.iterdir()) == []


def test_geographic_image_outputs(tmp_path):
    truth = write_scene(tmp_path / "geo.tif", crs="EPSG:4326", gsd_m=0.6, n=4, seed=8)
    res = reconstruct(truth.path, Oracle(truth))
    res.to_gpkg(tmp_path / "g.gpkg")
    b = gpd.read_file(tmp_path / "g.gpkg", layer="buildings")
    assert b.crs.to_epsg() == 4326 and len(b) == 4
    assert (b["area_m2"] > 100).all()  # metric areas, not square degrees
    rep = res.to_cityjson(tmp_path / "g.city.json")
    doc = json.loads((tmp_path / "g.city.json").read_text())
    assert rep["solids"] is True and rep["schema"] in (True, None)
    assert doc["metadata"]["referenceSystem"].endswith("/32650")  # CityJSON in the metric work CRS
