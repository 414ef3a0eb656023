"""Property tests (hypothesis): fuzzed model metadata and model outputs never raise anything but the
project's own errors, and what passes the checks can be run."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.extra import numpy as hnp  # noqa: E402

from mlsbrn_geo.buildings import BuildingOptions, WorkFrame, finalise_tile  # noqa: E402
from mlsbrn_geo.contract import (  # noqa: E402
    MAX_TILE_SIZE,
    METADATA_KEY,
    OUTPUT_NAMES,
    SCHEMA_KEY,
    ModelContractError,
    ModelMetadata,
)
from mlsbrn_geo.errors import MlsbrnError  # noqa: E402
from mlsbrn_geo.model import ModelOutputError, TileDetections, detections_from_outputs  # noqa: E402
from mlsbrn_geo.raster import RasterSource  # noqa: E402
from mlsbrn_geo.tiling import PostParams, count_tiles, plan_tiles, required_overlap, run_tile  # noqa: E402

BASE = json.loads(
    ModelMetadata("fuzz", "1", 64, 0.5, mask_size=8, max_building_px=16).to_props()[METADATA_KEY]
)

TEXT = "abcxyz_.:-0123 "  # a small alphabet: no unicode tables to build on a busy machine
SLOW_OK = [HealthCheck.too_slow, HealthCheck.function_scoped_fixture]
json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(10**12), 10**12)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(TEXT, max_size=12),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(TEXT, max_size=8), inner, max_size=4),
    max_leaves=12,
)
field_names = st.sampled_from(sorted(BASE) + ["unknown_field"])
nested = st.sampled_from(["normalisation", "modules", "outputs"])


@settings(max_examples=150, deadline=None, suppress_health_check=SLOW_OK)
@given(st.dictionaries(field_names, json_values, max_size=5), st.lists(field_names, max_size=3))
def test_fuzzed_metadata_fields(changes, dropped):
    raw = {**BASE, **changes}
    for k in dropped:
        raw.pop(k, None)
    try:
        meta = ModelMetadata.from_dict(raw, source="fuzz")
    except ModelContractError:
        return
    # what passes is usable: its tile plan and thresholds are sane
    assert 32 <= meta.tile_size <= MAX_TILE_SIZE and math.isfinite(meta.gsd_m) and meta.gsd_m > 0
    ov = required_overlap(meta.max_building_px, meta.tile_size)
    assert count_tiles(1000, 1000, meta.tile_size, ov) >= 1
    assert 0 <= float(meta.score_threshold) <= 1 and meta.tta in (1, 2, 4, 8)


@settings(max_examples=100, deadline=None, suppress_health_check=SLOW_OK)
@given(nested, json_values)
def test_fuzzed_nested_metadata(key, value):
    raw = {**BASE, key: value}
    try:
        ModelMetadata.from_dict(raw, source="fuzz")
    except ModelContractError:
        pass


@settings(max_examples=100, deadline=None, suppress_health_check=SLOW_OK)
@given(st.text(TEXT + '{}[]"', max_size=40) | json_values.map(json.dumps), st.text(TEXT, max_size=6))
def test_fuzzed_metadata_props(text, version):
    for props in (
        {SCHEMA_KEY: "1", METADATA_KEY: text},
        {SCHEMA_KEY: version, METADATA_KEY: json.dumps(BASE)},
    ):
        try:
            ModelMetadata.from_props(props, source="fuzz")
        except ModelContractError:
            pass


# ---- model outputs ----------------------------------------------------------------------------------

floats = st.floats(allow_nan=True, allow_infinity=True, width=32) | st.floats(-1e4, 1e4, width=32)


def arrays(max_dims: int = 4):
    shapes = hnp.array_shapes(min_dims=0, max_dims=max_dims, min_side=0, max_side=4)
    return hnp.arrays(np.float32, shapes, elements=floats)


@settings(max_examples=100, deadline=None, suppress_health_check=SLOW_OK)
@given(st.fixed_dictionaries({name: arrays() for name in OUTPUT_NAMES}))
def test_fuzzed_raw_outputs(outputs):
    try:
        det = detections_from_outputs(outputs, 8, "fuzz.onnx", 0)
    except ModelOutputError as exc:
        assert "fuzz.onnx" in str(exc)
        return
    assert det.boxes.shape[1] == 4


@st.composite
def detections(draw):
    """Mostly consistent detections (K boxes) with wild values, sometimes inconsistent shapes."""
    k = draw(st.integers(0, 4))
    m = draw(st.integers(1, 6))
    if draw(st.integers(0, 5)) == 0:  # inconsistent
        return TileDetections(
            draw(arrays(3)),
            draw(arrays(2)),
            draw(arrays(4)),
            draw(arrays(4)),
            draw(arrays(3)),
            draw(arrays(2)),
        )
    box_el = st.floats(-1e9, 1e9, width=32) | floats
    centre = st.floats(0, 64, width=32)
    boxes = draw(hnp.arrays(np.float32, (k, 4), elements=box_el | centre))
    return TileDetections(
        boxes=boxes,
        scores=draw(hnp.arrays(np.float32, (k,), elements=st.floats(-1, 2, width=32) | floats)),
        roof_masks=draw(hnp.arrays(np.float32, (k, m, m), elements=st.floats(0, 1, width=32) | floats)),
        footprint_masks=draw(hnp.arrays(np.float32, (k, m, m), elements=st.floats(0, 1, width=32))),
        offsets=draw(hnp.arrays(np.float32, (k, 2), elements=st.floats(-80, 80, width=32) | floats)),
        heights=draw(hnp.arrays(np.float32, (k,), elements=floats)),
        off_nadir_tan=draw(floats),
        offset_angle_sincos=(draw(floats), draw(floats)),
    )


class Fixed:
    """A predictor that answers every tile with the same detections."""

    def __init__(self, det):
        self.det = det
        self.metadata = ModelMetadata("fuzz", "1", 64, 0.5, mask_size=8, max_building_px=16)

    def predict(self, image, job=None):
        return self.det


@pytest.fixture(scope="module")
def small_scene(tmp_path_factory):
    from _scenes import write_scene

    path = tmp_path_factory.mktemp("fuzz") / "s.tif"
    write_scene(path, size=64, n=0)
    src = RasterSource(path)
    yield src
    src.close()


@settings(max_examples=50, deadline=None, suppress_health_check=SLOW_OK)
@given(detections(), st.sampled_from(["rofe", "roof_offset"]))
def test_fuzzed_detections_through_the_core(small_scene, det, source):
    plan = plan_tiles(64, 64, 64, 16)
    try:
        res = run_tile(small_scene, Fixed(det), plan.jobs[0], PostParams(0.5, 0.5, source))
        res = finalise_tile(res, WorkFrame.of(small_scene, 0.5), BuildingOptions())
    except MlsbrnError as exc:
        assert isinstance(exc, ModelOutputError) and "fuzz" in str(exc), exc
        return
    assert all(g.is_valid or g.buffer(0).is_valid for g in res.footprints)
