"""Test data for the plugin tests: a generated off-nadir scene on disk and an "oracle" ONNX model.

The oracle is a valid mlsbrn model (contract graph input/outputs, embedded metadata) whose outputs are
constants: the exact ground-truth detections of one generated tile (building boxes, roof and footprint
masks, offsets, heights, image angles). Run on that tile, reconstruction must give back the scene's
buildings; run on a larger image it gives the same detections in every tile (enough for progress and
cancellation). It exercises the plugin and the core end to end without a trained network.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import List

import numpy as np

MASK_SIZE = 28


@dataclass
class SceneFiles:
    image: Path  # GeoTIFF
    truth: Path  # GeoPackage, layer "buildings" (footprints in map coordinates, height_m, offset_dx/dy_px)
    model: Path  # oracle ONNX
    crs: str
    n_buildings: int


def _box_mask(poly, box, m: int = MASK_SIZE) -> np.ndarray:
    """Rasterise ``poly`` (pixel coordinates) on an m x m grid spanning ``box`` (x1, y1, x2, y2)."""
    import shapely

    x1, y1, x2, y2 = box
    u = x1 + (np.arange(m) + 0.5) * (x2 - x1) / m
    v = y1 + (np.arange(m) + 0.5) * (y2 - y1) / m
    xx, yy = np.meshgrid(u, v)
    return shapely.contains_xy(poly, xx, yy).astype(np.float32)


def oracle_model(path: Path, buildings: List, tile_size: int, gsd_m: float, view) -> Path:
    """Write an ONNX file whose outputs are the detections of ``buildings`` (BuildingTruth list)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    from mlsbrn_geo.contract import INPUT_NAME, ModelMetadata

    boxes = np.array([b.building_bbox for b in buildings], np.float32).reshape(-1, 4)
    values = {
        "boxes": boxes,
        "scores": np.linspace(0.95, 0.85, len(buildings)).astype(np.float32),
        "roof_masks": np.stack([_box_mask(b.roof, b.building_bbox) for b in buildings])[:, None],
        "footprint_masks": np.stack([_box_mask(b.footprint, b.building_bbox) for b in buildings])[:, None],
        "offsets": np.array([b.offset_px for b in buildings], np.float32).reshape(-1, 2),
        "heights": np.array([b.height_m for b in buildings], np.float32),
        "off_nadir_tan": np.array([math.tan(math.radians(view.off_nadir_deg))], np.float32),
        "offset_angle_sincos": np.array(
            [math.sin(math.radians(view.offset_angle_deg)), math.cos(math.radians(view.offset_angle_deg))],
            np.float32,
        ),
    }
    nodes, outputs = [], []
    for name, value in values.items():
        nodes.append(
            helper.make_node("Constant", [], [name], value=numpy_helper.from_array(value, name + "_value"))
        )
        outputs.append(helper.make_tensor_value_info(name, TensorProto.FLOAT, list(value.shape)))
    graph = helper.make_graph(
        nodes,
        "mlsbrn_oracle",
        [helper.make_tensor_value_info(INPUT_NAME, TensorProto.FLOAT, [1, 3, tile_size, tile_size])],
        outputs,
    )
    model = helper.make_model(
        graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="mlsbrn-tests"
    )
    model.ir_version = 8
    meta = ModelMetadata(
        model_name="oracle", model_version="test", tile_size=tile_size, gsd_m=gsd_m, mask_size=MASK_SIZE,
        score_threshold=0.5, max_building_px=64,
    )  # fmt: skip
    helper.set_model_props(model, meta.to_props())
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def make_scene(
    folder: Path, size: int = 256, seed: int = 3, style: str = "suburb", gsd_m: float = 0.5
) -> SceneFiles:
    """Render one generated tile, write it as GeoTIFF with its truth GeoPackage and its oracle model."""
    import geopandas as gpd
    import rasterio
    from shapely import affinity

    from mlsbrn_geo.synthetic import SceneSpec, render_scene

    scene = render_scene(SceneSpec(size=size, seed=seed, style=style, gsd_m=gsd_m, off_nadir_deg=20.0))
    inside = [b for b in scene.buildings if not b.truncated]
    assert len(inside) >= 3, "the generated tile should hold a few whole buildings"
    folder.mkdir(parents=True, exist_ok=True)
    image = folder / "scene.tif"
    img = np.asarray(scene.image)
    with rasterio.open(
        image, "w", driver="GTiff", width=scene.width, height=scene.height, count=img.shape[2],
        dtype=img.dtype.name, crs=scene.crs, transform=scene.transform,
    ) as dst:  # fmt: skip
        dst.write(np.moveaxis(img, 2, 0))
    t = scene.transform
    matrix = [t.a, t.b, t.d, t.e, t.c, t.f]
    truth = (
        gpd.GeoDataFrame(  # the fields of the generator's truth (mlsbrn_geo.synthetic.io.write_truth_gpkg)
            {
                "id": [b.id for b in inside],
                "height_m": [b.height_m for b in inside],
                "offset_dx_px": [b.offset_px[0] for b in inside],
                "offset_dy_px": [b.offset_px[1] for b in inside],
            },
            geometry=[affinity.affine_transform(b.footprint, matrix) for b in inside],
            crs=scene.crs,
        )
    )
    truth_path = folder / "truth.gpkg"
    truth.to_file(truth_path, layer="buildings", driver="GPKG")
    model = oracle_model(folder / "oracle.onnx", inside, size, gsd_m, scene.view)
    return SceneFiles(image, truth_path, model, scene.crs, len(inside))


def tile_repeated(src: Path, dst: Path, times: int) -> Path:
    """A larger image: ``src`` repeated ``times`` x ``times`` (same CRS and pixel size), for many tiles."""
    import rasterio

    with rasterio.open(src) as ds:
        data = ds.read()
        profile = ds.profile
    big = np.tile(data, (1, times, times))
    profile.update(width=big.shape[2], height=big.shape[1])
    with rasterio.open(dst, "w", **profile) as out:
        out.write(big)
    return dst
