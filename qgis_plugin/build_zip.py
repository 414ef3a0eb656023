"""Build the plugin archive that QGIS's "Plugins > Manage and Install Plugins > Install from ZIP" accepts.

    python3 qgis_plugin/build_zip.py [--output dist/mlsbrn-qgis-0.2.0.zip]

The archive holds one top-level folder ``mlsbrn/`` (the plugin's name in the profile's plugins folder)
with the sources, metadata, icon and licence, and the project's pure-Python core ``mlsbrn_geo`` (with
its embedded default model and sample) in ``mlsbrn/core/``: the zip is all a QGIS user needs of this
project; only compiled packages QGIS's Python lacks (onnxruntime, shapely 2) are installed separately,
with the command the plugin shows. Caches and editor files are left out. Only the standard library is
used, so any Python 3 builds it.
"""

from __future__ import annotations

import argparse
import configparser
import sys
import zipfile
from pathlib import Path
from typing import List, Optional

HERE = Path(__file__).resolve().parent
PLUGIN_DIR = HERE / "mlsbrn"
CORE_DIR = HERE.parent / "mlsbrn_geo"
#: the core's folder inside the plugin (``mlsbrn/deps.py`` puts it on ``sys.path``)
CORE_ARCDIR = "core"
REQUIRED_METADATA = (
    "name",
    "qgisMinimumVersion",
    "description",
    "about",
    "version",
    "author",
    "email",
    "repository",
)
SKIP_PARTS = {"__pycache__", ".pytest_cache", ".mypy_cache", ".ruff_cache"}
SKIP_SUFFIXES = {".pyc", ".pyo", ".orig", ".rej", ".swp", ".zip"}


def read_metadata(plugin_dir: Path = PLUGIN_DIR) -> configparser.ConfigParser:
    """Parse ``metadata.txt`` and check the keys QGIS's plugin manager requires."""
    parser = configparser.ConfigParser(interpolation=None)
    parser.optionxform = str  # keys are case-sensitive (qgisMinimumVersion)
    if not parser.read(plugin_dir / "metadata.txt", encoding="utf-8"):
        raise SystemExit(f"error: {plugin_dir / 'metadata.txt'} is missing")
    missing = [key for key in REQUIRED_METADATA if not parser.get("general", key, fallback="").strip()]
    if missing:
        raise SystemExit(f"error: metadata.txt lacks {', '.join(missing)} in [general]")
    return parser


def plugin_files(plugin_dir: Path = PLUGIN_DIR) -> List[Path]:
    """The files that go into the archive, sorted (reproducible archives)."""
    files = []
    for path in sorted(plugin_dir.rglob("*")):
        rel = path.relative_to(plugin_dir)
        if not path.is_file() or SKIP_PARTS.intersection(rel.parts) or path.suffix in SKIP_SUFFIXES:
            continue
        if any(part.startswith(".") for part in rel.parts):
            continue
        files.append(path)
    return files


def build_zip(
    output: Optional[Path] = None, plugin_dir: Path = PLUGIN_DIR, core_dir: Optional[Path] = CORE_DIR
) -> Path:
    """Write the archive (atomically: a temporary file renamed into place) and return its path.

    ``core_dir``: the ``mlsbrn_geo`` package to ship inside the plugin (None: the plugin alone).
    """
    metadata = read_metadata(plugin_dir)
    version = metadata.get("general", "version")
    if output is None:
        output = HERE.parent / "dist" / f"{plugin_dir.name}-qgis-{version}.zip"
    output = Path(output)
    entries = [
        (path, f"{plugin_dir.name}/{path.relative_to(plugin_dir).as_posix()}")
        for path in plugin_files(plugin_dir)
    ]
    if core_dir is not None:
        if not (core_dir / "__init__.py").is_file():
            raise SystemExit(f"error: {core_dir} is not the mlsbrn_geo package")
        prefix = f"{plugin_dir.name}/{CORE_ARCDIR}/{core_dir.name}"
        entries += [
            (path, f"{prefix}/{path.relative_to(core_dir).as_posix()}") for path in plugin_files(core_dir)
        ]
    output.parent.mkdir(parents=True, exist_ok=True)
    tmp = output.with_name(f".{output.name}.part")
    try:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as archive:
            for path, arcname in entries:
                info = zipfile.ZipInfo(arcname, date_time=(2024, 1, 1, 0, 0, 0))
                info.compress_type = zipfile.ZIP_DEFLATED
                info.external_attr = 0o644 << 16
                archive.writestr(info, path.read_bytes())
        tmp.replace(output)
    finally:
        if tmp.exists():
            tmp.unlink()
    return output


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--output", "-o", type=Path, help="archive path (default: dist/mlsbrn-qgis-VERSION.zip)"
    )
    parser.add_argument(
        "--without-core", action="store_true", help="the plugin alone (the core then comes from pip)"
    )
    args = parser.parse_args(argv)
    path = build_zip(args.output, core_dir=None if args.without_core else CORE_DIR)
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
