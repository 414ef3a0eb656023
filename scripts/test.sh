#!/usr/bin/env bash
# Set up the development environment (.venv) and run the whole test suite, QGIS plugin tests included.
#   bash scripts/test.sh            # everything
#   bash scripts/test.sh -k synth   # extra arguments go to pytest (core + training suites)
# On a machine without QGIS the plugin tests are skipped with a reason; in CI (CI=true) QGIS is required.
# What it needs from Debian/Ubuntu it installs with apt-get as root (or says the one command to run).
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/need_debs.sh
# python3-venv: Debian's python3 makes no venv without it (and pulls python3 into a fresh Debian);
# gdal-bin: ogrinfo, which the GeoPackage tests open the outputs with. QGIS: scripts/test_qgis.sh.
need_debs scripts/test.sh python3-venv gdal-bin

PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
# torch/torchvision: on this project's x86_64 machines pip takes torch 2.14.1 + torchvision 0.29.1 from local disk.
.venv/bin/python -m pip install -q -e ".[dev]"

echo "== lint (ruff)"
.venv/bin/ruff check .

echo "== core + training tests"
set +e
.venv/bin/python -m pytest tests --ignore=tests/qgis "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then
  echo "error: pytest collected no tests" >&2
  exit 1
elif [ "$rc" -ne 0 ]; then
  exit "$rc"
fi

if [ -f scripts/test_qgis.sh ]; then
  echo "== QGIS plugin tests (real QGIS, headless)"
  bash scripts/test_qgis.sh
fi
