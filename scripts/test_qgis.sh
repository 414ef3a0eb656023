#!/usr/bin/env bash
# Run the QGIS plugin tests (tests/qgis) in a real, headless QGIS.
#
#   scripts/test_qgis.sh [pytest args...]
#
# Needs Debian/Ubuntu's QGIS (qgis, python3-qgis) and its Python (/usr/bin/python3). When QGIS is
# missing it is installed with apt-get if CI=true or when running as root with apt-get available.
# Without QGIS: in CI (CI=true) the run FAILS; elsewhere the tests are reported as skipped.
# The tests run in a virtualenv made from QGIS's Python with --system-site-packages (so qgis,
# Debian's GDAL/rasterio/geopandas/opencv import together with pip's onnxruntime), numpy<2 pinned.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
VENV=${MLSBRN_QGIS_VENV:-$ROOT/.venv-qgis}
SYS_PY=${MLSBRN_QGIS_PYTHON:-/usr/bin/python3}
APT_PACKAGES="qgis python3-qgis python3-rasterio python3-geopandas python3-opencv python3-venv"
# pip packages for the venv; numpy<2 keeps pip from breaking Debian's numpy-1 builds of GDAL/rasterio/opencv;
# Debian 12 ships shapely 1.8, the core needs shapely 2.0.
# onnx (< 1.18: numpy 1 wheels) builds the tests' oracle model.
PIP_PACKAGES=("numpy<2" "shapely>=2.0,<2.1" "onnxruntime" "onnx<1.18" "tqdm" "pytest>=7")
export QT_QPA_PLATFORM=offscreen

have_qgis() {
    [ -x "$SYS_PY" ] && "$SYS_PY" -c "import qgis.core, ensurepip" >/dev/null 2>&1
}

if ! have_qgis; then
    SUDO=""
    [ "$(id -u)" != 0 ] && command -v sudo >/dev/null 2>&1 && SUDO="sudo -n"
    if command -v apt-get >/dev/null 2>&1 && { [ "${CI:-}" = true ] || [ "$(id -u)" = 0 ]; }; then
        echo "test_qgis: installing QGIS with apt-get (about 1.5 GB)..." >&2
        $SUDO apt-get update -q
        DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q $APT_PACKAGES
    fi
fi

if ! have_qgis; then
    reason="QGIS's Python ($SYS_PY with python3-qgis) is not available; install it with: sudo apt-get install $APT_PACKAGES"
    if [ "${CI:-}" = true ]; then
        echo "test_qgis: FAIL: $reason" >&2
        exit 1
    fi
    echo "test_qgis: SKIP: $reason" >&2
    if [ -x "$ROOT/.venv/bin/pytest" ]; then  # shows the tests as skipped, with the reason
        exec "$ROOT/.venv/bin/pytest" -q "$ROOT/tests/qgis" "$@"
    fi
    exit 0
fi

stamp="$VENV/.mlsbrn-stamp"
want="$("$SYS_PY" -c 'import sys; print(sys.version)') ${PIP_PACKAGES[*]}"
if [ ! -x "$VENV/bin/python" ] || [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
    echo "test_qgis: building $VENV from $SYS_PY..." >&2
    rm -rf "$VENV"
    "$SYS_PY" -m venv --system-site-packages "$VENV"
    "$VENV/bin/python" -m pip install -q --disable-pip-version-check "${PIP_PACKAGES[@]}"
    printf '%s' "$want" >"$stamp"
fi
# The core, without its dependencies (they come from Debian and the list above), editable: always current.
"$VENV/bin/python" -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e "$ROOT" \
    >/dev/null 2>&1 || "$VENV/bin/python" -m pip install -q --disable-pip-version-check --no-deps -e "$ROOT"

# In CI a QGIS that does not import makes the tests fail instead of skip (tests/qgis/conftest.py).
[ "${CI:-}" = true ] && export MLSBRN_REQUIRE_QGIS=1
export MLSBRN_QGIS_VENV_PYTHON="$VENV/bin/python"
cd "$ROOT"
exec "$VENV/bin/python" -m pytest -q -p no:cacheprovider tests/qgis "$@"
