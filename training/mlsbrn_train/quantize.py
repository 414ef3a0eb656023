"""Static int8 quantisation of an exported model: Conv weights and activations in int8 (QDQ).

``onnxruntime.quantization.quantize_static`` puts a QuantizeLinear / DequantizeLinear pair on every Conv
input and output; onnxruntime then runs those Convs as int8 ``QLinearConv`` kernels (VNNI / AVX2 on x86),
while the norms, RoI heads and post-processing stay float32. Weights are int8 per output channel
(symmetric), activations uint8 per tensor, with ranges (min / max) calibrated on generated tiles read
exactly as the core reads them (:func:`calibration_tiles`: every style, RGB and panchromatic, 8 and 11 bit,
0.3-1.0 m resampled to the model GSD, off-nadir 5-45 deg; seeds from :data:`CALIBRATION_FIRST_SEED`, never
a training or held-out seed). The accuracy cost is measured with ``benchmarks/accuracy.py`` (model card).
"""

from __future__ import annotations

import json
import logging
import tempfile
from pathlib import Path
from typing import Iterator, List, Optional, Union

import numpy as np

PathLike = Union[str, Path]

#: Seed of the first calibration scene (training tiles use seeds from 1000, the validation split 800000,
#: the test split 900000, fine-tuning measurements 700000).
CALIBRATION_FIRST_SEED = 600_000
#: How the weights are stored and computed (the contract metadata's ``architecture.weights_dtype``).
WEIGHTS_DTYPE = "int8 QDQ: Conv weights per channel and activations per tensor (static, calibrated)"


def calibration_tiles(
    tile_size: int, gsd_m: float, n_tiles: int = 32, first_seed: int = CALIBRATION_FIRST_SEED
) -> List[np.ndarray]:
    """``n_tiles`` model inputs ``[1, 3, tile, tile]`` float32 (0..255), from generated scenes written as
    GeoTIFFs and read through :class:`mlsbrn_geo.raster.RasterSource` with the core's tiling (resampled
    from the scene GSD to ``gsd_m``, edge tiles zero-padded)."""
    from mlsbrn_geo.raster import RasterSource
    from mlsbrn_geo.synthetic import STYLES, SceneSpec, render_scene
    from mlsbrn_geo.synthetic.io import write_geotiff
    from mlsbrn_geo.tiling import plan_tiles

    rng = np.random.default_rng(first_seed)
    tiles: List[np.ndarray] = []
    with tempfile.TemporaryDirectory() as tmp:
        i = 0
        while len(tiles) < n_tiles:
            gsd = float(rng.uniform(0.3, 1.0))
            size = int(min(1024, max(128, round(tile_size * gsd_m / gsd))))
            spec = SceneSpec(
                size=size,
                seed=first_seed + i,
                style=STYLES[i % len(STYLES)],
                gsd_m=gsd,
                off_nadir_deg=float(rng.uniform(5.0, 45.0)),
                bands=("rgb", "pan")[(i // len(STYLES)) % 2],
                dtype=("uint8", "uint16")[(i // (2 * len(STYLES))) % 2],
            )
            path = Path(tmp) / f"scene{i}.tif"
            write_geotiff(render_scene(spec), path)
            with RasterSource(path) as src:
                scale = (gsd_m / src.gsd_xy_m[0], gsd_m / src.gsd_xy_m[1])
                for job in plan_tiles(src.width, src.height, tile_size, 0, scale).jobs:
                    out_h, out_w = job.out_shape
                    rgb, valid = src.read(job.rio_window, out_shape=(out_h, out_w))
                    img = np.zeros((1, 3, tile_size, tile_size), dtype=np.float32)
                    img[0, :, :out_h, :out_w] = np.where(valid[None], rgb, 0.0)
                    tiles.append(img)
                    if len(tiles) == n_tiles:
                        break
            i += 1
    return tiles


def dataset_tiles(
    annotations: PathLike, images: PathLike, n_tiles: int = 32, tile: Optional[int] = None
) -> List[np.ndarray]:
    """Up to ``n_tiles`` model inputs ``[1, 3, tile, tile]`` float32 from the tiles of a COCO dataset
    (``mlsbrn prepare`` writes them as the core reads them: 8-bit RGB at the model GSD), evenly spaced.
    With ``tile`` (the exported graph's input side, px) each is placed at the top-left of a zero tile of
    that side, or cropped to it, as the core pads an image's edge tiles."""
    import rasterio

    recs = json.loads(Path(annotations).read_text()).get("images", [])
    if not recs:
        return []
    pick = np.unique(np.linspace(0, len(recs) - 1, min(n_tiles, len(recs))).round().astype(int))
    tiles = []
    for k in pick:
        with rasterio.open(Path(images) / recs[k]["file_name"]) as src:
            arr = src.read((1, 2, 3)).astype(np.float32)
        if tile is not None and arr.shape[1:] != (tile, tile):
            canvas = np.zeros((3, tile, tile), np.float32)
            h, w = min(tile, arr.shape[1]), min(tile, arr.shape[2])
            canvas[:, :h, :w] = arr[:, :h, :w]
            arr = canvas
        tiles.append(arr[None])
    return tiles


class _Reader:
    """The ``CalibrationDataReader`` protocol of onnxruntime over a list of input tiles."""

    def __init__(self, input_name: str, tiles: List[np.ndarray]) -> None:
        self._it: Iterator[np.ndarray] = iter(tiles)
        self._name = input_name

    def get_next(self) -> Optional[dict]:
        t = next(self._it, None)
        return None if t is None else {self._name: t}


def quantize_model(
    float_model: PathLike,
    output: PathLike,
    tiles: List[np.ndarray],
    overwrite: bool = False,
    source: str = "generated tiles",
) -> int:
    """Quantise the float32 export ``float_model`` into ``output`` (atomic), ranges from ``tiles``.

    The contract metadata is kept, with ``architecture.weights_dtype`` and the calibration (``source``:
    what the tiles are) recorded.
    Returns the number of Convs quantised."""
    import onnx
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

    from mlsbrn_geo.contract import INPUT_NAME, METADATA_KEY

    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)  # the quantiser logs advice (pre-processing, shared biases) as warnings
    with tempfile.TemporaryDirectory() as tmp:
        q_path = Path(tmp) / "q.onnx"
        try:
            quantize_static(
                str(float_model),
                str(q_path),
                _Reader(INPUT_NAME, tiles),
                quant_format=QuantFormat.QDQ,
                op_types_to_quantize=["Conv"],
                per_channel=True,
                activation_type=QuantType.QUInt8,
                weight_type=QuantType.QInt8,
                calibrate_method=CalibrationMethod.MinMax,
            )
        finally:
            root.setLevel(level)
        proto = onnx.load(str(q_path))
    dequantized = {n.output[0] for n in proto.graph.node if n.op_type == "DequantizeLinear"}
    n_conv = sum(1 for n in proto.graph.node if n.op_type == "Conv" and n.input[1] in dequantized)
    for p in proto.metadata_props:
        if p.key == METADATA_KEY:
            d = json.loads(p.value)
            arch = dict(d.get("architecture") or {})
            arch["weights_dtype"] = WEIGHTS_DTYPE
            arch["quantization"] = {
                "tool": "onnxruntime.quantization.quantize_static",
                "format": "QDQ",
                "ops": ["Conv"],
                "calibration": f"MinMax on {len(tiles)} {source}",
                "convs": n_conv,
            }
            d["architecture"] = arch
            p.value = json.dumps(d, sort_keys=True)
    from .export import save_checked

    save_checked(proto, output, overwrite, source=str(output))
    return n_conv


__all__ = ["CALIBRATION_FIRST_SEED", "WEIGHTS_DTYPE", "calibration_tiles", "dataset_tiles", "quantize_model"]
