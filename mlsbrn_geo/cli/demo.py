"""``mlsbrn demo [-o DIR]``: the whole job on the embedded sample scene with the default model."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..io_atomic import OutputTransaction, atomic_path, check_outputs
from ..progress import TqdmProgress
from ..tta import TTA_CHOICES


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "demo",
        help="run reconstruct on the embedded sample scene; write GeoPackage, CityJSON, preview PNG; print metrics",
    )
    p.add_argument(
        "-o", "--out-dir", default="mlsbrn-demo", metavar="DIR", help="output folder (default mlsbrn-demo)"
    )
    p.add_argument("--model", metavar="M.onnx", help="model (default: the embedded default model)")
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    p.add_argument(
        "--tta",
        type=int,
        choices=TTA_CHOICES,
        metavar="N",
        help="test-time copies of each tile (1 = off, 2, 4, 8; default: the model's), as for reconstruct",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def sample_scene() -> Path:
    from ..api import SAMPLE_DIR

    img = SAMPLE_DIR / "image.tif"
    if not img.is_file():
        raise InputError(f"the sample scene is not embedded in this install ({img} missing)")
    return img


def write_preview(
    image: Path, result: Any, path: Path, overwrite: bool = False, max_side: int = 1024
) -> None:
    """PNG of the image with footprints (yellow), roofs (cyan) and heights (m) drawn on it."""
    import cv2
    import rasterio

    from ..raster import RasterSource

    with RasterSource(image) as src, rasterio.open(image) as ds:
        k = max(1.0, max(src.width, src.height) / max_side)
        h, w = int(round(src.height / k)), int(round(src.width / k))
        from rasterio.windows import Window

        rgb, _ = src.read(Window(0, 0, src.width, src.height), out_shape=(h, w))
        inv = ~ds.transform
        crs = ds.crs
    canvas = np.ascontiguousarray(np.clip(rgb, 0, 255).astype(np.uint8).transpose(1, 2, 0)[:, :, ::-1])

    def px(geom):
        g = geom
        xy = np.asarray(g.exterior.coords)
        if crs is not None:
            cols = inv.a * xy[:, 0] + inv.b * xy[:, 1] + inv.c
            rows = inv.d * xy[:, 0] + inv.e * xy[:, 1] + inv.f
            xy = np.column_stack([cols, rows])
        return np.round(xy / k).astype(np.int32)

    b, r = result.buildings, result.roofs
    if crs is not None and b.crs is not None and b.crs != crs:
        b, r = b.to_crs(crs), r.to_crs(crs)
    for g in r.geometry:
        cv2.polylines(canvas, [px(g)], True, (255, 255, 0), 1, cv2.LINE_AA)
    for g, hm in zip(b.geometry, b["height_m"]):
        pts = px(g)
        cv2.polylines(canvas, [pts], True, (0, 255, 255), 1, cv2.LINE_AA)
        c = pts.mean(axis=0).astype(int)
        cv2.putText(
            canvas,
            f"{hm:.0f}",
            (int(c[0]) - 6, int(c[1]) + 4),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.35,
            (255, 255, 255),
            1,
            cv2.LINE_AA,
        )
    with atomic_path(path, overwrite) as tmp:
        ok, buf = cv2.imencode(".png", canvas)
        if not ok:
            raise InputError("could not encode the preview PNG")
        tmp.write_bytes(buf.tobytes())


def run(args: argparse.Namespace) -> int:
    from ..api import load_model, reconstruct
    from ..evaluate import evaluate_files
    from .evaluate import _fmt

    image = sample_scene()
    model = load_model(args.model)  # fails before anything is created when no model is available
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    gpkg, cj, png = out / "buildings.gpkg", out / "buildings.city.json", out / "preview.png"
    check_outputs([gpkg, cj, png], args.overwrite, [image, getattr(model, "path", None)])
    with TqdmProgress("tiles", unit="tile", disable=bool(args.quiet)) as bar:
        res = reconstruct(image, model, tta=args.tta, progress=bar)
    with OutputTransaction(overwrite=args.overwrite):  # the three files, or none
        res.to_gpkg(gpkg, overwrite=args.overwrite)
        rep = res.to_cityjson(cj, overwrite=args.overwrite)
        write_preview(image, res, png, overwrite=args.overwrite)
    print(
        f"{len(res.buildings)} buildings from {image.name} with {res.run['model_name']} "
        f"{res.run['model_version']} (tta {res.run['parameters']['tta']}) -> {gpkg}, {cj}, {png}"
    )
    print(f"CityJSON checks: {rep}")
    truth = image.with_name("truth.gpkg")
    if truth.is_file():
        m = evaluate_files(gpkg, truth)
        s = m["strict"]
        print(
            f"vs truth: F1 {_fmt(s['f1'])}  precision {_fmt(s['precision'])}  recall {_fmt(s['recall'])}  "
            f"height MAE {_fmt(m['height_mae_m'])} m  RMSE {_fmt(m['height_rmse_m'])} m (strict, IoU 0.5)"
        )
    return 0
