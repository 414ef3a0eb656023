"""Writers: GeoTIFF (+ view tags), GeoPackage truth, BONAI-style COCO JSON, preview PNG, datasets.

Files are written atomically (:func:`mlsbrn_geo.io_atomic.atomic_path`). Tags of the GeoTIFF are in
the ``MLSBRN`` metadata namespace and, with the same names, in the default namespace (see
:data:`TAG_NAMES`). Large scenes render block by block through rasterio windows
(:func:`render_large`), with the ground truth collected once from the scene model.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Dict, Iterable, Iterator, List, Optional, Sequence, Tuple, Union

import cv2
import numpy as np

from .. import __version__
from ..errors import InputError, OutputError
from ..io_atomic import atomic_path, check_writable
from ..progress import CancelToken, ProgressCallback, check, report
from .render import build_model, render_window
from .scene import BuildingTruth, Scene, render_scene, scene_from_model
from .spec import STYLES, UINT16_MAX_VALUE, SceneSpec

PathLike = Union[str, Path]

#: Metadata namespace of the view tags in the GeoTIFF (``src.tags(ns="MLSBRN")``).
TAG_NAMESPACE = "MLSBRN"
#: Tags written to the GeoTIFF (both in :data:`TAG_NAMESPACE` and in the default namespace).
TAG_NAMES = (
    "off_nadir_deg",
    "offset_angle_deg",
    "sensor_azimuth_deg",
    "sun_azimuth_deg",
    "sun_elevation_deg",
    "gsd_m",
    "style",
    "seed",
    "bands",
    "value_max",
    "generator",
)

SCENE_FILES = ("image.tif", "truth.gpkg", "annotations.json", "preview.png")

#: Scenes with more pixels than this are rendered block by block by :func:`write_scene_from_spec`.
IN_MEMORY_MAX_PIXELS = 4096 * 4096


# -------------------------------------------------------------------------------------------------
# metadata
# -------------------------------------------------------------------------------------------------


def scene_tags(scene: Scene) -> Dict[str, str]:
    """The view / sun / GSD tags of a scene as strings (degrees, metres)."""
    spec = scene.spec
    return {
        "off_nadir_deg": f"{scene.view.off_nadir_deg:.6f}",
        "offset_angle_deg": f"{scene.view.offset_angle_deg:.6f}",
        "sensor_azimuth_deg": f"{scene.sensor_azimuth_deg:.6f}",
        "sun_azimuth_deg": f"{scene.sun_azimuth_deg:.6f}",
        "sun_elevation_deg": f"{scene.sun_elevation_deg:.6f}",
        "gsd_m": f"{scene.view.gsd_m:.6f}",
        "style": spec.style,
        "seed": str(int(spec.seed)),
        "bands": spec.bands,
        "value_max": str(UINT16_MAX_VALUE if spec.dtype == "uint16" else 255),
        "generator": f"mlsbrn-geo {__version__} synthetic",
    }


def _profile(scene: Scene, block: int = 512) -> Dict[str, Any]:
    h, w = scene.spec.shape
    count = 1 if scene.spec.bands == "pan" else 3
    prof: Dict[str, Any] = dict(
        driver="GTiff",
        width=w,
        height=h,
        count=count,
        dtype=scene.spec.dtype,
        crs=scene.crs,
        transform=scene.transform,
        compress="deflate",
        predictor=2,
        interleave="pixel",
    )
    if h >= 256 and w >= 256:
        b = min(block, 512)
        prof.update(tiled=True, blockxsize=b, blockysize=b)
    if h * w * count * (2 if scene.spec.dtype == "uint16" else 1) > 3_500_000_000:
        prof["BIGTIFF"] = "YES"
    if count == 3:
        prof["photometric"] = "RGB"
    return prof


def _tag_dataset(dst, scene: Scene) -> None:
    from rasterio.enums import ColorInterp

    tags = scene_tags(scene)
    dst.update_tags(**tags)
    dst.update_tags(ns=TAG_NAMESPACE, **tags)
    if scene.spec.bands == "pan":
        dst.set_band_description(1, "pan")
        dst.colorinterp = [ColorInterp.gray]
    else:
        for i, name in enumerate(("red", "green", "blue"), start=1):
            dst.set_band_description(i, name)
        dst.colorinterp = [ColorInterp.red, ColorInterp.green, ColorInterp.blue]


def write_geotiff(scene: Scene, path: PathLike, overwrite: bool = False) -> Path:
    """Write ``scene.image`` as a tiled, deflate-compressed GeoTIFF with CRS, transform and view tags."""
    import rasterio

    if scene.image is None:
        raise InputError("the scene has no image in memory (rendered by render_large); it is already written")
    with atomic_path(path, overwrite) as tmp:
        with rasterio.open(tmp, "w", **_profile(scene)) as dst:
            dst.write(np.moveaxis(scene.image, -1, 0))
            _tag_dataset(dst, scene)
    return Path(path)


# -------------------------------------------------------------------------------------------------
# GeoPackage truth (map coordinates)
# -------------------------------------------------------------------------------------------------


def _to_map(geoms: List[Any], transform) -> List[Any]:
    import shapely

    t = transform

    def fn(xy: np.ndarray) -> np.ndarray:
        x, y = xy[:, 0], xy[:, 1]
        return np.stack([t.a * x + t.b * y + t.c, t.d * x + t.e * y + t.f], axis=1)

    return list(shapely.transform(np.asarray(geoms, dtype=object), fn))


def write_truth_gpkg(
    buildings: Sequence[BuildingTruth], transform, crs: str, path: PathLike, overwrite: bool = False
) -> Path:
    """Write layers ``buildings`` (footprints) and ``roofs`` in map coordinates (the raster's CRS)."""
    import geopandas as gpd
    from shapely.geometry import Polygon

    attrs = {
        "id": np.array([b.id for b in buildings], dtype=np.int64),
        "height_m": np.array([b.height_m for b in buildings], dtype=np.float64),
        "offset_dx_px": np.array([b.offset_px[0] for b in buildings], dtype=np.float64),
        "offset_dy_px": np.array([b.offset_px[1] for b in buildings], dtype=np.float64),
        "truncated": np.array([b.truncated for b in buildings], dtype=bool),
        "style": [b.style for b in buildings],
        "shape": [b.shape for b in buildings],
        "roof_type": [b.roof_type for b in buildings],
    }
    foot = _to_map([b.footprint for b in buildings], transform) if buildings else []
    roof = _to_map([b.roof for b in buildings], transform) if buildings else []
    with atomic_path(path, overwrite) as tmp:
        for layer, geoms in (("buildings", foot), ("roofs", roof)):
            if geoms:
                gdf = gpd.GeoDataFrame(attrs, geometry=geoms, crs=crs)
            else:  # an empty layer still needs a geometry type: write one dummy and nothing else is possible
                gdf = gpd.GeoDataFrame(
                    {k: v[:0] if isinstance(v, np.ndarray) else [] for k, v in attrs.items()},
                    geometry=gpd.GeoSeries([Polygon()], crs=crs)[:0],
                    crs=crs,
                )
            if layer == "roofs":
                _add_gpkg_layer(gdf, tmp, layer)
            else:
                gdf.to_file(tmp, layer=layer, driver="GPKG")
    return Path(path)


def _add_gpkg_layer(gdf: Any, path: Path, layer: str) -> None:
    """Add ``layer`` to the existing GeoPackage ``path``.

    pyogrio appends a layer with ``mode="a"``. fiona 1.9 (geopandas 0.12 in QGIS's Debian 12 Python)
    fails there ("NULL pointer error", nothing written) but adds a new layer to an existing
    GeoPackage in mode ``"w"``; that is its way, taken only after its own error.
    """
    try:
        gdf.to_file(path, layer=layer, driver="GPKG", mode="a")
    except Exception as exc:
        if not type(exc).__module__.startswith("fiona"):
            raise
        gdf.to_file(path, layer=layer, driver="GPKG", mode="w")


# -------------------------------------------------------------------------------------------------
# COCO (BONAI conventions, pixel coordinates)
# -------------------------------------------------------------------------------------------------

COCO_CATEGORIES = [{"id": 1, "name": "building", "supercategory": "building"}]


def _flat(coords: Iterable[Tuple[float, float]]) -> List[float]:
    pts = list(coords)[:-1]  # shapely rings repeat the first point
    return [round(float(c), 4) for xy in pts for c in xy]


def _xywh(b: Tuple[float, float, float, float]) -> List[float]:
    return [round(b[0], 4), round(b[1], 4), round(b[2] - b[0], 4), round(b[3] - b[1], 4)]


def coco_image(scene: Scene, image_id: int, file_name: str) -> Dict[str, Any]:
    """A COCO ``images`` record with the view extras (gsd_m, off_nadir_deg, offset_angle_deg, sun, style, seed)."""
    h, w = scene.spec.shape
    return {
        "id": int(image_id),
        "file_name": file_name,
        "width": int(w),
        "height": int(h),
        "gsd_m": float(scene.view.gsd_m),
        "off_nadir_deg": float(scene.view.off_nadir_deg),
        "offset_angle_deg": float(scene.view.offset_angle_deg),
        "sensor_azimuth_deg": float(scene.sensor_azimuth_deg),
        "sun_azimuth_deg": float(scene.sun_azimuth_deg),
        "sun_elevation_deg": float(scene.sun_elevation_deg),
        "style": scene.spec.style,
        "seed": int(scene.spec.seed),
        "bands": scene.spec.bands,
        "crs": scene.crs,
        "transform": [float(v) for v in tuple(scene.transform)[:6]],
    }


def coco_annotation(b: BuildingTruth, ann_id: int, image_id: int) -> Dict[str, Any]:
    """A COCO annotation of one building (BONAI fields; the roof is the ``segmentation``)."""
    roof = _flat(b.roof.exterior.coords)
    foot = _flat(b.footprint.exterior.coords)
    return {
        "id": int(ann_id),
        "image_id": int(image_id),
        "category_id": 1,
        "segmentation": [roof],
        "roof_mask": roof,
        "footprint_mask": foot,
        "roof_holes": [_flat(r.coords) for r in b.roof.interiors],
        "footprint_holes": [_flat(r.coords) for r in b.footprint.interiors],
        "bbox": _xywh(b.roof_bbox),
        "roof_bbox": _xywh(b.roof_bbox),
        "footprint_bbox": _xywh(b.footprint_bbox),
        "building_bbox": _xywh(b.building_bbox),
        "offset": [round(b.offset_px[0], 4), round(b.offset_px[1], 4)],
        "building_height": round(float(b.height_m), 4),
        "iscrowd": 0,
        "ignore_flag": 0,
        "area": round(float(b.roof.area), 4),
        "building_id": int(b.id),
        "truncated": bool(b.truncated),
        "shape": b.shape,
        "roof_type": b.roof_type,
    }


class CocoWriter:
    """Streams a COCO JSON file (images and annotations written as they come; bounded memory)."""

    def __init__(
        self, path: PathLike, overwrite: bool = False, info: Optional[Dict[str, Any]] = None
    ) -> None:
        self._ctx = atomic_path(path, overwrite)
        self._tmp = self._ctx.__enter__()
        self._f = open(self._tmp, "w", encoding="utf-8")
        self._images: List[Dict[str, Any]] = []
        self._n_ann = 0
        self._f.write(
            '{"info": ' + json.dumps(info or {"description": "mlsbrn-geo synthetic off-nadir scenes"})
        )
        self._f.write(', "categories": ' + json.dumps(COCO_CATEGORIES) + ', "annotations": [')
        self.path = Path(path)

    def add(self, image: Dict[str, Any], annotations: Iterable[BuildingTruth]) -> None:
        self._images.append(image)
        for b in annotations:
            self._n_ann += 1
            self._f.write(
                (",\n" if self._n_ann > 1 else "\n")
                + json.dumps(coco_annotation(b, self._n_ann, image["id"]))
            )

    def close(self, ok: bool = True) -> None:
        try:
            if ok:
                self._f.write('\n], "images": ' + json.dumps(self._images) + "}\n")
            self._f.close()
        finally:
            if ok:
                self._ctx.__exit__(None, None, None)
            else:
                self._ctx.__exit__(OutputError, OutputError("aborted"), None)

    def __enter__(self) -> CocoWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(ok=exc_type is None)


def write_coco(scene: Scene, path: PathLike, file_name: str = "image.tif", overwrite: bool = False) -> Path:
    """Write one scene as a COCO JSON (image id 1)."""
    with CocoWriter(path, overwrite) as cw:
        cw.add(coco_image(scene, 1, file_name), scene.buildings)
    return Path(path)


# -------------------------------------------------------------------------------------------------
# preview
# -------------------------------------------------------------------------------------------------


def _display8(image: np.ndarray, dtype: str) -> np.ndarray:
    img = image.astype(np.float32)
    if dtype == "uint16":
        img *= 255.0 / UINT16_MAX_VALUE
    img = np.clip(img, 0, 255).astype(np.uint8)
    if img.shape[-1] == 1:
        img = np.repeat(img, 3, axis=-1)
    return img


def draw_preview(
    image8_rgb: np.ndarray, buildings: Sequence[BuildingTruth], scale: float = 1.0
) -> np.ndarray:
    """Image (RGB uint8) with footprints (yellow), roofs (red) and offsets (cyan) drawn; returns BGR."""
    out = np.ascontiguousarray(image8_rgb[..., ::-1])
    sh = 4
    one = 1 << sh

    def fx(coords) -> np.ndarray:
        a = np.asarray(coords, dtype=np.float64) * scale - 0.5
        return np.round(a * one).astype(np.int32)

    for b in buildings:
        for poly, color in ((b.footprint, (0, 230, 255)), (b.roof, (40, 40, 255))):
            rings = [fx(poly.exterior.coords)] + [fx(r.coords) for r in poly.interiors]
            cv2.polylines(out, rings, True, color, 1, cv2.LINE_AA, sh)
        c0 = b.footprint.centroid
        p0 = fx([(c0.x, c0.y)])[0]
        p1 = fx([(c0.x + b.offset_px[0], c0.y + b.offset_px[1])])[0]
        cv2.line(out, (int(p0[0]), int(p0[1])), (int(p1[0]), int(p1[1])), (255, 255, 0), 1, cv2.LINE_AA, sh)
    return out


def write_preview(scene: Scene, path: PathLike, overwrite: bool = False, max_side: int = 2048) -> Path:
    """PNG of the image with footprints and roofs drawn (downscaled to ``max_side``)."""
    img = _display8(scene.image, scene.spec.dtype)
    h, w = img.shape[:2]
    scale = min(1.0, max_side / max(h, w))
    if scale < 1.0:
        img = cv2.resize(img, (max(1, int(w * scale)), max(1, int(h * scale))), interpolation=cv2.INTER_AREA)
    return _write_png(draw_preview(img, scene.buildings, scale), path, overwrite)


def _write_png(bgr: np.ndarray, path: PathLike, overwrite: bool) -> Path:
    with atomic_path(path, overwrite) as tmp:
        if not cv2.imwrite(str(tmp), bgr):
            raise OutputError(f"could not write {path}; check the folder and free space")
    return Path(path)


# -------------------------------------------------------------------------------------------------
# scenes
# -------------------------------------------------------------------------------------------------


def _prepare_dir(out_dir: PathLike, names: Sequence[str], overwrite: bool) -> Path:
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out} is a file; give a folder for the scene outputs")
    out.mkdir(parents=True, exist_ok=True)
    for n in names:
        check_writable(out / n, overwrite)
    return out


def write_scene(scene: Scene, out_dir: PathLike, overwrite: bool = False) -> Dict[str, Path]:
    """Write ``image.tif``, ``truth.gpkg``, ``annotations.json`` and ``preview.png`` into ``out_dir``."""
    out = _prepare_dir(out_dir, SCENE_FILES, overwrite)
    return {
        "image": write_geotiff(scene, out / "image.tif", overwrite),
        "truth": write_truth_gpkg(scene.buildings, scene.transform, scene.crs, out / "truth.gpkg", overwrite),
        "annotations": write_coco(scene, out / "annotations.json", "image.tif", overwrite),
        "preview": write_preview(scene, out / "preview.png", overwrite),
    }


def _blocks(h: int, w: int, block: int) -> Iterator[Tuple[int, int, int, int]]:
    for r in range(0, h, block):
        for c in range(0, w, block):
            yield r, c, min(block, h - r), min(block, w - c)


def render_large(
    spec: SceneSpec,
    path: PathLike,
    block: int = 2048,
    overwrite: bool = False,
    progress: Optional[ProgressCallback] = None,
    cancel: Optional[CancelToken] = None,
    preview_side: int = 0,
) -> Scene:
    """Render ``spec`` block by block into the GeoTIFF ``path`` (bounded memory: one block at a time).

    The returned :class:`Scene` has ``image = None`` (the pixels are in the file) and the full ground
    truth. With ``preview_side > 0``, ``scene.image`` instead holds a decimated copy of the image
    (longest side ``preview_side``) for previews. The blocks render the same scene model; per-pixel
    noise is seeded per block, so the bytes differ from :func:`render_scene` but are deterministic
    for a given ``block``.
    """
    import rasterio
    from rasterio.windows import Window

    if block < 64:
        raise InputError(f"block={block} is too small; give 64 pixels or more")
    model = build_model(spec)
    h, w = model.shape
    scene = scene_from_model(model, None)
    scale = min(1.0, preview_side / max(h, w)) if preview_side > 0 else 0.0
    small = None
    if scale > 0:
        bands = 1 if model.spec.bands == "pan" else 3
        small = np.zeros((max(1, int(h * scale)), max(1, int(w * scale)), bands), dtype=model.spec.dtype)
    blocks = list(_blocks(h, w, block))
    with atomic_path(path, overwrite) as tmp:
        with rasterio.open(tmp, "w", **_profile(scene, block)) as dst:
            _tag_dataset(dst, scene)
            for k, (r, c, bh, bw) in enumerate(blocks):
                check(cancel)
                img, _, _ = render_window(model, (r, c, bh, bw))
                if c + bw >= w:  # end of a block row: later rows start lower, drop what cannot reach them
                    model.release_draws(r + bh - 16)
                dst.write(np.moveaxis(img, -1, 0), window=Window(c, r, bw, bh))
                if small is not None:
                    y0, x0 = int(r * scale), int(c * scale)
                    y1 = min(small.shape[0], int(math.ceil((r + bh) * scale)))
                    x1 = min(small.shape[1], int(math.ceil((c + bw) * scale)))
                    if y1 > y0 and x1 > x0:
                        part = cv2.resize(img, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
                        small[y0:y1, x0:x1] = part.reshape(y1 - y0, x1 - x0, -1)
                del img
                report(progress, k + 1, len(blocks), f"block {k + 1}/{len(blocks)}")
    if small is not None:
        scene.image = small
    return scene


def write_scene_from_spec(
    spec: SceneSpec,
    out_dir: PathLike,
    overwrite: bool = False,
    block: int = 2048,
    progress: Optional[ProgressCallback] = None,
    cancel: Optional[CancelToken] = None,
) -> Dict[str, Path]:
    """Render and write a scene; scenes over :data:`IN_MEMORY_MAX_PIXELS` go through :func:`render_large`."""
    spec = spec.validated()
    out = _prepare_dir(out_dir, SCENE_FILES, overwrite)
    h, w = spec.shape
    if h * w <= IN_MEMORY_MAX_PIXELS:
        report(progress, 0, 2, "render")
        scene = render_scene(spec)
        check(cancel)
        report(progress, 1, 2, "write")
        paths = write_scene(scene, out, overwrite)
        report(progress, 2, 2, "done")
        return paths
    scene = render_large(spec, out / "image.tif", block, overwrite, progress, cancel, preview_side=2048)
    small = scene.image
    scale = small.shape[0] / h
    paths = {
        "image": out / "image.tif",
        "truth": write_truth_gpkg(scene.buildings, scene.transform, scene.crs, out / "truth.gpkg", overwrite),
        "annotations": write_coco(scene, out / "annotations.json", "image.tif", overwrite),
        "preview": _write_png(
            draw_preview(_display8(small, spec.dtype), scene.buildings, scale), out / "preview.png", overwrite
        ),
    }
    return paths


# -------------------------------------------------------------------------------------------------
# tiled datasets
# -------------------------------------------------------------------------------------------------


def _range(rng: np.random.Generator, v: Any) -> float:
    if isinstance(v, (tuple, list)) and len(v) == 2 and not isinstance(v[0], str):
        return float(rng.uniform(float(v[0]), float(v[1])))
    return float(v)


def _choice(rng: np.random.Generator, v: Any) -> Any:
    if isinstance(v, (tuple, list)):
        return v[int(rng.integers(len(v)))]
    return v


def dataset_specs(
    n: int, size: Union[int, Tuple[int, int]] = 1024, seed: int = 0, **spec_ranges: Any
) -> List[SceneSpec]:
    """The specs of a tiled dataset: tile ``i`` draws its parameters from ``spec_ranges``.

    ``spec_ranges`` (all optional): ``style`` (a style or a list; default all of :data:`STYLES`
    except ``"mixed"`` plus ``"mixed"``), ``gsd_m`` and ``off_nadir_deg`` (a value or a (lo, hi)
    range; defaults (0.3, 1.0) and (0, 45)), ``offset_angle_deg``, ``sun_azimuth_deg``,
    ``sun_elevation_deg`` (value, range or ``None`` = random), ``bands``, ``dtype``, ``crs`` (value or list).
    """
    allowed = {
        "style",
        "gsd_m",
        "off_nadir_deg",
        "offset_angle_deg",
        "sun_azimuth_deg",
        "sun_elevation_deg",
        "bands",
        "dtype",
        "crs",
        "clean",
    }
    unknown = set(spec_ranges) - allowed
    if unknown:
        raise InputError(f"unknown dataset option(s) {sorted(unknown)}; use {sorted(allowed)}")
    if n < 1:
        raise InputError(f"n={n}; give at least one tile")
    ranges = {"style": list(STYLES), "gsd_m": (0.3, 1.0), "off_nadir_deg": (0.0, 45.0), **spec_ranges}
    specs = []
    for i in range(n):
        rng = np.random.default_rng([int(seed), i, 0x5EED])
        tile_seed = int(np.random.SeedSequence([int(seed), i]).generate_state(1)[0])
        kw: Dict[str, Any] = {
            "size": size,
            "seed": tile_seed,
            "style": _choice(rng, ranges["style"]),
            "gsd_m": _range(rng, ranges["gsd_m"]),
            "off_nadir_deg": _range(rng, ranges["off_nadir_deg"]),
        }
        for name in ("offset_angle_deg", "sun_azimuth_deg", "sun_elevation_deg"):
            if ranges.get(name) is not None:
                kw[name] = _range(rng, ranges[name])
        for name in ("bands", "dtype", "crs", "clean"):
            if name in ranges:
                kw[name] = _choice(rng, ranges[name])
        specs.append(SceneSpec(**kw).validated())
    return specs


def write_dataset(
    out_dir: PathLike,
    n: int,
    size: Union[int, Tuple[int, int]] = 1024,
    seed: int = 0,
    overwrite: bool = False,
    progress: Optional[ProgressCallback] = None,
    cancel: Optional[CancelToken] = None,
    **spec_ranges: Any,
) -> Dict[str, Path]:
    """Write ``n`` tiles as ``out_dir/images/NNNNNN.tif`` and one COCO ``out_dir/annotations.json``.

    See :func:`dataset_specs` for ``spec_ranges``. Returns the paths of the image folder and the JSON.
    """
    specs = dataset_specs(n, size, seed, **spec_ranges)
    out = _prepare_dir(out_dir, ["annotations.json"], overwrite)
    img_dir = out / "images"
    img_dir.mkdir(exist_ok=True)
    names = [f"{i:06d}.tif" for i in range(n)]
    for name in names:
        check_writable(img_dir / name, overwrite)
    info = {
        "description": "mlsbrn-geo synthetic off-nadir dataset",
        "seed": int(seed),
        "n": int(n),
        "generator": f"mlsbrn-geo {__version__}",
    }
    with CocoWriter(out / "annotations.json", overwrite, info) as cw:
        for i, (spec, name) in enumerate(zip(specs, names)):
            check(cancel)
            scene = render_scene(spec)
            write_geotiff(scene, img_dir / name, overwrite)
            cw.add(coco_image(scene, i + 1, f"images/{name}"), scene.buildings)
            report(progress, i + 1, n, name)
    return {"images": img_dir, "annotations": out / "annotations.json"}
