"""``qgis_process.bin run mlsbrn:reconstruct`` from the command line, with the plugin installed from its zip
into a throw-away QGIS profile folder (QGIS_CUSTOM_CONFIG_PATH) and enabled in that profile's QGIS3.ini."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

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


def _env(config: Path) -> dict:
    """qgis_process.bin embeds the system Python: give it this venv's packages and the core."""
    import mlsbrn_geo

    paths = [str(Path(mlsbrn_geo.__file__).resolve().parents[1]), sysconfig.get_paths()["purelib"]]
    env = dict(os.environ, QGIS_CUSTOM_CONFIG_PATH=str(config), QT_QPA_PLATFORM="offscreen")
    env["PYTHONPATH"] = os.pathsep.join(paths + [p for p in [os.environ.get("PYTHONPATH")] if p])
    return env


def _qgis_process(config: Path, *args: str, timeout: int = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [QGIS_PROCESS, *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=_env(config),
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


def test_qgis_process_reports_a_bad_input_and_fails(profile, tmp_path):
    out = tmp_path / "x.gpkg"
    proc = _qgis_process(
        profile, "run", "mlsbrn:reconstruct", "--", f"INPUT={tmp_path / 'missing.tif'}", f"OUTPUT={out}"
    )
    assert proc.returncode != 0
    assert not out.exists()
