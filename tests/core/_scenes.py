"""Test helpers: small georeferenced scenes with known buildings, an oracle predictor, a fixture ONNX model.

The oracle turns the ground truth into exactly the per-tile record the ONNX runner returns (building
boxes, roof / footprint masks in the box frame, offsets, heights, image angles), so that tests of the
post-processing run the same code path as a real model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional, Sequence, Tuple

import numpy as np
import rasterio
import shapely
from affine import Affine
from rasterio import features
from rasterio.crs import CRS
from shapely.geometry import Polygon, box

from mlsbrn_geo import view as view_geometry
from mlsbrn_geo.contract import ModelMetadata
from mlsbrn_geo.model import TileDetections
from mlsbrn_geo.raster import RasterSource
from mlsbrn_geo.vectorize import pixel_to_map, reproject


@dataclass
class Truth:
    footprints_px: List[Polygon]
    roofs_px: List[Polygon]
    heights: np.ndarray
    offsets_px: np.ndarray
    path: Path
    crs: Optional[CRS]
    transform: Affine
    off_nadir_deg: float
    sensor_azimuth_deg: float
    extra: dict = field(default_factory=dict)

    def footprints_map(self) -> np.ndarray:
        return pixel_to_map(self.footprints_px, self.transform)


def _shapes(rng: np.random.Generator, x: float, y: float, size: float) -> Polygon:
    kind = rng.integers(0, 3)
    w = size * rng.uniform(0.6, 1.0)
    h = size * rng.uniform(0.6, 1.0)
    if kind == 0:
        return box(x, y, x + w, y + h)
    if kind == 1:  # L shape
        return Polygon(
            [
                (x, y),
                (x + w, y),
                (x + w, y + h * 0.5),
                (x + w * 0.5, y + h * 0.5),
                (x + w * 0.5, y + h),
                (x, y + h),
            ]
        )
    # courtyard
    outer = box(x, y, x + w, y + h)
    inner = box(x + w * 0.3, y + h * 0.3, x + w * 0.7, y + h * 0.7)
    return Polygon(outer.exterior, [inner.exterior])


def geographic_transform(lon0: float, lat0: float, gsd_m: float) -> Affine:
    dlon = gsd_m / (111_320.0 * math.cos(math.radians(lat0)))
    dlat = gsd_m / 110_574.0
    return Affine(dlon, 0.0, lon0, 0.0, -dlat, lat0)


def write_scene(
    path: Path,
    *,
    size: int = 400,
    crs: Optional[str] = "EPSG:32650",
    gsd_m: float = 0.5,
    dtype: str = "uint8",
    bands: int = 3,
    n: int = 6,
    footprints_px: Optional[Sequence[Polygon]] = None,
    heights: Optional[Sequence[float]] = None,
    off_nadir_deg: float = 20.0,
    sensor_azimuth_deg: float = 210.0,
    tags: bool = True,
    seed: int = 0,
    building_m: Tuple[float, float] = (18.0, 30.0),
    nodata_rect: Optional[Tuple[int, int, int, int]] = None,
) -> Truth:
    """Write a GeoTIFF with ``n`` buildings (or the given footprints, source pixels) and return the truth."""
    rng = np.random.default_rng(seed)
    if crs is None:
        transform = Affine.identity()
    elif CRS.from_user_input(crs).is_geographic:
        transform = geographic_transform(114.05, 22.55, gsd_m)
    else:
        transform = Affine(gsd_m, 0.0, 500_000.0, 0.0, -gsd_m, 2_500_000.0)
    profile = dict(
        driver="GTiff",
        width=size,
        height=size,
        count=bands,
        dtype=dtype,
        transform=transform,
        tiled=True,
        blockxsize=128,
        blockysize=128,
    )
    if crs is not None:
        profile["crs"] = crs
    with rasterio.open(path, "w", **profile) as ds:
        ds.write(np.zeros((bands, size, size), dtype=dtype))
    if crs is not None:
        with RasterSource(path) as src:
            metric = src.metric_transform
            gsd = src.gsd_m
    else:
        metric, gsd = Affine(gsd_m, 0, 0, 0, -gsd_m, 0), gsd_m
    if footprints_px is None:
        feet: List[Polygon] = []
        cell = building_m[1] / gsd * 1.6
        margin = building_m[1] / gsd * 0.6
        tries = 0
        while len(feet) < n and tries < 500:
            tries += 1
            x, y = rng.uniform(margin, size - cell), rng.uniform(margin, size - cell)
            p = _shapes(rng, x, y, rng.uniform(*building_m) / gsd)
            if all(p.buffer(8).disjoint(q) for q in feet):
                feet.append(p)
    else:
        feet = list(footprints_px)
    hs = np.asarray(heights if heights is not None else rng.uniform(6.0, 30.0, len(feet)), dtype=np.float64)
    off = view_geometry.offset_from_view(hs, off_nadir_deg, sensor_azimuth_deg, tuple(metric)[:6])
    roofs = [shapely.transform(f, lambda c, d=d: c + d) for f, d in zip(feet, off)]
    # Render something plausible (walls dark, roofs bright); the oracle does not look at pixels.
    img = np.full((size, size), 60, dtype=np.float64)
    if feet:
        hull = [shapely.convex_hull(shapely.union(f, r)) for f, r in zip(feet, roofs)]
        img[features.rasterize(hull, out_shape=(size, size)) > 0] = 110
        img[features.rasterize(roofs, out_shape=(size, size)) > 0] = 200
    img += rng.normal(0, 4, img.shape)
    if dtype == "uint8":
        data = np.clip(img, 0, 255).astype(np.uint8)
    elif dtype == "uint16":
        data = np.clip(img * 40 + 1000, 0, 65535).astype(np.uint16)
    else:
        data = (img / 255.0).astype(dtype)
    stack = np.stack([data] * bands)
    with rasterio.open(path, "r+") as ds:
        ds.write(stack)
        if nodata_rect is not None:
            x0, y0, x1, y1 = nodata_rect
            m = np.full((size, size), 255, dtype=np.uint8)
            m[y0:y1, x0:x1] = 0
            ds.write_mask(m)
        if tags:
            ds.update_tags(
                MLSBRN_OFF_NADIR_DEG=str(off_nadir_deg), MLSBRN_SENSOR_AZIMUTH_DEG=str(sensor_azimuth_deg)
            )
    return Truth(
        feet,
        roofs,
        hs,
        off,
        path,
        CRS.from_user_input(crs) if crs else None,
        transform,
        off_nadir_deg,
        sensor_azimuth_deg,
    )


class Oracle:
    """A predictor answering from ground truth (source pixels) for any tile job."""

    def __init__(
        self,
        truth: Truth,
        tile_size: int = 256,
        gsd_m: float = 0.5,
        mask_size: int = 56,
        max_building_px: int = 110,
        modules: Optional[dict] = None,
    ):
        self.truth = truth
        kw = {} if modules is None else {"modules": modules}
        self.metadata = ModelMetadata(
            model_name="oracle",
            model_version="test",
            tile_size=tile_size,
            gsd_m=gsd_m,
            mask_size=mask_size,
            max_building_px=max_building_px,
            score_threshold=0.5,
            **kw,
        )
        self.calls = 0

    def _coverage(self, poly, bx: Sequence[float], m: int) -> np.ndarray:
        s = 4
        x1, y1, x2, y2 = bx
        tr = Affine((x2 - x1) / (m * s), 0, x1, 0, (y2 - y1) / (m * s), y1)
        if poly.is_empty:
            return np.zeros((m, m), np.float32)
        r = features.rasterize([poly], out_shape=(m * s, m * s), transform=tr, all_touched=False)
        return r.reshape(m, s, m, s).mean(axis=(1, 3)).astype(np.float32)

    def predict(self, image: np.ndarray, job) -> TileDetections:
        self.calls += 1
        m = self.metadata.mask_size
        col, row = job.window[0], job.window[1]
        sx, sy = job.scale
        out_h, out_w = job.out_shape
        tile = box(0, 0, out_w, out_h)

        def to_tile(g):
            return shapely.transform(g, lambda c: (c - np.array([col, row])) / np.array([sx, sy]))

        boxes, fms, rms, offs, hs = [], [], [], [], []
        for f, r, h, o in zip(
            self.truth.footprints_px, self.truth.roofs_px, self.truth.heights, self.truth.offsets_px
        ):
            ft, rt = to_tile(f), to_tile(r)
            u = shapely.union(ft, rt)
            if not u.intersects(tile) or u.intersection(tile).area < 1.0:
                continue
            x1, y1, x2, y2 = u.intersection(tile).bounds
            bx = (x1, y1, x2, y2)
            boxes.append(bx)
            fms.append(self._coverage(ft.intersection(tile), bx, m))
            rms.append(self._coverage(rt.intersection(tile), bx, m))
            offs.append(np.asarray(o) / np.array([sx, sy]))
            hs.append(h)
        k = len(boxes)
        t = self.truth
        ang = math.radians(
            float(view_geometry.offset_angle_from_sensor_azimuth(t.sensor_azimuth_deg, (1, 0, 0, 0, -1, 0)))
        )
        if k:
            mean = np.mean([o / max(np.hypot(*o), 1e-9) for o in offs], axis=0)
            ang = math.atan2(mean[1], mean[0])
        return TileDetections(
            boxes=np.asarray(boxes, np.float32).reshape(k, 4),
            scores=np.linspace(0.99, 0.9, k).astype(np.float32),
            roof_masks=np.asarray(rms, np.float32).reshape(k, m, m),
            footprint_masks=np.asarray(fms, np.float32).reshape(k, m, m),
            offsets=np.asarray(offs, np.float32).reshape(k, 2),
            heights=np.asarray(hs, np.float32),
            off_nadir_tan=math.tan(math.radians(t.off_nadir_deg)),
            offset_angle_sincos=(math.sin(ang), math.cos(ang)),
        )


def match_ious(
    pred_map: Sequence[Polygon], truth_map: Sequence[Polygon], crs, metric_crs, truth_crs=None
) -> np.ndarray:
    """Best IoU of each truth polygon (in ``truth_crs``, default ``crs``) among predictions, in a metric CRS."""
    p = np.asarray(list(pred_map), dtype=object)
    t = np.asarray(list(truth_map), dtype=object)
    truth_crs = truth_crs if truth_crs is not None else crs
    if crs is not None and metric_crs is not None and crs != metric_crs:
        p = reproject(p, crs, metric_crs)
    if truth_crs is not None and metric_crs is not None and truth_crs != metric_crs:
        t = reproject(t, truth_crs, metric_crs)
    out = np.zeros(len(t))
    for i, g in enumerate(t):
        if len(p) == 0:
            continue
        inter = shapely.area(shapely.intersection(g, p))
        union = shapely.area(shapely.union(g, p))
        out[i] = np.max(inter / union)
    return out


# ----------------------------------------------------------------------------------------------------
# Fixture ONNX model (needs the onnx package: tests using it skip without it)
# ----------------------------------------------------------------------------------------------------


def fixture_onnx(
    path: Path,
    metadata: Optional[ModelMetadata] = None,
    k: int = 1,
    drop_output: Optional[str] = None,
    props: Optional[dict] = None,
    outputs: Optional[dict] = None,
    min_score: Optional[float] = None,
) -> Path:
    """A tiny ONNX graph obeying the contract: one fixed building in the middle of every tile.

    Outputs depend on the input only through a zero-weighted mean (so the input is used). ``outputs``
    replaces some outputs' constant arrays (name -> array), e.g. to build a model that breaks the contract.
    ``min_score``: the graph gets the contract's optional ``min_score`` input with that default and drops
    the detections scoring below it.
    """
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    meta = metadata or ModelMetadata(
        model_name="fixture", model_version="0.0", tile_size=128, gsd_m=0.5, mask_size=28, max_building_px=48
    )
    ts, m = meta.tile_size, meta.mask_size
    c = ts / 2.0
    boxes = np.tile(np.array([[c - 12, c - 14, c + 12, c + 12]], np.float32), (k, 1))
    masks = np.zeros((k, 1, m, m), np.float32)
    masks[:, :, m // 6 : m - m // 6, m // 6 : m - m // 6] = 1.0
    consts = {
        "boxes_c": boxes,
        "scores_c": np.full(k, 0.9, np.float32),
        "roof_masks_c": masks,
        "footprint_masks_c": masks,
        "offsets_c": np.tile(np.array([[2.0, -3.0]], np.float32), (k, 1)),
        "heights_c": np.full(k, 12.0, np.float32),
        "off_nadir_tan_c": np.array([0.3], np.float32),
        "offset_angle_sincos_c": np.array([-0.83, 0.55], np.float32),
    }
    for name, arr in (outputs or {}).items():
        consts[f"{name}_c"] = np.asarray(arr, np.float32)
    nodes = [
        helper.make_node("ReduceMean", ["image"], ["mean_all"], keepdims=0),
        helper.make_node("Mul", ["mean_all", "zero"], ["z"]),
    ]
    inits = [numpy_helper.from_array(np.array(0.0, np.float32), "zero")]
    inputs = [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, ts, ts])]
    if min_score is not None:
        inputs.append(helper.make_tensor_value_info("min_score", TensorProto.FLOAT, []))
        inits.append(numpy_helper.from_array(np.array(min_score, np.float32), "min_score"))
        nodes += [
            helper.make_node("GreaterOrEqual", ["scores_c", "min_score"], ["keep_b"]),
            helper.make_node("NonZero", ["keep_b"], ["keep_2d"]),
            helper.make_node("Squeeze", ["keep_2d", "axis0"], ["keep"]),
        ]
        inits.append(numpy_helper.from_array(np.array([0], np.int64), "axis0"))
    outputs = []
    for name, arr in consts.items():
        out = name[:-2]
        if out == drop_output:
            continue
        inits.append(numpy_helper.from_array(arr, name))
        per_building = min_score is not None and out not in ("off_nadir_tan", "offset_angle_sincos")
        nodes.append(helper.make_node("Add", [name, "z"], [out + "_all" if per_building else out]))
        shape = list(arr.shape)
        if per_building:
            nodes.append(helper.make_node("Gather", [out + "_all", "keep"], [out], axis=0))
            shape[0] = "K"
        outputs.append(helper.make_tensor_value_info(out, TensorProto.FLOAT, shape))
    graph = helper.make_graph(nodes, "mlsbrn_fixture", inputs, outputs, inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    for key, val in (props if props is not None else meta.to_props()).items():
        e = model.metadata_props.add()
        e.key, e.value = key, val
    onnx.save(model, str(path))
    return path
