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


@pytest.mark.slow
def test_default_model_score_floor_keeps_the_same_buildings():
    """The shipped graph takes the contract's ``min_score``: with the floor the core feeds it returns
    exactly the detections at or above it, and fewer in all (the work it saves)."""
    if not DEFAULT_MODEL.is_file():
        pytest.skip("no default model embedded")
    from mlsbrn_geo.contract import MIN_SCORE_NAME
    from mlsbrn_geo.tta import MIN_SCORE

    model = OnnxModel(DEFAULT_MODEL, threads=1)
    assert MIN_SCORE_NAME in {i.name for i in model.session.get_overridable_initializers()}
    s = model.metadata.tile_size
    with rasterio.open(SAMPLE) as src:
        tile = src.read((1, 2, 3), window=Window(0, 0, s, s), boundless=True, fill_value=0)
    every = model.predict(tile.astype(np.float32))
    floored = model.with_min_score(MIN_SCORE).predict(tile.astype(np.float32))
    keep = every.scores >= MIN_SCORE
    assert 10 < len(floored) == int(keep.sum()) < len(every)
    for name in ("boxes", "scores", "roof_masks", "footprint_masks", "offsets", "heights"):
        np.testing.assert_array_equal(getattr(floored, name), getattr(every, name)[keep], err_msg=name)
    assert floored.offset_angle_sincos == every.offset_angle_sincos
