"""The hardening corpus (issue 21): every case of ``corpus/cases.json`` run through ``mlsbrn``.

For each case: the exit code; on failure exactly one line on stderr matching the case's pattern; never a
traceback; no partial or temporary file left; every file that was in the case's folder before
byte-identical unless the case replaces it and succeeded; the files the case expects, and no others.
The corpus is built by ``corpus/make_corpus.py`` (checked here to be up to date).
"""

from __future__ import annotations

import errno
import hashlib
import importlib.util
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path
from typing import Any, Callable, Dict, List

import numpy as np
import pytest
import rasterio
from affine import Affine

pytest.importorskip("onnx")
from _scenes import fixture_onnx, write_scene  # noqa: E402

from mlsbrn_geo import io_atomic  # noqa: E402
from mlsbrn_geo.cli import main  # noqa: E402
from mlsbrn_geo.contract import METADATA_KEY, SCHEMA_KEY, ModelMetadata  # noqa: E402

CORPUS = Path(__file__).resolve().parent / "corpus"
HOOKS = CORPUS / "hooks.py"
_spec = importlib.util.spec_from_file_location("make_corpus", CORPUS / "make_corpus.py")
make_corpus = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(make_corpus)
CASES: List[Dict[str, Any]] = json.loads((CORPUS / "cases.json").read_text())
REPO = Path(__file__).resolve().parents[2]


def test_corpus_is_generated_and_big_enough():
    assert CASES == make_corpus.cases(), "run python tests/core/corpus/make_corpus.py"
    groups = {g: sum(c["group"] == g for c in CASES) for g in range(1, 7)}
    assert len(CASES) >= 60 and all(n >= 5 for n in groups.values()), groups


# ----------------------------------------------------------------------------------------------------
# Shared inputs ({scene}, {model}, {res:NAME})
# ----------------------------------------------------------------------------------------------------


def _vrt(path: Path, src: Path, size: int, geotransform: str, srs: str = "EPSG:32650") -> Path:
    path.write_text(
        f"""<VRTDataset rasterXSize="{size}" rasterYSize="{size}">
  <SRS>{srs}</SRS>
  <GeoTransform>{geotransform}</GeoTransform>
"""
        + "".join(
            f"""  <VRTRasterBand dataType="Byte" band="{b}">
    <ColorInterp>{ci}</ColorInterp>
    <SimpleSource><SourceFilename relativeToVRT="0">{src}</SourceFilename><SourceBand>{b}</SourceBand>
      <SrcRect xOff="0" yOff="0" xSize="200" ySize="200"/><DstRect xOff="0" yOff="0" xSize="200" ySize="200"/>
    </SimpleSource>
  </VRTRasterBand>
"""
            for b, ci in ((1, "Red"), (2, "Green"), (3, "Blue"))
        )
        + "</VRTDataset>\n"
    )
    return path


def _meta_props(**changes: Any) -> Dict[str, str]:
    props = ModelMetadata(
        model_name="fixture", model_version="0.0", tile_size=128, gsd_m=0.5, mask_size=28, max_building_px=48
    ).to_props()
    raw = json.loads(props[METADATA_KEY])
    raw.update(changes)
    props[METADATA_KEY] = json.dumps(raw)
    return props


def _truth(path: Path, geoms, crs="EPSG:32650", heights=None, driver="GPKG") -> Path:
    import geopandas as gpd

    n = len(geoms)
    gdf = gpd.GeoDataFrame(
        {"id": np.arange(1, n + 1), "height_m": heights if heights is not None else np.full(n, 10.0)},
        geometry=geoms,
        crs=crs,
    )
    gdf.to_file(path, layer="buildings", driver=driver)
    return path


def _build_resources(d: Path) -> Dict[str, Path]:
    from shapely.geometry import LineString, Point, box

    r: Dict[str, Path] = {}
    truth = write_scene(d / "scene.tif", size=200, n=2)
    r["scene"] = truth.path
    r["model"] = fixture_onnx(d / "m.onnx")
    r["nocrs"] = write_scene(d / "nocrs.tif", size=64, n=0, crs=None).path
    r["zero_px"] = _vrt(d / "zero_px.vrt", truth.path, 200, "500000, 0, 0, 2500000, 0, -0.5")
    r["nan_origin"] = _vrt(d / "nan_origin.vrt", truth.path, 200, "nan, 0.5, 0, 2500000, 0, -0.5")
    r["utm_as_4326"] = _vrt(
        d / "utm_as_4326.vrt", truth.path, 200, "500000, 0.5, 0, 2500000, 0, -0.5", "EPSG:4326"
    )
    r["huge_vrt"] = _vrt(d / "huge.vrt", truth.path, 200_000, "500000, 0.5, 0, 2500000, 0, -0.5")
    gsd30 = d / "gsd30.tif"
    with rasterio.open(
        gsd30,
        "w",
        driver="GTiff",
        width=512,
        height=512,
        count=3,
        dtype="uint8",
        crs="EPSG:32650",
        transform=Affine(30, 0, 500000, 0, -30, 2500000),
    ) as ds:
        ds.write(np.full((3, 512, 512), 90, np.uint8))
    r["gsd30"] = gsd30
    cplx = d / "complex.tif"
    with rasterio.open(
        cplx,
        "w",
        driver="GTiff",
        width=64,
        height=64,
        count=1,
        dtype="complex64",
        crs="EPSG:32650",
        transform=truth.transform,
    ) as ds:
        ds.write(np.zeros((1, 64, 64), np.complex64))
    r["complex"] = cplx
    pal = d / "palette.tif"
    with rasterio.open(
        pal,
        "w",
        driver="GTiff",
        width=200,
        height=200,
        count=1,
        dtype="uint8",
        crs="EPSG:32650",
        transform=truth.transform,
        photometric="palette",
    ) as ds:
        ds.write((np.arange(200 * 200).reshape(1, 200, 200) % 3).astype(np.uint8))
        ds.write_colormap(1, {0: (20, 30, 40, 255), 1: (200, 190, 180, 255), 2: (90, 160, 60, 255)})
    r["palette"] = pal
    z = d / "scene.zip"
    with zipfile.ZipFile(z, "w") as zf:
        zf.write(truth.path, "scene.tif")
    r["scene_zip"] = z
    (d / "notes.tif").write_text("not an image")
    r["text_tif"] = d / "notes.tif"
    (d / "text.onnx").write_text("not a model")
    r["text_onnx"] = d / "text.onnx"
    bad_props = {
        "meta_null": {SCHEMA_KEY: "1", METADATA_KEY: "null"},
        "meta_number": {SCHEMA_KEY: "1", METADATA_KEY: "5"},
        "meta_not_json": {SCHEMA_KEY: "1", METADATA_KEY: "{tile_size: 512"},
        "meta_schema_text": {SCHEMA_KEY: "one", METADATA_KEY: "{}"},
        "meta_modules_list": _meta_props(modules=["roof_mask", "offset"]),
        "meta_norm_key": _meta_props(normalisation={"mean": [1, 2, 3], "std": [1, 1, 1], "scale": 2}),
        "meta_tile_huge": _meta_props(tile_size=100000),
        "meta_tile_string": _meta_props(tile_size="512"),
        "meta_gsd_nan": _meta_props(gsd_m=float("nan")),
        "meta_mask_zero": _meta_props(mask_size=0),
        "meta_threshold_text": _meta_props(score_threshold="high"),
        "meta_name_null": _meta_props(model_name=None),
        "meta_modules_str": _meta_props(modules={"roof_mask": "yes"}),
    }
    for name, props in bad_props.items():
        r[name] = fixture_onnx(d / f"{name}.onnx", props=props)
    m = 28
    bad_outputs = {
        "m_boxes3": {"boxes": np.array([[50, 50, 70]], np.float32)},
        "m_nan_offsets": {"offsets": np.array([[np.nan, 1.0]], np.float32)},
        "m_inf_scores": {"scores": np.array([np.inf], np.float32)},
        "m_masks2": {"roof_masks": np.ones((2, 1, m, m), np.float32)},
        "m_huge_offsets": {"offsets": np.array([[1e6, 0.0]], np.float32)},
        "m_huge_box": {"boxes": np.array([[40, 40, 1e9, 1e9]], np.float32)},
    }
    for name, outs in bad_outputs.items():
        r[name] = fixture_onnx(d / f"{name}.onnx", outputs=outs)
    r["m_no_heights"] = fixture_onnx(d / "m_no_heights.onnx", drop_output="heights")
    feet = [box(500010, 2499900, 500030, 2499920), box(500050, 2499950, 500070, 2499975)]
    r["truth"] = _truth(d / "truth.gpkg", feet)
    csv = d / "truth.csv"
    csv.write_text("id,height_m\n1,10\n2,12\n")
    r["truth_csv"] = csv
    table = d / "table.gpkg"
    import pandas as pd
    import pyogrio

    pyogrio.write_dataframe(pd.DataFrame({"id": [1, 2], "height_m": [1.0, 2.0]}), table, layer="buildings")
    r["truth_table"] = table
    r["truth_text_heights"] = _truth(d / "text_heights.gpkg", feet, heights=["tall", "short"])
    r["truth_utm_as_4326"] = _truth(d / "utm_as_4326.gpkg", feet, crs="EPSG:4326")
    r["truth_points"] = _truth(d / "points.gpkg", [Point(500020, 2499910), Point(500060, 2499960)])
    r["truth_lines"] = _truth(d / "lines.gpkg", [LineString([(500010, 2499900), (500030, 2499920)])] * 2)
    return r


@pytest.fixture(scope="module")
def resources(tmp_path_factory):
    d = tmp_path_factory.mktemp("corpus_inputs")
    res = _build_resources(d)
    before = _snapshot(d)
    yield res
    assert _snapshot(d) == before, "a case changed a shared input"


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _snapshot(d: Path) -> Dict[str, str]:
    out = {}
    for root, dirs, files in os.walk(d):
        for f in files:
            p = Path(root) / f
            if p.is_symlink() or not p.is_file():
                out[str(p.relative_to(d))] = "special"
            else:
                out[str(p.relative_to(d))] = _sha(p)
        for x in dirs:
            p = Path(root) / x
            out[str(p.relative_to(d)) + "/"] = "dir"
    return out


# ----------------------------------------------------------------------------------------------------
# Setup steps (files in the case's folder before the run)
# ----------------------------------------------------------------------------------------------------


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def _setup(step: str, out: Path, res: Dict[str, Path]) -> None:
    if step == "old_outputs":
        for name in ("b.gpkg", "b.city.json", "b.obj"):
            (out / name).write_bytes(f"the user's old {name}\n".encode())
    elif step in ("old_gpkg", "old_cityjson"):
        name = "b.gpkg" if step == "old_gpkg" else "b.city.json"
        (out / name).write_bytes(b"the user's old file\n")
    elif step == "old_demo":
        for name in ("buildings.gpkg", "buildings.city.json", "preview.png"):
            (out / name).write_bytes(f"old {name}\n".encode())
    elif step == "copy_scene":
        shutil.copy(res["scene"], out / "scene.tif")
    elif step == "copy_model":
        shutil.copy(res["model"], out / "m.onnx")
    elif step == "sidecar":
        (out / "scene.tif.view.json").write_text('{"off_nadir_deg": 20, "sensor_azimuth_deg": 210}')
    elif step == "symlink_to_scene":
        (out / "link.gpkg").symlink_to(out / "scene.tif")
    elif step == "hardlink_to_scene":
        os.link(out / "scene.tif", out / "hard.gpkg")
    elif step == "char_device":
        import stat

        try:
            os.mknod(out / "null.gpkg", stat.S_IFCHR | 0o666, os.makedev(1, 3))
        except (PermissionError, AttributeError):
            pytest.skip("creating a character device needs root")
    elif step == "fifo":
        os.mkfifo(out / "pipe.gpkg")
    elif step == "fifo_tif":
        os.mkfifo(out / "pipe.tif")
    elif step == "folder":
        (out / "dir.gpkg").mkdir()
    elif step == "sub":
        (out / "sub").mkdir()
    elif step == "dem":
        shutil.copy(res["scene"], out / "dem.tif")
    elif step == "stale_temp":
        name = f".b.gpkg.mlsbrn-{io_atomic._HOST}{_dead_pid()}-abcdef.part.gpkg"
        (out / name).write_bytes(b"left by a killed run")
        (out / "stale_name.txt").write_text(name)
    elif step == "user_dot_file":
        (out / ".notes.part.gpkg").write_bytes(b"the user's own hidden file")
    else:
        raise AssertionError(f"unknown setup step {step}")


# ----------------------------------------------------------------------------------------------------
# Faults injected in-process
# ----------------------------------------------------------------------------------------------------


def _raise_after_partial(exc: BaseException) -> Callable:
    def dump(obj, fh, **kw):
        fh.write('{"partial": ')
        fh.flush()
        raise exc

    return dump


def _fault(name: str, monkeypatch, out: Path) -> None:
    import geopandas as gpd

    import mlsbrn_geo.writers.cityjson as cj
    import mlsbrn_geo.writers.gpkg as gp
    import mlsbrn_geo.writers.obj as ob

    enospc = OSError(errno.ENOSPC, "No space left on device")
    if name == "cityjson_enospc":
        monkeypatch.setattr(cj.json, "dump", _raise_after_partial(enospc))
    elif name == "cityjson_interrupt":
        monkeypatch.setattr(cj.json, "dump", _raise_after_partial(KeyboardInterrupt()))
    elif name == "gpkg_enospc":
        monkeypatch.setattr(gpd.GeoDataFrame, "to_file", lambda *a, **k: (_ for _ in ()).throw(enospc))
    elif name == "gpkg_interrupt":

        def run_then_interrupt(path, run):
            raise KeyboardInterrupt

        monkeypatch.setattr(gp, "_write_run", run_then_interrupt)
    elif name == "obj_enospc":

        class Full:
            def __init__(self, path, *a, **k):
                self.fh = open(path, *a, **k)

            def write(self, text):
                self.fh.write(text[:10])
                raise OSError(errno.ENOSPC, "No space left on device")

            def __enter__(self):
                return self

            def __exit__(self, *exc):
                self.fh.close()

        monkeypatch.setattr(ob, "open", Full, raising=False)
    elif name == "second_rename_fails":
        real = os.replace
        calls = []

        def replace(src, dst):
            if ".part" in os.fspath(src):
                calls.append(src)
                if len(calls) == 2:
                    raise OSError(errno.EIO, "Input/output error")
            return real(src, dst)

        monkeypatch.setattr(io_atomic.os, "replace", replace)
    elif name == "target_appears":
        real_check = io_atomic.OutputTransaction._check_targets

        def check(self):
            (out / "b.city.json").write_bytes(b"someone else's file\n")
            return real_check(self)

        monkeypatch.setattr(io_atomic.OutputTransaction, "_check_targets", check)
    else:
        raise AssertionError(f"unknown fault {name}")


# ----------------------------------------------------------------------------------------------------
# Runners
# ----------------------------------------------------------------------------------------------------


def _argv(args: List[str], out: Path, res: Dict[str, Path]) -> List[str]:
    def sub(a: str) -> str:
        a = (
            a.replace("{out}", str(out))
            .replace("{scene}", str(res["scene"]))
            .replace("{model}", str(res["model"]))
        )
        return re.sub(r"\{res:(\w+)\}", lambda m: str(res[m.group(1)]), a)

    return [sub(a) for a in args]


def _env() -> Dict[str, str]:
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO))
    env.pop("MLSBRN_DEBUG", None)
    return env


def _spawn(hook: str, flags: Path, argv: List[str]) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, str(HOOKS), hook, str(flags), "--", *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=_env(),
    )


def _wait_for(path: Path, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    t0 = time.monotonic()
    while not path.exists():
        if proc.poll() is not None:
            raise AssertionError(f"the run ended before the hook: {proc.communicate()}")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            raise AssertionError("the hook was never reached")
        time.sleep(0.05)


def _run(c: Dict[str, Any], out: Path, res: Dict[str, Path], monkeypatch, capsys, flags: Path):
    """Returns (exit code, stdout, stderr) of the case's run (of the decisive run for two-step cases)."""
    argv = _argv(c["argv"], out, res)
    runner = c["runner"]
    if runner == "inprocess":
        if c["fault"]:
            _fault(c["fault"], monkeypatch, out)
        code = main(argv)
        monkeypatch.undo()
        cap = capsys.readouterr()
        return code, cap.out, cap.err
    if runner == "pipe":
        p = subprocess.Popen(
            [sys.executable, "-m", "mlsbrn_geo", *argv],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            env=_env(),
        )
        p.stdout.close()  # the reader is gone before the command writes (| head -0)
        err = p.stderr.read().decode()
        return p.wait(timeout=120), "", err
    kind, hook = runner.split(":")
    if kind in ("sigterm", "sigint", "sigkill"):
        p = _spawn(hook, flags, argv)
        _wait_for(flags / "ready", p)
        sig = {"sigterm": signal.SIGTERM, "sigint": signal.SIGINT, "sigkill": signal.SIGKILL}[kind]
        p.send_signal(sig)
        so, se = p.communicate(timeout=120)
        if kind != "sigkill":
            return p.returncode, so, se
        assert p.returncode == -signal.SIGKILL
        assert any(".mlsbrn-" in f.name for f in out.iterdir()), "the killed run left no temporary to clean"
        code = main(argv)  # the next run cleans what the killed one left
        cap = capsys.readouterr()
        return code, cap.out, cap.err
    if kind == "concurrent":
        argv2 = _argv(c["argv2"], out, res)
        procs = [_spawn(hook, flags, a) for a in (argv, argv2)]
        results = [p.communicate(timeout=180) for p in procs]
        codes = [p.returncode for p in procs]
        assert sorted(codes) == sorted(c["exits"]), (codes, results)
        for code, (_, se) in zip(codes, results):
            _check_stderr(c, code, se)
        if codes.count(0) == 2:  # both replaced the outputs in turn: which came last is unknown
            return 0, "", ""
        win = codes.index(0)
        return 0, results[win][0], results[1 - win][1]
    raise AssertionError(f"unknown runner {runner}")


def _check_stderr(c: Dict[str, Any], code: int, err: str) -> None:
    assert "Traceback" not in err and "internal error" not in err, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    if code != 0:
        assert len(lines) == 1, err
        assert re.search(c["stderr"], lines[0]), (c["stderr"], lines[0])


# ----------------------------------------------------------------------------------------------------
# Extra checks named by cases
# ----------------------------------------------------------------------------------------------------


def _extra(name: str, out: Path, res: Dict[str, Path], stdout: str) -> None:
    import geopandas as gpd

    from mlsbrn_geo.writers.gpkg import read_run_record

    if name == "consistent_set":
        n = len(gpd.read_file(out / "b.gpkg", layer="buildings"))
        doc = json.loads((out / "b.city.json").read_text())
        assert len(doc["CityObjects"]) == n, "the GeoPackage and the CityJSON come from different runs"
        assert not stdout or stdout.startswith(f"{n} buildings"), stdout
    elif name == "record_relative":
        r = read_run_record(out / "b.gpkg")
        assert r["image"] == os.path.relpath(res["scene"], out) and not os.path.isabs(r["model"]), r
    elif name == "record_absolute":
        r = read_run_record(out / "b.gpkg")
        assert r["image"] == str(res["scene"]) and os.path.isabs(r["model"]), r
    elif name == "record_names_vsi":
        assert read_run_record(out / "b.gpkg")["image"] == "scene.tif"
    elif name == "stale_removed":
        assert not (out / (out / "stale_name.txt").read_text()).exists()
    else:
        raise AssertionError(f"unknown check {name}")


@pytest.mark.parametrize("c", CASES, ids=[f"g{c['group']}-{c['id']}" for c in CASES])
def test_case(c, resources, tmp_path, monkeypatch, capsys):
    out = tmp_path / "case"
    out.mkdir()
    flags = tmp_path / "flags"
    flags.mkdir()
    for step in c["setup"]:
        _setup(step, out, resources)
    dev_null = os.stat("/dev/null") if Path("/dev/null").exists() else None
    before = _snapshot(out)
    code, stdout, err = _run(c, out, resources, monkeypatch, capsys, flags)
    assert code == c["exit"], (code, err)
    _check_stderr(c, code, err)
    if c["stdout"]:
        assert re.search(c["stdout"], stdout), stdout
    after = _snapshot(out)
    gone = {Path(g.replace("{out}/", "")).name for g in c["gone"]}
    if c["check"] == "stale_removed":
        gone.add((out / "stale_name.txt").read_text())
    for g in gone:
        assert g not in after, f"{g} should not exist"
    # no temporary, partial or stray file
    assert not [f for f in after if ".mlsbrn-" in f], after
    expected = {str(Path(_argv([e], out, resources)[0]).relative_to(out)) for e in c["expect"]}
    for e in expected:
        assert e in after, f"{e} missing"
    new = set(after) - set(before)
    if code != 0:  # a failed run adds nothing (but the file someone else wrote meanwhile)
        assert new <= ({"b.city.json"} if c["fault"] == "target_appears" else set()), new
    else:
        assert new <= expected, new - expected
    # pre-existing files: byte-identical unless the case replaces them and succeeded
    for f, h in before.items():
        if Path(f).name in gone:
            continue
        if c["replaces"] and code == 0 and f in expected:
            assert after.get(f) not in (None, h), f"{f} was not replaced"
            continue
        assert after.get(f) == h, f"{f} changed"
    if c["fault"] == "target_appears":
        assert (out / "b.city.json").read_bytes() == b"someone else's file\n"
    if dev_null is not None:
        st = os.stat("/dev/null")
        assert (st.st_rdev, st.st_mode) == (dev_null.st_rdev, dev_null.st_mode), "/dev/null was replaced"
    if c["check"]:
        _extra(c["check"], out, resources, stdout)
