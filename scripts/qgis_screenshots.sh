#!/usr/bin/env bash
# Redo the QGIS screenshots of docs/qgis.md in the real QGIS desktop (dialog, styled 2D result, 3D view).
#
#   scripts/qgis_screenshots.sh [--model M.onnx] [--out DIR]      (default: the embedded model, docs/img)
#
# Runs `qgis --code tests/qgis/screenshots.py` with a fresh profile on a virtual X display (Xvfb) with
# Mesa's software OpenGL (the 3D view needs an OpenGL 3.3+ context; no GPU or screen is needed). Needs
# QGIS and .venv-qgis (make it with scripts/test_qgis.sh); as root it apt-installs Xvfb and Mesa if missing.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
VENV=${MLSBRN_QGIS_VENV:-$ROOT/.venv-qgis}
MODEL=""
OUT="$ROOT/docs/img"
while [ $# -gt 0 ]; do
    case "$1" in
        --model) MODEL=$(realpath "$2"); shift 2 ;;
        --out) OUT=$(realpath -m "$2"); shift 2 ;;
        *) echo "qgis_screenshots: unknown argument $1; use --model M.onnx and/or --out DIR" >&2; exit 2 ;;
    esac
done

if ! command -v Xvfb >/dev/null 2>&1 || [ ! -e /usr/lib/x86_64-linux-gnu/dri/swrast_dri.so ]; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
        DEBIAN_FRONTEND=noninteractive apt-get install -y -q xvfb libgl1-mesa-dri >/dev/null
    else
        echo "qgis_screenshots: Xvfb and Mesa are missing; install them with: sudo apt-get install xvfb libgl1-mesa-dri" >&2
        exit 1
    fi
fi
command -v qgis >/dev/null 2>&1 || { echo "qgis_screenshots: no qgis here; run scripts/test_qgis.sh first (it installs QGIS)" >&2; exit 1; }
[ -x "$VENV/bin/python" ] || { echo "qgis_screenshots: $VENV is missing; run scripts/test_qgis.sh once first (it makes it)" >&2; exit 1; }
SITE=$("$VENV/bin/python" -c 'import site; print(site.getsitepackages()[0])')

# a free display number, and Xvfb on it (stopped on exit)
N=${MLSBRN_SHOTS_DISPLAY:-97}
while [ -e "/tmp/.X11-unix/X$N" ] || [ -e "/tmp/.X$N-lock" ]; do N=$((N + 1)); done
WORK=$(mktemp -d -t mlsbrn-qgis-shots.XXXXXX)
Xvfb ":$N" -screen 0 1600x1000x24 -nolisten tcp >"$WORK/xvfb.log" 2>&1 &
XVFB_PID=$!
trap 'kill "$XVFB_PID" 2>/dev/null || true; rm -rf "$WORK"' EXIT
for _ in $(seq 50); do [ -e "/tmp/.X11-unix/X$N" ] && break; sleep 0.1; done

mkdir -p "$OUT"
touch "$WORK/start"
# the venv's packages first (shapely 2, onnxruntime), then the checkout's core; X, not Qt's offscreen platform
env -u QT_QPA_PLATFORM DISPLAY=":$N" LIBGL_ALWAYS_SOFTWARE=1 \
    PYTHONPATH="$SITE:$ROOT${PYTHONPATH:+:$PYTHONPATH}" \
    MLSBRN_ROOT="$ROOT" MLSBRN_SHOTS_OUT="$OUT" MLSBRN_SHOTS_MODEL="$MODEL" MLSBRN_SHOTS_RUN=1 \
    timeout 1800 qgis --nologo --noversioncheck --profiles-path "$WORK/profiles" \
    --code "$ROOT/tests/qgis/screenshots.py" 2>&1 | grep -v "^Warning 1: This version of GeoPackage" || true
for name in qgis-dialog.png qgis-result.png qgis-3d.png; do
    if [ ! "$OUT/$name" -nt "$WORK/start" ]; then
        echo "qgis_screenshots: FAIL: $OUT/$name was not written (see the lines above)" >&2
        exit 1
    fi
done
echo "qgis_screenshots: wrote $OUT/qgis-dialog.png, qgis-result.png, qgis-3d.png"
