"""``qgis_process.bin run mlsbrn:reconstruct`` from the command line, with the plugin installed from its zip
into a throw-away QGIS profile folder (QGIS_CUSTOM_CONFIG_PATH) and enabled in that profile's QGIS3.ini."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path
from typing import Optional

import pytest
from conftest import PLUGIN_ROOT, ROOT

pytest.importorskip(
    "qgis.core", reason="QGIS's Python (python3-qgis) is not importable; run scripts/test_qgis.sh"
)

pytestmark = [pytest.mark.qgis, pytest.mark.slow]  # each qgis_process.bin start takes ~10 s

QGIS_PROCESS = shutil.which("qgis_process.bin") or "/usr/bin/qgis_process.bin"


@pytest.fixture(scope="module")
def profile(tmp_path_factory):
    """A QGIS config folder with the plugin unpacked from the "Install from ZIP" archive and enabled."""
    if not os.path.exists(QGIS_PROCESS):
        if os.environ.get("MLSBRN_REQUIRE_QGIS") == "1":
            pytest.fail(f"{QGIS_PROCESS} is missing (Debian package qgis)")
        pytest.skip(f"{QGIS_PROCESS} is missing (Debian package qgis)")
    config = tmp_path_factory.mktemp("qgis-config")
    plugins = config / "profiles" / "default" / "python" / "plugins"
    plugins.mkdir(parents=True)
    archive = config / "mlsbrn.zip"
    subprocess.run([sys.executable, str(PLUGIN_ROOT / "build_zip.py"), "-o", str(archive)], check=True)
    with zipfile.ZipFile(archive) as zf:
        zf.extractall(plugins)
    ini = config / "profiles" / "default" / "QGIS" / "QGIS3.ini"
    ini.parent.mkdir(parents=True)
    ini.write_text("[PythonPlugins]\nmlsbrn=true\n")
    return config


def _env(config: Path, venv_packages: bool = True) -> dict:
    """qgis_process.bin embeds the system Python; the core comes from the plugin's zip. With
    ``venv_packages`` it also gets this venv's packages (onnxruntime, shapely 2), else only Debian's."""
    env = dict(os.environ, QGIS_CUSTOM_CONFIG_PATH=str(config), QT_QPA_PLATFORM="offscreen")
    env.pop("PYTHONPATH", None)
    if venv_packages:
        env["PYTHONPATH"] = sysconfig.get_paths()["purelib"]
    return env


def _qgis_process(
    config: Path, *args: str, timeout: int = 300, env: Optional[dict] = None
) -> subprocess.CompletedProcess:
    return subprocess.run(
        [QGIS_PROCESS, *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env or _env(config),
        cwd=str(ROOT),
    )


def test_qgis_process_lists_the_plugin_algorithms(profile):
    proc = _qgis_process(profile, "list")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "mlsbrn:reconstruct\tReconstruct 3D buildings" in proc.stdout
    assert "mlsbrn:evaluate" in proc.stdout


def test_qgis_process_runs_the_reconstruction(profile, scene, tmp_path):
    out = tmp_path / "cli.gpkg"
    proc = _qgis_process(
        profile, "--json", "run", "mlsbrn:reconstruct", "--",
        f"INPUT={scene.image}", f"MODEL={scene.model}", "REGULARISE=1", f"OUTPUT={out}",
    )  # fmt: skip
    assert proc.returncode == 0, (proc.stdout[-2000:], proc.stderr[-2000:])
    report = json.loads(proc.stdout[proc.stdout.index("{") :])
    assert report["results"]["OUTPUT"] == str(out)
    assert report["results"]["N_BUILDINGS"] == scene.n_buildings
    from qgis.core import QgsVectorLayer

    layer = QgsVectorLayer(f"{out}|layername=buildings", "b", "ogr")
    assert layer.isValid() and layer.featureCount() == scene.n_buildings
    assert layer.crs().authid() == scene.crs


def test_qgis_process_prepares_a_training_dataset(profile, scene, tmp_path):
    out = tmp_path / "dataset"
    proc = _qgis_process(
        profile, "--json", "run", "mlsbrn:prepare", "--",
        f"INPUT={scene.image}", f"FOOTPRINTS={scene.truth}", "HEIGHT_FIELD=height_m", "VAL_FRACTION=0",
        f"MODEL={scene.model}", f"OUTPUT={out}",
    )  # fmt: skip
    assert proc.returncode == 0, (proc.stdout[-2000:], proc.stderr[-2000:])
    report = json.loads(proc.stdout[proc.stdout.index("{") :])
    assert report["results"]["OUTPUT"] == str(out)
    assert f"wrote {out}: 1 tiles of 256 px" in proc.stdout, proc.stdout[-2000:]  # the summary line
    meta = json.loads((out / "dataset.json").read_text())
    assert meta["building_levels"]["H"] == scene.n_buildings  # heights, no view angles in this image


def test_qgis_process_progress_is_readable(profile, scene, tmp_path):
    from oracle import tile_repeated

    big = tile_repeated(scene.image, tmp_path / "big.tif", 2)
    proc = _qgis_process(
        profile,
        "run",
        "mlsbrn:reconstruct",
        "--",
        f"INPUT={big}",
        f"MODEL={scene.model}",
        f"OUTPUT={tmp_path / 'o.gpkg'}",
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = proc.stdout.splitlines()
    counted = [line for line in lines if "buildings so far" in line]
    assert counted and all(
        re.fullmatch(r"tile \d+ of \d+: \d+ buildings so far", line) for line in counted
    ), lines
    assert not [
        line for line in lines if re.search(r"\d\.\.\.?\d*\s*\d+ buildings", line)
    ]  # "0...1013 buildings"


def test_qgis_process_prints_an_error_once_and_fails(profile, scene, tmp_path):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not an onnx file")
    out = tmp_path / "o.gpkg"
    proc = _qgis_process(
        profile, "run", "mlsbrn:reconstruct", "--", f"INPUT={scene.image}", f"MODEL={bad}", f"OUTPUT={out}"
    )
    assert proc.returncode != 0 and not out.exists()
    both = proc.stdout + proc.stderr
    assert both.count("is not a valid ONNX file") == 1, both[-3000:]
    assert f"ERROR:\tmodel {bad} is not a valid ONNX file" in proc.stderr


def test_qgis_process_without_onnxruntime_names_the_system_interpreter_once(profile, scene, tmp_path):
    """Debian's Python alone (no venv packages): the message names /usr/bin/python3 (sys.exec_prefix), not the
    python3 that PATH finds first (a pyenv-like shim), lists what Debian 12 lacks, and is printed once."""
    system = subprocess.run(
        ["/usr/bin/python3", "-c", "import onnxruntime"], capture_output=True, env=_env(profile, False)
    )
    if system.returncode == 0:
        pytest.skip("Debian's Python has onnxruntime here: nothing is missing")
    shim = tmp_path / "shims"
    shim.mkdir()
    (shim / "python3").write_text("#!/bin/sh\nexit 1\n")
    (shim / "python3").chmod(0o755)
    env = _env(profile, venv_packages=False)
    env["PATH"] = f"{shim}{os.pathsep}{env.get('PATH', '')}"
    out = tmp_path / "o.gpkg"
    proc = _qgis_process(
        profile, "run", "mlsbrn:reconstruct", "--", f"INPUT={scene.image}", f"OUTPUT={out}", env=env
    )
    assert proc.returncode != 0 and not out.exists()
    both = proc.stdout + proc.stderr
    assert both.count("MLS-BRN 3D Buildings cannot run") == 1, both[-3000:]
    assert "missing from QGIS's Python (/usr/bin/python3): onnxruntime (not installed)" in both
    assert str(shim) not in both
    command = proc.stderr.split("then restart QGIS:\n", 1)[1].splitlines()[0]
    assert "/usr/bin/python3 -m pip install --user --break-system-packages" in command
    assert "onnxruntime" in command and "mlsbrn" not in command  # the core came with the zip


def test_qgis_process_reports_a_bad_input_and_fails(profile, tmp_path):
    out = tmp_path / "x.gpkg"
    proc = _qgis_process(
        profile, "run", "mlsbrn:reconstruct", "--", f"INPUT={tmp_path / 'missing.tif'}", f"OUTPUT={out}"
    )
    assert proc.returncode != 0
    assert not out.exists()
