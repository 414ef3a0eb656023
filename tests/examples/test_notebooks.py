"""examples/*.ipynb run top to bottom (nbclient, a fresh kernel, in a throw-away folder) and draw the buildings.

In CI (``CI=true``) a missing nbclient/ipykernel fails the run instead of skipping it (scripts/test.sh
installs them)."""

from __future__ import annotations

import base64
import os
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
NOTEBOOKS = sorted((ROOT / "examples").glob("*.ipynb"))

try:
    import nbclient
    import nbformat
except ImportError as exc:  # pragma: no cover - depends on the environment
    if os.environ.get("CI") == "true":
        raise RuntimeError(f"CI=true but the notebook runner is missing: {exc}") from exc
    pytestmark = pytest.mark.skip(
        reason=f"nbclient/nbformat not installed ({exc}); pip install -e '.[dev]' installs them"
    )


def _images(nb) -> list:
    return [
        base64.b64decode(out["data"]["image/png"])
        for cell in nb.cells
        if cell.cell_type == "code"
        for out in cell.get("outputs", [])
        if "data" in out and "image/png" in out["data"]
    ]


def test_there_is_a_notebook():
    assert [p.name for p in NOTEBOOKS] == ["quickstart.ipynb"]


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs_top_to_bottom_and_draws_the_buildings(path, tmp_path):
    work = tmp_path / path.name
    shutil.copy(path, work)
    nb = nbformat.read(str(work), as_version=4)
    client = nbclient.NotebookClient(
        nb, timeout=900, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute()  # raises CellExecutionError on the first failing cell
    text = "".join(
        out.get("text", "")
        for cell in nb.cells
        if cell.cell_type == "code"
        for out in cell.get("outputs", [])
    )
    assert "buildings, CRS EPSG:" in text and "strict F1" in text
    n = int(text.split(" buildings, CRS")[0].split()[-1])
    assert n > 10  # the default model finds the sample's buildings
    figures = _images(nb)
    assert len(figures) >= 3 and all(f.startswith(b"\x89PNG") for f in figures)
    assert (tmp_path / "out" / "notebook" / "buildings.gpkg").is_file()
    assert (tmp_path / "out" / "notebook" / "buildings.city.json").is_file()
    assert (tmp_path / "out" / "notebook" / "buildings.parquet").is_file()
    assert f"{n} buildings read back from GeoParquet, CRS EPSG:" in text  # the same buildings, with a CRS
    assert "offset error n/a" not in text and " px, height MAE" in text  # the truth's offsets are measured


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_the_committed_notebook_has_its_figures(path):
    """The figures are saved in the committed notebook (GitHub shows them), from a run without errors."""
    nb = nbformat.read(str(path), as_version=4)
    assert len(_images(nb)) >= 3
    errors = [
        o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"
    ]
    assert not errors
    assert all(c.get("execution_count") for c in nb.cells if c.cell_type == "code")
