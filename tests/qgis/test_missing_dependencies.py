"""Without the core (or onnxruntime) in QGIS's Python the plugin still loads and says what to install."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from conftest import PLUGIN_ROOT, ROOT

pytest.importorskip(
    "qgis.core", reason="QGIS's Python (python3-qgis) is not importable; run scripts/test_qgis.sh"
)

pytestmark = pytest.mark.qgis


def _load_without(*modules: str) -> dict:
    script = ROOT / "tests" / "qgis" / "load_plugin_without.py"
    proc = subprocess.run(
        [sys.executable, str(script), str(PLUGIN_ROOT), *modules],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=str(ROOT / "tests"),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_plugin_loads_without_the_core_and_names_it_with_the_install_command():
    report = _load_without("mlsbrn_geo")
    assert report["loaded"] and report["started"], report
    assert report["hidden_importable"] == []
    (bar,) = report["message_bar"]
    assert "mlsbrn_geo (not installed)" in bar
    assert "onnxruntime" not in bar  # only what is really missing
    assert "-m pip install" in bar and "mlsbrn-geo" in bar
    assert bar in report["log"]
    ok, why = report["can_execute"]
    assert ok is False and "mlsbrn_geo (not installed)" in why and "mlsbrn-geo" in why
    assert "mlsbrn_geo (not installed)" in report["run_error"]
    assert report["dialog"] == {"problem": bar, "run_enabled": False}


def test_plugin_names_each_missing_package():
    report = _load_without("mlsbrn_geo", "onnxruntime")
    (bar,) = report["message_bar"]
    assert "mlsbrn_geo (not installed)" in bar and "onnxruntime (not installed)" in bar
    command = bar.split("Install with: ", 1)[1]
    assert "mlsbrn-geo" in command and "onnxruntime" in command
