#!/usr/bin/env bash
# The new-user install of the QGIS plugin on Debian 12 / Ubuntu, step by step as docs/qgis.md gives it
# ("Install on Linux"), then a check that QGIS runs it: qgis_process reconstructs the embedded sample.
#
#   bash scripts/qgis_install.sh            # as root, or a user who may sudo
#
# The QGIS profile is QGIS's default one (${XDG_DATA_HOME:-~/.local/share}/QGIS/QGIS3/profiles/default)
# and pip's --user folder is ~/.local (PYTHONUSERBASE): tests/qgis/test_install.py points both at
# throw-away folders to try it as a fresh user would.
set -euo pipefail
cd "$(dirname "$0")/.."
SUDO=""
if [ "$(id -u)" != 0 ]; then
  if ! command -v sudo >/dev/null 2>&1; then
    echo "qgis_install: step 1 needs root: run as root, or install sudo" >&2
    exit 1
  fi
  SUDO=sudo
fi
export DEBIAN_FRONTEND=noninteractive

echo "== 1. QGIS and the geospatial packages from Debian"
# --- the commands below are the ones of docs/qgis.md, verbatim (a test compares them) ---
$SUDO apt-get install -y qgis python3-qgis python3-rasterio python3-geopandas python3-opencv python3-tqdm python3-pip
echo "== 2. what Debian's Python lacks, into QGIS's Python (/usr/bin/python3)"
/usr/bin/python3 -m pip install --user --break-system-packages "numpy<2" "shapely>=2.0,<2.1" onnxruntime
echo "== 3. the plugin zip (it contains the core)"
python3 qgis_plugin/build_zip.py
# --- end of the commands of docs/qgis.md ---

echo "== 4. Install from ZIP (what Plugins > Manage and Install Plugins > Install from ZIP does) and enable it"
zip=$(ls dist/mlsbrn-qgis-*.zip | sort -V | tail -1)
plugins="${XDG_DATA_HOME:-$HOME/.local/share}/QGIS/QGIS3/profiles/default/python/plugins"
mkdir -p "$plugins"
rm -rf "$plugins/mlsbrn"
python3 -m zipfile -e "$zip" "$plugins"
export QT_QPA_PLATFORM=${QT_QPA_PLATFORM:-offscreen}
qgis_process.bin plugins enable mlsbrn

echo "== 5. check: qgis_process reconstructs the embedded sample with the embedded default model"
out=$(mktemp -d)/sample.gpkg
qgis_process.bin run mlsbrn:reconstruct -- INPUT=mlsbrn_geo/data/sample/image.tif TTA=1 OUTPUT="$out"
python3 - "$out" <<'EOF'
import sqlite3, sys
n = sqlite3.connect(sys.argv[1]).execute("select count(*) from buildings").fetchone()[0]
print(f"qgis_install: OK, {n} buildings in {sys.argv[1]}")
sys.exit(0 if n > 0 else 1)
EOF
