"""mlsbrn_geo.deps: what QGIS's Python lacks, the interpreter it really runs, the command that installs it."""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
from pathlib import Path

import pytest

from mlsbrn_geo import deps


def _fake_prefix(tmp_path: Path, names, link_generic: bool = True) -> Path:
    """A fake ``sys.exec_prefix`` with ``bin/<names>`` (python3 a link to the versioned one if asked)."""
    bin_dir = tmp_path / "prefix" / "bin"
    bin_dir.mkdir(parents=True)
    for name in names:
        if name == "python3" and link_generic and (bin_dir / "python3.11").exists():
            (bin_dir / name).symlink_to("python3.11")
        else:
            (bin_dir / name).write_text("#!/bin/sh\n")
    return bin_dir.parent


def test_python_executable_comes_from_exec_prefix_not_a_shim(tmp_path, monkeypatch):
    prefix = _fake_prefix(tmp_path, ["python3.11", "python3"])
    monkeypatch.setattr(sys, "executable", str(tmp_path / ".pyenv" / "shims" / "python3"))
    exe = deps.python_executable(str(prefix), (3, 11), windows=False)
    assert exe == str(prefix / "bin" / "python3")  # the same file as python3.11: the short name
    other = _fake_prefix(tmp_path / "b", ["python3.11", "python3"], link_generic=False)
    assert deps.python_executable(str(other), (3, 11), windows=False) == str(other / "bin" / "python3.11")
    only = _fake_prefix(tmp_path / "c", ["python3"])
    assert deps.python_executable(str(only), (3, 11), windows=False) == str(only / "bin" / "python3")


def test_python_executable_on_windows_and_without_any_candidate(tmp_path, monkeypatch):
    (tmp_path / "python.exe").write_text("")
    assert deps.python_executable(str(tmp_path), (3, 9), windows=True) == str(tmp_path / "python.exe")
    monkeypatch.setattr(sys, "executable", "/opt/qgis/bin/python3")
    assert deps.python_executable(str(tmp_path / "nothing"), (3, 9), windows=False) == "/opt/qgis/bin/python3"


def test_python_executable_names_the_running_interpreter():
    exe = deps.python_executable()
    out = subprocess.run([exe, "-c", "import sys; print(sys.exec_prefix)"], capture_output=True, text=True)
    assert out.stdout.strip() == sys.exec_prefix


def test_check_reports_absent_too_old_and_broken_packages(tmp_path, monkeypatch):
    (tmp_path / "broken_mod_xyz.py").write_text("raise ImportError('numpy.dtype size changed')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    importlib.invalidate_caches()
    reqs = (
        deps.Requirement("json", "json"),
        deps.Requirement("no_such_module_xyz", "no-such-dist", "python3-no-such"),
        deps.Requirement("pytest", "pytest", min_version=(999,)),
        deps.Requirement("broken_mod_xyz", "broken"),
    )
    assert [str(m) for m in deps.check(reqs, import_modules=False)] == ["no_such_module_xyz (not installed)"]
    missing = deps.check(reqs)
    assert [m.requirement.module for m in missing] == ["no_such_module_xyz", "pytest", "broken_mod_xyz"]
    assert "older than 999" in missing[1].reason
    assert missing[2].reason == "import failed: numpy.dtype size changed"


def test_version_tuple():
    assert deps.version_tuple("2.0.1rc1") == (2, 0, 1)
    assert deps.version_tuple("1.24.2") == (1, 24, 2)
    assert deps.version_tuple("dev") == ()


def test_install_command_uses_apt_for_absent_os_packages_and_pip_for_the_rest(monkeypatch):
    monkeypatch.setattr(deps, "numpy_major", lambda: 1)
    monkeypatch.setattr(deps, "in_virtualenv", lambda: False)
    monkeypatch.setattr(deps, "externally_managed", lambda: True)
    monkeypatch.setattr(deps, "has_pip", lambda: True)
    missing = [
        deps.Missing(deps.Requirement("onnxruntime", "onnxruntime"), "not installed"),
        deps.Missing(deps.Requirement("rasterio", "rasterio", "python3-rasterio"), "not installed"),
        deps.Missing(
            deps.Requirement("shapely", "shapely>=2.0,<2.1", "python3-shapely", (2, 0)), "version 1.8.5"
        ),
    ]
    command = deps.install_command(missing, use_apt=True, python="/usr/bin/python3")
    apt_part, pip_part = command.split(" && ")
    assert apt_part == "sudo apt-get install -y python3-rasterio"
    assert pip_part == (
        '/usr/bin/python3 -m pip install --user --break-system-packages "numpy<2" onnxruntime "shapely>=2.0,<2.1"'
    )
    monkeypatch.setattr(deps, "has_pip", lambda: False)  # Debian without python3-pip
    apt_part = deps.install_command(missing, use_apt=True, python="/usr/bin/python3").split(" && ")[0]
    assert apt_part == "sudo apt-get install -y python3-rasterio python3-pip"
    only_pip = deps.install_command(missing, use_apt=False, python="/usr/bin/python3")
    assert "apt-get" not in only_pip and " rasterio" in only_pip
    assert deps.install_command([]) == ""
    monkeypatch.setattr(deps, "in_virtualenv", lambda: True)
    monkeypatch.setattr(deps, "externally_managed", lambda: False)
    venv = deps.pip_command(["/src/mlsbrn-geo"], "/v/bin/python", no_deps=True)
    assert venv == "/v/bin/python -m pip install --no-deps /src/mlsbrn-geo"


def _wheel(folder: Path) -> Path:
    """A minimal pure-Python wheel of a package ``mlsbrn_probe_xyz`` (pip installs it without build tools)."""
    import zipfile

    path = folder / "mlsbrn_probe_xyz-0.1-py3-none-any.whl"
    info = "mlsbrn_probe_xyz-0.1.dist-info"
    files = {
        "mlsbrn_probe_xyz/__init__.py": "",
        f"{info}/METADATA": "Metadata-Version: 2.1\nName: mlsbrn-probe-xyz\nVersion: 0.1\n",
        f"{info}/WHEEL": "Wheel-Version: 1.0\nGenerator: test\nRoot-Is-Purelib: true\nTag: py3-none-any\n",
    }
    record = "".join(f"{name},,\n" for name in files) + f"{info}/RECORD,,\n"
    with zipfile.ZipFile(path, "w") as zf:
        for name, text in {**files, f"{info}/RECORD": record}.items():
            zf.writestr(name, text)
    return path


def test_the_printed_command_really_installs_into_that_python(tmp_path):
    """The pip command a venv's Python prints installs a local package into that venv (no network)."""
    wheel = _wheel(tmp_path)
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", str(venv)], check=True)
    py = venv / ("Scripts/python.exe" if os.name == "nt" else "bin/python")
    code = (
        "import sys; sys.path.insert(0, sys.argv[1]); from mlsbrn_geo import deps; "
        "print(deps.pip_command([sys.argv[2]], no_deps=True))"
    )
    command = subprocess.run(
        [str(py), "-c", code, str(Path(deps.__file__).parents[1]), str(wheel)],
        capture_output=True, text=True, check=True,
    ).stdout.strip()  # fmt: skip
    assert command.startswith(str(venv)) and "--user" not in command
    proc = subprocess.run(command + " -q --no-index", shell=True, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert subprocess.run([str(py), "-c", "import mlsbrn_probe_xyz"]).returncode == 0


def test_message_names_the_interpreter_what_is_missing_and_ends_with_the_command():
    missing = [deps.Missing(deps.Requirement("onnxruntime", "onnxruntime"), "not installed")]
    text = deps.message(missing, python="/usr/bin/python3")
    assert "QGIS's Python (/usr/bin/python3)" in text and "onnxruntime (not installed)" in text
    command = deps.command_of(text)
    assert command == deps.install_command(missing, python="/usr/bin/python3")
    assert command.startswith("/usr/bin/python3 -m pip install") or command.startswith("sudo apt-get")
    assert "mlsbrn-geo" not in text  # the core is not on PyPI: it ships inside the plugin
    assert deps.message([]) == "" and deps.command_of("") == ""


@pytest.mark.parametrize("hidden", ["onnxruntime"])
def test_check_in_a_python_without_a_package(hidden):
    """In a fresh interpreter with ``hidden`` made unimportable, check() lists exactly it."""
    code = (
        "import sys\n"
        "class H:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        f"        if name.split('.')[0] == {hidden!r}: raise ModuleNotFoundError(name)\n"
        "sys.meta_path.insert(0, H())\n"
        "from mlsbrn_geo import deps\n"
        "print([str(m) for m in deps.check()])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == f"['{hidden} (not installed)']"
