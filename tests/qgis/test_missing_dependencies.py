"""Without a package in QGIS's Python the plugin still loads and says, the same everywhere, what is missing
and the one command (whole, copyable) that installs it into the interpreter QGIS really runs."""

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


def _interpreter_of(command: str) -> str:
    return command.split(" -m pip ", 1)[0].split(" && ")[-1]


def test_plugin_loads_without_onnxruntime_and_names_it_the_interpreter_and_the_command():
    report = _load_without("onnxruntime")
    assert report["loaded"] and report["started"], report
    assert report["hidden_importable"] == []
    (bar,) = report["message_bar"]
    missing, command = report["state"]
    assert missing == ["onnxruntime (not installed)"]  # only what is really missing
    assert "onnxruntime (not installed)" in bar and "mlsbrn_geo" not in bar

    # the interpreter: the one of sys.exec_prefix, not the shim sys.executable pointed to
    python = _interpreter_of(command)
    assert python != report["shim"] and report["shim"] not in bar + command
    assert f"QGIS's Python ({python})" in bar
    ran = subprocess.run([python, "-c", "import sys; print(sys.exec_prefix)"], capture_output=True, text=True)
    assert ran.stdout.strip() == report["exec_prefix"]
    assert command.startswith(f"{python} -m pip install ") and command.endswith("onnxruntime")
    assert "mlsbrn-geo" not in command  # not on PyPI; the core ships inside the plugin

    # the command is whole, and the same, on the bar's copy button, in the dialog, in the log
    assert report["bar_buttons"] == ["Copy install command", "Details…"]
    assert report["clipboard"] == {"bar": command, "dialog": command}
    assert report["dialog"] == {"problem": bar, "command": command, "run_enabled": False}
    (log,) = report["log"]
    assert log == f"{bar}\n{command}"
    ok, why = report["can_execute"]
    assert ok is False and why == log
    assert report["run_error"].count(log) == 1  # the algorithms refuse to run, saying it once


def test_plugin_names_each_missing_package_and_installs_the_core_from_the_checkout():
    report = _load_without("mlsbrn_geo", "onnxruntime")
    assert report["loaded"] and report["started"], report
    (bar,) = report["message_bar"]
    missing, command = report["state"]
    assert missing == ["mlsbrn_geo (not installed)", "onnxruntime (not installed)"]
    assert "mlsbrn_geo (not installed)" in bar and "onnxruntime (not installed)" in bar
    core, rest = command.split(" && ")
    python = _interpreter_of(core)
    assert core == f"{python} -m pip install --no-deps {ROOT}"  # a venv: no --user
    assert rest.startswith(f"{python} -m pip install ") and rest.endswith("onnxruntime")
    assert report["dialog"] == {"problem": bar, "command": command, "run_enabled": False}
    assert report["clipboard"]["dialog"] == command
