"""GeoParquet output (``-o OUT.parquet``) and the onnxruntime execution provider (``--providers``)."""

from __future__ import annotations

import subprocess
import sys

import geopandas as gpd
import numpy as np
import pytest

pytest.importorskip("onnx")
from _scenes import fixture_onnx, write_scene  # noqa: E402

from mlsbrn_geo.cli import main  # noqa: E402
from mlsbrn_geo.errors import InputError  # noqa: E402
from mlsbrn_geo.model import OnnxModel, available_providers  # noqa: E402


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("pq")
    truth = write_scene(d / "scene.tif", size=300, n=3)
    return d, truth, fixture_onnx(d / "m.onnx")


def run(argv, capsys):
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_reconstruct_writes_geoparquet_that_round_trips(files, tmp_path, capsys):
    pytest.importorskip("pyarrow")
    d, truth, model = files
    out = tmp_path / "b.parquet"
    code, stdout, err = run(["reconstruct", truth.path, "-o", out, "--model", model, "--quiet"], capsys)
    assert code == 0, err
    b = gpd.read_parquet(out)
    assert len(b) == 9 and b.crs.to_epsg() == 32650
    assert np.allclose(b["height_m"], 12.0) and b["id"].tolist() == list(range(1, 10))
    assert set(b.geom_type) == {"Polygon"}
    assert str(out) in stdout and "CPUExecutionProvider" in stdout
    # the same buildings as the GeoPackage of the same run
    gpkg = tmp_path / "b.gpkg"
    assert run(["reconstruct", truth.path, "-o", gpkg, "--model", model, "--quiet"], capsys)[0] == 0
    g = gpd.read_file(gpkg, layer="buildings")
    assert all(a.equals_exact(c, 1e-6) for a, c in zip(b.geometry, g.geometry))


def test_geoparquet_without_pyarrow_says_how_to_install_and_writes_nothing(files, tmp_path):
    d, truth, model = files
    out = tmp_path / "b.parquet"
    code = (
        "import sys; sys.modules['pyarrow'] = None\n"
        "from mlsbrn_geo.cli import main\n"
        f"sys.exit(main(['reconstruct', {str(truth.path)!r}, '-o', {str(out)!r}, '--model', {str(model)!r}, '--quiet']))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "needs pyarrow" in lines[0] and "pip install pyarrow" in lines[0]
    assert list(tmp_path.iterdir()) == []  # nothing written, no temporary left


def test_run_record_and_log_name_the_provider_that_ran(files, tmp_path, capsys):
    from mlsbrn_geo.api import reconstruct
    from mlsbrn_geo.writers.gpkg import read_run_record

    d, truth, model = files
    res = reconstruct(truth.path, model, providers=["cpu"])
    assert res.run["execution_provider"] == "CPUExecutionProvider"
    assert res.run["parameters"]["providers"] == ["cpu"]
    out = tmp_path / "b.gpkg"
    code, stdout, err = run(["reconstruct", truth.path, "-o", out, "--model", model, "--quiet"], capsys)
    assert code == 0 and "on CPUExecutionProvider" in stdout
    assert read_run_record(out)["execution_provider"] == "CPUExecutionProvider"


@pytest.mark.skipif("CUDAExecutionProvider" in available_providers(), reason="onnxruntime-gpu is installed")
def test_providers_cuda_without_onnxruntime_gpu_is_one_clear_line(files, tmp_path, capsys):
    d, truth, model = files
    out = tmp_path / "b.gpkg"
    argv = ["reconstruct", truth.path, "-o", out, "--model", model, "--quiet", "--providers", "cuda"]
    code, stdout, err = run(argv, capsys)
    assert code == 2 and stdout == ""
    assert len(err.strip().splitlines()) == 1
    assert "execution provider 'cuda' is not available here" in err and "onnxruntime-gpu" in err
    assert not out.exists()
    with pytest.raises(InputError, match="onnxruntime-gpu"):
        OnnxModel(model, providers=["cuda"])


@pytest.mark.skipif("CUDAExecutionProvider" not in available_providers(), reason="needs onnxruntime-gpu")
def test_providers_cuda_runs_on_the_gpu(files):  # pragma: no cover - GPU machines only
    from mlsbrn_geo.api import reconstruct

    d, truth, model = files
    res = reconstruct(truth.path, model, providers=["cuda"])
    assert res.run["execution_provider"] == "CUDAExecutionProvider" and len(res.buildings) == 9
