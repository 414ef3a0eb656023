"""The CLI forms later checks call: reconstruct, info, evaluate, demo; bad input -> one line, exit != 0."""

from __future__ import annotations

import json
import subprocess
import sys

import geopandas as gpd
import numpy as np
import pytest
import rasterio

pytest.importorskip("onnx")
from _scenes import fixture_onnx, write_scene  # noqa: E402

from mlsbrn_geo.cli import main  # noqa: E402


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    truth = write_scene(d / "scene.tif", size=300, n=3)
    model = fixture_onnx(d / "m.onnx")
    return d, truth, model


def run(argv, capsys):
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_reconstruct_writes_gpkg_cityjson_obj(files, tmp_path, capsys):
    d, truth, model = files
    out = tmp_path / "b.gpkg"
    code, stdout, err = run(
        [
            "reconstruct",
            truth.path,
            "-o",
            out,
            "--cityjson",
            tmp_path / "b.city.json",
            "--obj",
            tmp_path / "b.obj",
            "--model",
            model,
            "--quiet",
            "--threads",
            "1",
        ],
        capsys,
    )
    assert code == 0, err
    b = gpd.read_file(out, layer="buildings")
    # the fixture model finds one building in the middle of each tile whose core holds it (300 px, tile 128, overlap 48: 16 tiles)
    assert len(b) == 9 and b.crs.to_epsg() == 32650
    assert np.allclose(b["height_m"], 12.0)
    doc = json.loads((tmp_path / "b.city.json").read_text())
    assert len(doc["CityObjects"]) == 9
    assert "9 buildings" in stdout
    # no overwrite without --overwrite, one line, no traceback
    code, _, err = run(["reconstruct", truth.path, "-o", out, "--model", model, "--quiet"], capsys)
    assert code != 0 and "exists" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    code, _, err = run(
        [
            "reconstruct",
            truth.path,
            "-o",
            out,
            "--model",
            model,
            "--quiet",
            "--overwrite",
            "--regularise",
            "any_angle",
            "--angle-mode",
            "predicted",
        ],
        capsys,
    )
    assert code == 0, err


def test_progress_bar_on_stderr(files, tmp_path, capsys):
    d, truth, model = files
    code, _, err = run(["reconstruct", truth.path, "-o", tmp_path / "p.gpkg", "--model", model], capsys)
    assert code == 0 and "tiles" in err and "16/16" in err


def test_info_model_and_image(files, capsys):
    d, truth, model = files
    code, out, _ = run(["info", model, "--json"], capsys)
    assert code == 0 and json.loads(out)["model_name"] == "fixture"
    code, out, _ = run(["info", truth.path, "--model", model, "--json"], capsys)
    info = json.loads(out)
    assert code == 0 and info["width"] == 300 and info["plan"]["tiles"] == 16
    assert info["plan"]["angles"].startswith("metadata")
    code, out, _ = run(["info", truth.path, "--model", model], capsys)
    assert code == 0 and "tiles: 16" in out


def test_evaluate(files, tmp_path, capsys):
    d, truth, model = files
    t = gpd.GeoDataFrame({"height_m": truth.heights}, geometry=list(truth.footprints_map()), crs=truth.crs)
    t.to_file(tmp_path / "truth.gpkg", layer="buildings", driver="GPKG")
    # a perfect prediction in another CRS, single unnamed layer
    p = t.copy()
    p["score"] = 0.9
    p.to_crs("EPSG:4326").to_file(tmp_path / "pred.gpkg", layer="mine", driver="GPKG")
    code, out, err = run(["evaluate", tmp_path / "pred.gpkg", tmp_path / "truth.gpkg", "--json"], capsys)
    assert code == 0, err
    m = json.loads(out)
    assert m["strict"]["f1"] == pytest.approx(1.0) and m["height_mae_m"] == pytest.approx(0.0, abs=1e-9)
    code, out, _ = run(["evaluate", tmp_path / "pred.gpkg", tmp_path / "truth.gpkg"], capsys)
    assert code == 0 and "F1 1.000" in out and "offset   : not measured" in out
    # with offset fields on both sides the text names the offset error too (here 0 px)
    for frame, path, layer in (
        (t, "truth_o.gpkg", "buildings"),
        (p.to_crs("EPSG:4326"), "pred_o.gpkg", "mine"),
    ):
        frame = frame.copy()
        frame["offset_dx_px"], frame["offset_dy_px"] = 3.0, -4.0
        frame.to_file(tmp_path / path, layer=layer, driver="GPKG")
    code, out, _ = run(["evaluate", tmp_path / "pred_o.gpkg", tmp_path / "truth_o.gpkg"], capsys)
    assert code == 0 and "offset   : EPE 0.000 px" in out
    code, _, err = run(["evaluate", tmp_path / "nope.gpkg", tmp_path / "truth.gpkg"], capsys)
    assert code != 0 and "no such file" in err


@pytest.mark.slow  # runs the embedded default model on the sample scene once one is embedded
def test_demo_runs_or_says_no_default_model(tmp_path, capsys):
    from mlsbrn_geo.api import DEFAULT_MODEL

    code, out, err = run(["demo", "-o", tmp_path / "demo", "--quiet"], capsys)
    if not DEFAULT_MODEL.is_file():
        assert code != 0 and "no default model" in err and "--model" in err
        assert not (tmp_path / "demo").exists()
    else:
        assert code == 0, err
        for f in ("buildings.gpkg", "buildings.city.json", "preview.png"):
            assert (tmp_path / "demo" / f).is_file()
        from mlsbrn_geo.model import OnnxModel

        assert f"(tta {OnnxModel(DEFAULT_MODEL).metadata.tta})" in out  # the model's default


def test_demo_with_explicit_model(files, tmp_path, capsys):
    d, truth, model = files
    code, out, err = run(["demo", "-o", tmp_path / "demo", "--model", model, "--quiet"], capsys)
    assert code == 0, err
    assert "vs truth: F1" in out and "(tta 1)" in out  # the fixture model names no tta
    code, out, err = run(["demo", "-o", tmp_path / "d2", "--model", model, "--tta", "2", "--quiet"], capsys)
    assert code == 0, err
    assert "(tta 2)" in out
    png = tmp_path / "demo" / "preview.png"
    with rasterio.open(png) as ds:
        assert ds.width == 768


# ---- bad input: one clear line, non-zero exit, no traceback, no output -----------------------------


def _bad_inputs(d, truth, model, tmp):
    text = tmp / "notes.tif"
    text.write_text("not an image")
    raw = truth.path.read_bytes()
    cut = tmp / "cut.tif"
    cut.write_bytes(raw[: len(raw) // 3])
    nocrs = write_scene(tmp / "nocrs.tif", size=64, n=0, crs=None).path
    five = tmp / "five.tif"
    with rasterio.open(
        five,
        "w",
        driver="GTiff",
        width=32,
        height=32,
        count=5,
        dtype="uint8",
        crs="EPSG:32650",
        transform=truth.transform,
    ) as ds:
        ds.write(np.zeros((5, 32, 32), np.uint8))
    corrupt = tmp / "corrupt.onnx"
    corrupt.write_bytes(b"garbage" * 50)
    foreign = fixture_onnx(tmp / "foreign.onnx", props={"producer": "x"})
    return {
        "not_a_raster": ([text, "--model", model], "not a raster"),
        "truncated": ([cut, "--model", model], "truncated or corrupt|not a raster"),
        "no_crs": ([nocrs, "--model", model], "no CRS"),
        "bands": ([five, "--model", model], "bands"),
        "corrupt_onnx": ([truth.path, "--model", corrupt], "not a valid ONNX"),
        "foreign_onnx": ([truth.path, "--model", foreign], "not an mlsbrn model"),
    }


@pytest.mark.parametrize(
    "case", ["not_a_raster", "truncated", "no_crs", "bands", "corrupt_onnx", "foreign_onnx"]
)
def test_bad_inputs(files, tmp_path, capsys, case):
    import re

    d, truth, model = files
    argv, pattern = _bad_inputs(d, truth, model, tmp_path)[case]
    out = tmp_path / "out" / "b.gpkg"
    out.parent.mkdir()
    # without --quiet: no progress bar is drawn before the error, the error line stands alone
    code, _, err = run(["reconstruct", argv[0], "-o", out, *argv[1:]], capsys)
    assert code != 0
    assert re.search(pattern, err), err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert list(out.parent.iterdir()) == []


def test_output_folder_missing_read_only_and_disk_full(files, tmp_path, capsys, monkeypatch):
    import errno
    import os

    d, truth, model = files
    code, _, err = run(
        ["reconstruct", truth.path, "-o", tmp_path / "missing" / "b.gpkg", "--model", model], capsys
    )
    assert code != 0 and "does not exist" in err
    ro = tmp_path / "ro"
    ro.mkdir()
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, m: False if str(p) == str(ro) else real(p, m))
    code, _, err = run(["reconstruct", truth.path, "-o", ro / "b.gpkg", "--model", model], capsys)
    assert code != 0 and "not writable" in err
    monkeypatch.undo()

    def full(self, *a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    out = tmp_path / "full"
    out.mkdir()
    monkeypatch.setattr(gpd.GeoDataFrame, "to_file", full)
    code, _, err = run(
        [
            "reconstruct",
            truth.path,
            "-o",
            out / "b.gpkg",
            "--cityjson",
            out / "b.city.json",
            "--model",
            model,
            "--quiet",
        ],
        capsys,
    )
    assert code != 0 and "disk full" in err and "Traceback" not in err
    assert list(out.iterdir()) == []


def test_console_script_exit_code(files, tmp_path):
    d, truth, model = files
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "mlsbrn_geo",
            "reconstruct",
            str(tmp_path / "none.tif"),
            "-o",
            str(tmp_path / "o.gpkg"),
            "--model",
            str(model),
        ],
        capture_output=True,
        text=True,
    )
    assert r.returncode != 0 and "no such file" in r.stderr and "Traceback" not in r.stderr
