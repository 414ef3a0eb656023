"""The embedded default model as shipped: what its metadata says it computes is what it computes."""

import json
from pathlib import Path

import numpy as np
import pytest
import rasterio
from rasterio.windows import Window

from mlsbrn_geo.api import DEFAULT_MODEL
from mlsbrn_geo.model import OnnxModel

SAMPLE = Path(__file__).resolve().parents[2] / "mlsbrn_geo" / "data" / "sample" / "image.tif"


@pytest.mark.slow
def test_default_model_offsets_lean_along_its_image_angle():
    if not DEFAULT_MODEL.is_file():
        pytest.skip("no default model embedded")
    model = OnnxModel(DEFAULT_MODEL, threads=1)
    inference = model.metadata.architecture.get("inference", {})
    if not inference.get("offset_project"):
        pytest.skip(f"the embedded model does not project its offsets ({json.dumps(inference)})")
    s = model.metadata.tile_size
    with rasterio.open(SAMPLE) as src:
        tile = src.read((1, 2, 3), window=Window(0, 0, s, s), boundless=True, fill_value=0)
    det = model.predict(tile.astype(np.float32))
    assert len(det) > 10, "the sample tile holds dozens of buildings"
    sin, cos = det.offset_angle_sincos
    assert abs(np.hypot(sin, cos) - 1.0) < 1e-3  # a unit (sin, cos)
    u = np.array([cos, sin])  # unit offset direction (dx, dy), image axes
    along = det.offsets @ u
    across = det.offsets[:, 0] * u[1] - det.offsets[:, 1] * u[0]
    assert (along >= -1e-3).all(), "an offset points against the image's lean"
    assert np.abs(across).max() < 1e-2 * max(1.0, float(np.abs(along).max()))
    # of the buildings the core keeps (score >= the metadata's threshold), most lean by a pixel or more
    kept = det.scores >= model.metadata.score_threshold
    assert kept.sum() > 10
    assert (along[kept] > 0.5).sum() >= kept.sum() // 2, "most buildings get a non-zero offset"
