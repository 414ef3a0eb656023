"""The dependency check and the install command it prints (pure Python: runs with or without QGIS)."""

from __future__ import annotations

import importlib.util
import sys

from conftest import PLUGIN_ROOT

if str(PLUGIN_ROOT) not in sys.path:
    sys.path.insert(0, str(PLUGIN_ROOT))

from mlsbrn import deps  # noqa: E402  (imports nothing from QGIS)


def test_check_reports_absent_and_too_old_packages():
    reqs = (
        deps.Requirement("json", "json"),
        deps.Requirement("no_such_module_xyz", "no-such-dist", "python3-no-such"),
        deps.Requirement("pytest", "pytest", min_version=(999,)),
    )
    assert [str(m) for m in deps.check(reqs)] == ["no_such_module_xyz (not installed)"]
    missing = deps.check(reqs, import_modules=True)
    assert [m.requirement.module for m in missing] == ["no_such_module_xyz", "pytest"]
    assert "older than 999" in missing[1].reason


def test_check_reports_a_module_that_fails_to_import(tmp_path, monkeypatch):
    (tmp_path / "broken_mod_xyz.py").write_text("raise ImportError('numpy.dtype size changed')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    importlib.invalidate_caches()
    (missing,) = deps.check((deps.Requirement("broken_mod_xyz", "broken"),), import_modules=True)
    assert missing.reason == "import failed: numpy.dtype size changed"


def test_install_command_uses_apt_for_absent_os_packages_and_pip_for_the_rest():
    missing = [
        deps.Missing(deps.Requirement("mlsbrn_geo", "mlsbrn-geo"), "not installed"),
        deps.Missing(deps.Requirement("rasterio", "rasterio", "python3-rasterio"), "not installed"),
        deps.Missing(
            deps.Requirement("shapely", "shapely>=2.0", "python3-shapely", (2, 0)), "version 1.8.5 is older"
        ),
    ]
    command = deps.install_command(missing, use_apt=True)
    apt_part, pip_part = command.split(" && ")
    assert apt_part == "sudo apt-get install -y python3-rasterio"
    assert " -m pip install " in pip_part and pip_part.endswith('mlsbrn-geo "shapely>=2.0"')
    assert "rasterio" not in pip_part
    only_pip = deps.install_command(missing, use_apt=False)
    assert "apt-get" not in only_pip and "rasterio" in only_pip
    assert deps.install_command([]) == ""


def test_message_names_what_is_missing_and_the_command():
    missing = [deps.Missing(deps.Requirement("onnxruntime", "onnxruntime"), "not installed")]
    text = deps.message(missing)
    assert "onnxruntime (not installed)" in text
    assert deps.install_command(missing) in text
    assert deps.message([]) == ""
