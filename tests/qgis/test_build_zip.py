"""The "Install from ZIP" archive (pure Python: runs with or without QGIS)."""

from __future__ import annotations

import configparser
import subprocess
import sys
import zipfile

from conftest import PLUGIN_ROOT


def test_build_zip_makes_one_plugin_folder_with_metadata_icon_and_licence(tmp_path):
    (PLUGIN_ROOT / "mlsbrn" / "__pycache__").mkdir(exist_ok=True)
    out = tmp_path / "plugin.zip"
    proc = subprocess.run(
        [sys.executable, str(PLUGIN_ROOT / "build_zip.py"), "--output", str(out)],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == str(out)
    with zipfile.ZipFile(out) as archive:
        names = archive.namelist()
        meta_text = archive.read("mlsbrn/metadata.txt").decode("utf-8")
    assert {n.split("/")[0] for n in names} == {"mlsbrn"}
    for required in (
        "mlsbrn/__init__.py",
        "mlsbrn/plugin.py",
        "mlsbrn/provider.py",
        "mlsbrn/icon.svg",
        "mlsbrn/LICENSE",
    ):
        assert required in names
    assert not any("__pycache__" in n or n.endswith(".pyc") for n in names)
    meta = configparser.ConfigParser(interpolation=None)
    meta.optionxform = str
    meta.read_string(meta_text)
    general = meta["general"]
    assert general["hasProcessingProvider"] == "yes"
    assert general["qgisMinimumVersion"] == "3.22"
    for key in ("name", "description", "about", "version", "author", "email", "repository", "icon"):
        assert general[key].strip(), key
    assert f"mlsbrn/{general['icon']}" in names
    assert not list(tmp_path.glob(".*part"))  # no temporary left behind

    # the pure-Python core ships inside the plugin: every module, its default model and sample
    core = PLUGIN_ROOT.parent / "mlsbrn_geo"
    wanted = {
        f"mlsbrn/core/mlsbrn_geo/{p.relative_to(core).as_posix()}"
        for p in core.rglob("*")
        if p.is_file() and "__pycache__" not in p.parts and p.suffix != ".pyc"
    }
    assert wanted <= set(names), sorted(wanted - set(names))[:5]
    assert "mlsbrn/core/mlsbrn_geo/deps.py" in names and "mlsbrn/core/mlsbrn_geo/api.py" in names


def test_the_core_inside_the_zip_is_the_one_the_plugin_uses(tmp_path):
    """Unpacked as QGIS unpacks it, the plugin imports mlsbrn_geo from its own folder (no checkout needed)."""
    out = tmp_path / "plugin.zip"
    subprocess.run([sys.executable, str(PLUGIN_ROOT / "build_zip.py"), "-o", str(out)], check=True)
    plugins = tmp_path / "plugins"
    with zipfile.ZipFile(out) as archive:
        archive.extractall(plugins)
    code = (
        "import sys; sys.path.insert(0, sys.argv[1]); from mlsbrn import deps; deps.use_bundled_core(); "
        "import mlsbrn_geo, mlsbrn_geo.frontend; print(mlsbrn_geo.__file__)"
    )
    proc = subprocess.run(
        [sys.executable, "-I", "-c", code, str(plugins)], capture_output=True, text=True, cwd=str(tmp_path)
    )  # -I: no checkout, no PYTHONPATH, no user site on the path
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip() == str(plugins / "mlsbrn" / "core" / "mlsbrn_geo" / "__init__.py")
    plugin_only = tmp_path / "plugin-only.zip"
    subprocess.run(
        [sys.executable, str(PLUGIN_ROOT / "build_zip.py"), "-o", str(plugin_only), "--without-core"],
        check=True,
    )
    with zipfile.ZipFile(plugin_only) as archive:
        assert not [n for n in archive.namelist() if "/core/" in n]


def test_build_zip_refuses_incomplete_metadata(tmp_path):
    plugin = tmp_path / "mlsbrn"
    plugin.mkdir()
    (plugin / "metadata.txt").write_text("[general]\nname=x\nversion=1\n")
    sys.path.insert(0, str(PLUGIN_ROOT))
    try:
        import build_zip
    finally:
        sys.path.remove(str(PLUGIN_ROOT))
    try:
        build_zip.build_zip(tmp_path / "x.zip", plugin_dir=plugin)
    except SystemExit as exc:
        assert "qgisMinimumVersion" in str(exc) and "repository" in str(exc)
    else:
        raise AssertionError("incomplete metadata was accepted")
    assert not (tmp_path / "x.zip").exists()
