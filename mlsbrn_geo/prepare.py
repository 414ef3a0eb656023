"""GIS layers -> a multi-level BONAI-format COCO training dataset (``mlsbrn prepare``).

Input: any GDAL raster (georeferenced) and any OGR polygon layer of footprints (GeoPackage, GeoJSON,
Shapefile, ...) in any CRS, optionally with a height or a storey-count attribute and a layer of roof
polygons. The footprints are reprojected to the image CRS (geopandas / pyproj), invalid geometries are
repaired (``shapely.make_valid``; what cannot be repaired is reported and skipped), and the image is cut
into tiles exactly as inference cuts it (:func:`mlsbrn_geo.tiling.plan_tiles`: ``tile_size`` model
pixels at the model GSD, windows resampled bilinearly by :meth:`RasterSource.read`, the same band choice
and 8-bit stretch, edge tiles padded with zeros). Each tile is written as an 8-bit RGB GeoTIFF that
keeps its georeference (tile pixels -> map), and each building as a COCO annotation in tile pixels
(x right, y down, origin at the top-left corner of the top-left pixel), clipped at the tile edge
(``truncated: true``).

Supervision level per building (MLS-BRN section 3.3; ``../shared/reference/mlsbrn-facts.md``):

* ``OH`` (X^OH): an offset and a height. The offset (roof - footprint, tile px) comes from a matched roof
  polygon of ``roofs`` (the roof's centroid minus the footprint's), or from the height and the image's
  view angles (metadata: sidecar, tags, IMD, DIMAP) by eq. (1), the roof then being the footprint moved
  by the offset. A matched roof without a height gets the height the offset and the view imply.
  With ``offsets_from_image``, a footprint with neither gets the offset found in the image itself
  (:mod:`mlsbrn_geo.roof_search`: the outline moved along the view onto the roof's edges) and the height
  it implies: pseudo-X^OH labels from a footprint layer alone. A footprint whose roof the search cannot
  place is written as an ignore region (``ignore_flag: 1``, its ``bbox`` the box the roof could lie in):
  the trainer neither rewards nor penalises detections there.
* ``H`` (X^H): a height (``height_field`` in metres, or ``levels_field`` x ``storey_m``), no offset.
* ``N`` (X^N): the footprint alone.

The trainer (:class:`mlsbrn_train.data.coco.CocoBuildings`) gives an image the weakest level of its
buildings (a tile with one footprint without a height is X^N: the height loss is per image); the image
record's ``supervision_level`` says which, each annotation's ``supervision_level`` what it supports.

Output folder (written to a temporary folder beside it and renamed when complete)::

    DATASET/images/000001.tif ...   tiles (uint8 RGB GeoTIFF, tile_size x tile_size)
    DATASET/train.json              COCO file of the training tiles
    DATASET/val.json                COCO file of the validation tiles (a strip of the image)
    DATASET/dataset.json            what was done: inputs, options, counts, levels, problems

The validation tiles are a strip along the image's long axis; training tiles that overlap a validation
tile are left out, so no validation building is seen in training.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import socket
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import shapely
from affine import Affine
from shapely import affinity
from shapely.geometry import MultiPolygon, Polygon, box
from shapely.geometry.base import BaseGeometry

from . import __version__, roof_search
from . import view as view_geometry
from .errors import InputError, OutputError
from .progress import CancelToken, ProgressCallback, check, report
from .raster import RasterSource, sidecar_path, write_rgb_geotiff
from .tiling import TileJob, TilePlan, plan_tiles, required_overlap

PathLike = Union[str, "os.PathLike[str]"]

#: Levels, best first.
LEVELS = ("OH", "H", "N")
#: Clipped footprints smaller than this (tile px^2) are dropped (the trainer cannot use them).
MIN_AREA_PX = 4.0
#: A clipped footprint that kept less than this share of its area is ``truncated``.
TRUNCATED_SHARE = 1.0 - 1e-6
DATASET_FILES = ("train.json", "val.json", "dataset.json")


@dataclass
class BuildingRecord:
    """One source footprint in source pixels of the image, with what its attributes support.

    Attributes:
        fid: row number in the footprint layer (0-based).
        footprint: polygon in source pixels (x right, y down).
        height_m: metres, or ``None``.
        offset_src_px: roof - footprint ``(dx, dy)`` in source pixels, or ``None``.
        roof: roof polygon in source pixels (from the roof layer, or the footprint moved by the offset).
        offset_source: ``"roofs"``, ``"view"``, ``"image"`` or ``None``.
        ignore_box_src_px: for a footprint whose roof the image search could not place, the box
            ``(x0, y0, x1, y1)`` (source px) the roof could lie in; the building is an ignore region.
    """

    fid: int
    footprint: Polygon
    height_m: Optional[float] = None
    offset_src_px: Optional[Tuple[float, float]] = None
    roof: Optional[Polygon] = None
    offset_source: Optional[str] = None
    ignore_box_src_px: Optional[Tuple[float, float, float, float]] = None

    @property
    def level(self) -> str:
        if self.ignore_box_src_px is not None:
            return "ignored"
        if self.offset_src_px is not None and self.height_m is not None:
            return "OH"
        return "H" if self.height_m is not None else "N"


@dataclass
class PrepareReport:
    """What :func:`prepare_dataset` wrote (also ``DATASET/dataset.json``)."""

    out: str
    image: str
    footprints: str
    tile_size: int
    gsd_m: float
    overlap_px: int
    tiles_planned: int
    tiles_written: int
    train_tiles: int
    val_tiles: int
    tiles_dropped_overlap_val: int
    features: int
    buildings: int
    annotations: int
    truncated: int
    repaired: int
    skipped_invalid: int
    skipped_not_polygon: int
    outside_image: int
    roofs_matched: int = 0
    roofs_unmatched: int = 0
    offsets_from_image: Optional[Dict[str, int]] = None
    building_levels: Dict[str, int] = field(default_factory=dict)
    tile_levels: Dict[str, Dict[str, int]] = field(default_factory=dict)
    view: Optional[Dict[str, Any]] = None
    height_source: Optional[str] = None
    warnings: List[str] = field(default_factory=list)

    def summary(self) -> str:
        lv = ", ".join(f"{k} {self.building_levels.get(k, 0)}" for k in LEVELS)
        tl = "; ".join(
            f"{s}: " + ", ".join(f"{k} {v}" for k, v in self.tile_levels.get(s, {}).items())
            for s in ("train", "val")
        )
        return (
            f"wrote {self.out}: {self.tiles_written} tiles of {self.tile_size} px at {self.gsd_m:g} m "
            f"({self.train_tiles} train, {self.val_tiles} val), {self.annotations} annotations of "
            f"{self.buildings} buildings ({self.truncated} truncated at tile edges); building levels: {lv}; "
            f"tile levels {tl}; {self.repaired} geometries repaired, {self.skipped_invalid} invalid and "
            f"{self.skipped_not_polygon} non-polygon features skipped, {self.outside_image} outside the image"
            + self._search_summary()
        )

    def _search_summary(self) -> str:
        o = self.offsets_from_image
        if not o:
            return ""
        return (
            f"; roofs found in the image for {o['placed']} of {o['searched']} footprints without an "
            f"offset ({o['ignored']} written as ignore regions)"
        )


# ----------------------------------------------------------------------------------------------------
# vector input
# ----------------------------------------------------------------------------------------------------


def _list_layers(path: str) -> List[str]:
    try:
        import pyogrio

        return [str(r[0]) for r in pyogrio.list_layers(path)]
    except ImportError:  # geopandas 0.12 with fiona (QGIS's Debian 12 Python)
        import fiona

        return list(fiona.listlayers(path))


def read_layer(path: PathLike, layer: Optional[str] = None, what: str = "footprint layer"):
    """Read an OGR vector layer as a GeoDataFrame; one-line :class:`InputError` for the usual problems."""
    import geopandas as gpd

    name = os.fspath(path)
    p = Path(name)
    if not name.startswith("/vsi") and not p.exists():
        raise InputError(f"{what} {p}: no such file")
    try:
        layers = _list_layers(name)
    except Exception as exc:  # pyogrio / fiona raise their own DataSourceError types
        first = str(exc).splitlines()[0][:160] if str(exc) else type(exc).__name__
        raise InputError(
            f"{what} {p} is not a vector file GDAL/OGR can read ({first}); give a GeoPackage, GeoJSON or Shapefile"
        ) from None
    if layer is not None and layer not in layers:
        raise InputError(f"{what} {p} has no layer {layer!r}; its layers are {layers}")
    if layer is None and len(layers) > 1:
        if "buildings" in layers:
            layer = "buildings"
        else:
            raise InputError(f"{what} {p} has {len(layers)} layers {layers}; say which with --layer NAME")
    try:
        gdf = gpd.read_file(name, layer=layer) if layer is not None else gpd.read_file(name)
    except Exception as exc:
        first = str(exc).splitlines()[0][:160] if str(exc) else type(exc).__name__
        raise InputError(f"{what} {p} cannot be read ({first})") from None
    label = f"{p}" + (f" (layer {layer})" if layer else "")
    if len(gdf) == 0:
        raise InputError(f"{what} {label} is empty: it has no features")
    if gdf.crs is None:
        raise InputError(
            f"{what} {label} has no CRS; set it (e.g. ogr2ogr -a_srs EPSG:4326 out.gpkg in.gpkg) and retry"
        )
    return gdf, label


def numeric_field(gdf, name: str, label: str, what: str) -> np.ndarray:
    """Values of field ``name`` as float64 (``nan`` where missing or not a number); errors when the
    field does not exist or holds no number at all."""
    import pandas as pd

    fields = [c for c in gdf.columns if c != gdf.geometry.name]
    if name not in gdf.columns or name == gdf.geometry.name:
        raise InputError(f"{what} {name!r} is not a field of {label}; its fields are {fields}")
    raw = gdf[name]
    vals = pd.to_numeric(raw.astype(str).str.strip().str.replace(",", ".", regex=False), errors="coerce")
    vals = vals.where(raw.notna())
    arr = np.array(vals.to_numpy(dtype=np.float64, na_value=np.nan), dtype=np.float64)
    arr[~np.isfinite(arr)] = np.nan
    if not np.isfinite(arr).any():
        sample = [str(v) for v in raw.head(3).tolist()]
        raise InputError(
            f"{what} {name!r} of {label} holds no numbers (first values {sample}); name another field"
        )
    return arr


def _polygonal(g: Optional[BaseGeometry]) -> Optional[BaseGeometry]:
    """The polygonal part of a geometry (Polygon / MultiPolygon), or ``None``."""
    if g is None or g.is_empty:
        return None
    if isinstance(g, (Polygon, MultiPolygon)):
        return g
    if g.geom_type == "GeometryCollection":
        polys: List[Polygon] = []
        for part in g.geoms:
            p = _polygonal(part)
            if p is not None:
                polys.extend(p.geoms if isinstance(p, MultiPolygon) else [p])
        return MultiPolygon(polys) if len(polys) > 1 else (polys[0] if polys else None)
    return None


@dataclass
class _Clean:
    geoms: List[Optional[BaseGeometry]]
    repaired: int = 0
    invalid: int = 0
    not_polygon: int = 0


def clean_geometries(geoms: Sequence[Optional[BaseGeometry]]) -> _Clean:
    """Repair invalid geometries with ``make_valid``; non-polygonal or unrepairable ones become ``None``."""
    out = _Clean([])
    for g in geoms:
        if g is None or g.is_empty:
            out.invalid += 1
            out.geoms.append(None)
            continue
        if g.geom_type not in ("Polygon", "MultiPolygon"):
            out.not_polygon += 1
            out.geoms.append(None)
            continue
        if not g.is_valid:
            fixed = _polygonal(shapely.make_valid(g))
            if fixed is None or fixed.area <= 0:
                out.invalid += 1
                out.geoms.append(None)
                continue
            out.repaired += 1
            g = fixed
        out.geoms.append(g)
    return out


def _map_to_pixel(geoms: Sequence[BaseGeometry], transform: Affine) -> np.ndarray:
    inv = ~transform
    a, b, c, d, e, f = inv.a, inv.b, inv.c, inv.d, inv.e, inv.f

    def fn(xy: np.ndarray) -> np.ndarray:
        x, y = xy[:, 0], xy[:, 1]
        return np.column_stack([a * x + b * y + c, d * x + e * y + f])

    return shapely.transform(np.asarray(geoms, dtype=object), fn)


def _parts(g: BaseGeometry) -> List[Polygon]:
    if isinstance(g, Polygon):
        return [g] if not g.is_empty else []
    p = _polygonal(g)
    if p is None:
        return []
    return [q for q in (p.geoms if isinstance(p, MultiPolygon) else [p]) if not q.is_empty]


# ----------------------------------------------------------------------------------------------------
# output folder: a temporary folder beside the target, renamed when complete
# ----------------------------------------------------------------------------------------------------


def check_dataset_folder(
    out_dir: PathLike, overwrite: bool, inputs: Sequence[Optional[PathLike]] = ()
) -> Path:
    """The target folder of a dataset, checked before any work: parent writable; target absent, empty,
    or (with ``overwrite``) a dataset an earlier ``prepare`` wrote; no input inside it."""
    out = Path(out_dir)
    if str(out_dir).startswith("/vsi"):
        raise OutputError(f"{out_dir}: datasets are written to local folders only; give a local path")
    target = out.resolve()
    parent = target.parent
    if not parent.is_dir():
        raise OutputError(f"output folder {out.parent} does not exist; create it first")
    if not os.access(parent, os.W_OK):
        raise OutputError(f"output folder {out.parent} is not writable; choose another -o")
    for i in inputs:
        if i is None or str(i).startswith("/vsi"):
            continue
        q = Path(i).resolve()
        if q == target or target in q.parents:
            raise OutputError(f"the input {i} lies in the output folder {out}; choose another -o")
    if out.exists() or out.is_symlink():
        if not out.is_dir() or out.is_symlink():
            raise OutputError(f"{out} exists and is not a folder; give a new folder name with -o")
        if any(out.iterdir()):
            if not overwrite:
                raise OutputError(f"{out} exists and is not empty; pass --overwrite to replace it")
            if not (out / "dataset.json").is_file():
                raise OutputError(
                    f"{out} is not a dataset written by mlsbrn prepare (no dataset.json): it is not replaced "
                    "even with --overwrite; choose another -o"
                )
    return out


_HOST = re.sub(r"[^A-Za-z0-9]", "", socket.gethostname())[:24] or "host"
_TEMP_RE = re.compile(
    r"^\.(?P<name>.+)\.mlsbrn-prepare-(?P<host>[A-Za-z0-9]+)-(?P<pid>\d+)-[0-9a-f]{8}\.(part|old)$"
)


def _temp_folder(out: Path, kind: str = "part") -> Path:
    """``.NAME.mlsbrn-prepare-HOST-PID-TOKEN.KIND`` beside ``out``."""
    tag = f"mlsbrn-prepare-{_HOST}-{os.getpid()}-{uuid.uuid4().hex[:8]}.{kind}"
    return out.resolve().parent / f".{out.name}.{tag}"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True
    return True


def clean_stale_folders(parent: Path) -> List[Path]:
    """Remove the temporary dataset folders that killed runs of this host left in ``parent``.

    Only names of the pattern of :func:`_temp_folder` whose process no longer runs are touched; an old
    dataset moved aside by such a run is put back when its target is missing."""
    gone: List[Path] = []
    try:
        names = os.listdir(parent)
    except OSError:
        return gone
    for name in names:
        m = _TEMP_RE.match(name)
        if not m or m["host"] != _HOST or int(m["pid"]) == os.getpid() or _pid_alive(int(m["pid"])):
            continue
        p = parent / name
        if not p.is_dir() or p.is_symlink():
            continue
        target = parent / m["name"]
        if name.endswith(".old") and not target.exists():
            os.rename(p, target)
        else:
            shutil.rmtree(p, ignore_errors=True)
        gone.append(p)
    return gone


def _place_folder(tmp: Path, out: Path) -> None:
    """Rename ``tmp`` onto ``out``; an existing ``out`` is kept aside until the new one is in place."""
    target = out.resolve().parent / out.name
    old: Optional[Path] = None
    if target.exists():
        old = _temp_folder(out, "old")
        os.rename(target, old)
    try:
        os.rename(tmp, target)
    except BaseException:
        if old is not None:
            os.rename(old, target)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


# ----------------------------------------------------------------------------------------------------
# annotations
# ----------------------------------------------------------------------------------------------------


def _flat(coords) -> List[float]:
    return [round(float(v), 3) for xy in coords for v in tuple(xy)[:2]]


def _xywh(g: BaseGeometry) -> List[float]:
    x0, y0, x1, y1 = g.bounds
    return [round(x0, 3), round(y0, 3), round(x1 - x0, 3), round(y1 - y0, 3)]


def _largest(g: BaseGeometry) -> Optional[Polygon]:
    parts = _parts(g)
    return max(parts, key=lambda p: p.area) if parts else None


def _to_tile(g: BaseGeometry, job: TileJob) -> BaseGeometry:
    x0, y0 = job.window[0], job.window[1]
    sx, sy = job.scale

    def fn(xy: np.ndarray) -> np.ndarray:
        return np.column_stack([(xy[:, 0] - x0) / sx, (xy[:, 1] - y0) / sy])

    return shapely.transform(g, fn)


def tile_transform(source_transform: Affine, job: TileJob) -> Affine:
    """Tile pixels -> map coordinates: the source transform after the window offset and the resampling."""
    t = source_transform
    x0, y0 = job.window[0], job.window[1]
    sx, sy = job.scale
    return Affine(
        t.a * sx, t.b * sy, t.a * x0 + t.b * y0 + t.c, t.d * sx, t.e * sy, t.d * x0 + t.e * y0 + t.f
    )


def _annotation(
    b: BuildingRecord, job: TileJob, ann_id: int, image_id: int, clip: Polygon
) -> Optional[Dict[str, Any]]:
    full = _to_tile(b.footprint, job)
    cut = full.intersection(clip)
    foot = _largest(cut) if not cut.is_empty else None
    if foot is None or foot.area < MIN_AREA_PX:
        return None
    truncated = cut.area < full.area * TRUNCATED_SHARE
    fflat = _flat(foot.exterior.coords)
    if b.ignore_box_src_px is not None:
        return _ignore_annotation(b, job, ann_id, image_id, clip, foot, fflat, bool(truncated))
    ann: Dict[str, Any] = {
        "id": ann_id,
        "image_id": image_id,
        "category_id": 1,
        "segmentation": [fflat],
        "footprint_mask": fflat,
        "footprint_holes": [_flat(r.coords) for r in foot.interiors],
        "bbox": _xywh(foot),
        "footprint_bbox": _xywh(foot),
        "area": round(float(foot.area), 3),
        "iscrowd": 0,
        "ignore_flag": 0,
        "truncated": bool(truncated),
        "source_fid": int(b.fid),
        "supervision_level": b.level,
    }
    if b.height_m is not None:
        ann["building_height"] = round(float(b.height_m), 4)
    if b.level == "OH":
        sx, sy = job.scale
        dx, dy = b.offset_src_px  # type: ignore[misc]
        off = (dx / sx, dy / sy)
        roof_src = b.roof if b.roof is not None else affinity.translate(b.footprint, dx, dy)
        roof_tile = _to_tile(roof_src, job)
        roof_cut = roof_tile.intersection(clip)
        roof = _largest(roof_cut) if not roof_cut.is_empty else None
        outside = roof is None or roof.area < 1.0
        if outside:  # the roof lies beyond the tile edge: kept unclipped, so the building keeps its offset
            roof = _largest(roof_tile)
        rflat = _flat(roof.exterior.coords)  # type: ignore[union-attr]
        bx0, by0, bx1, by1 = foot.union(roof).bounds
        ann.update(
            segmentation=[rflat],
            roof_mask=rflat,
            roof_holes=[_flat(r.coords) for r in roof.interiors],  # type: ignore[union-attr]
            bbox=_xywh(roof),
            roof_bbox=_xywh(roof),
            building_bbox=[round(bx0, 3), round(by0, 3), round(bx1 - bx0, 3), round(by1 - by0, 3)],
            offset=[round(off[0], 4), round(off[1], 4)],
            offset_source=b.offset_source,
            roof_outside_tile=bool(outside),
            area=round(float(roof.area), 3),  # type: ignore[union-attr]
        )
    return ann


def _ignore_annotation(
    b: BuildingRecord, job: TileJob, ann_id: int, image_id: int, clip: Polygon, foot: Polygon,
    fflat: List[float], truncated: bool,
) -> Dict[str, Any]:  # fmt: skip
    """An ignore region: a footprint whose roof could not be placed; ``bbox`` the box, clipped to the
    tile, where its roof may lie (the trainer ignores detections there)."""
    region = _to_tile(box(*b.ignore_box_src_px), job).intersection(clip)  # type: ignore[misc]
    return {
        "id": ann_id,
        "image_id": image_id,
        "category_id": 1,
        "segmentation": [fflat],
        "footprint_mask": fflat,
        "bbox": _xywh(region if not region.is_empty else foot),
        "footprint_bbox": _xywh(foot),
        "area": round(float(foot.area), 3),
        "iscrowd": 0,
        "ignore_flag": 1,
        "truncated": truncated,
        "source_fid": int(b.fid),
        "supervision_level": "ignored",
    }


def _image_level(anns: Sequence[Dict[str, Any]]) -> str:
    """The level the trainer gives the image: the weakest of its annotations (ignore regions aside)."""
    anns = [a for a in anns if not a.get("ignore_flag")]
    if not anns:
        return "OH"
    if all(a.get("offset") is not None for a in anns):
        return "OH"
    return "H" if all(a.get("building_height") is not None for a in anns) else "N"


def _downgrade(anns: List[Dict[str, Any]], level: str) -> None:
    """Drop what the trainer would ignore in an image of ``level`` (offsets in X^H, heights in X^N)."""
    for a in anns:
        if level in ("H", "N") and a.get("offset") is not None:
            for k in (
                "offset",
                "roof_mask",
                "roof_holes",
                "roof_bbox",
                "building_bbox",
                "offset_source",
                "roof_outside_tile",
            ):
                a.pop(k, None)
            a["segmentation"] = [a["footprint_mask"]]
            a["bbox"] = a["footprint_bbox"]
        if level == "N":
            a.pop("building_height", None)


# ----------------------------------------------------------------------------------------------------
# the dataset
# ----------------------------------------------------------------------------------------------------


def _model_defaults(model: Optional[PathLike]) -> Tuple[int, float, int, str]:
    """(training tile size, GSD m, max_building_px, label) from a model's metadata (default model if None)."""
    from .api import default_model_path
    from .model import OnnxModel

    path = Path(model) if model is not None else default_model_path()
    meta = OnnxModel(path, threads=1).metadata
    tr = meta.training if isinstance(meta.training, dict) else {}
    tile = int(tr.get("tile_size") or meta.tile_size)
    return tile, float(meta.gsd_m), int(meta.max_building_px), f"{meta.model_name} {meta.model_version}"


def _val_split(jobs: List[TileJob], fraction: float, width: int, height: int) -> Tuple[set, set]:
    """Validation tiles: a strip at the end of the image's long axis holding about ``fraction`` of the
    tiles; training tiles: the others that do not overlap a validation tile."""
    n = len(jobs)
    if fraction <= 0 or n == 0:
        return set(range(n)), set()
    axis = 0 if width >= height else 1
    order = sorted(range(n), key=lambda i: (jobs[i].window[axis], jobs[i].window[1 - axis]))
    k = max(1, int(round(fraction * n)))
    starts = sorted({jobs[i].window[axis] for i in order})
    val: set = set()
    for s in reversed(starts):  # whole strips, from the end of the axis
        val |= {i for i in range(n) if jobs[i].window[axis] == s}
        if len(val) >= k:
            break

    def overlaps(a: TileJob, b: TileJob) -> bool:
        ax, ay, aw, ah = a.window
        bx, by, bw, bh = b.window
        return ax < bx + bw and bx < ax + aw and ay < by + bh and by < ay + ah

    train = {i for i in range(n) if i not in val and not any(overlaps(jobs[i], jobs[j]) for j in val)}
    return train, val


def _write_tile(path: Path, rgb: np.ndarray, crs: Any, transform: Affine) -> None:
    write_rgb_geotiff(path, rgb, crs, transform, compress="deflate")


def _check_prepare_values(
    height_field: Optional[str], levels_field: Optional[str], storey_m: float, val_fraction: float
) -> None:
    if height_field is not None and levels_field is not None:
        raise InputError("give either a height field or a levels field, not both")
    if not (isinstance(storey_m, (int, float)) and math.isfinite(storey_m) and 0 < storey_m <= 20):
        raise InputError(f"storey height {storey_m} m: give a number in (0, 20]")
    if not (math.isfinite(val_fraction) and 0 <= val_fraction <= 0.5):
        raise InputError(f"validation fraction {val_fraction}: give a number in [0, 0.5]")


def _tiling(
    model: Optional[PathLike], tile_size: Optional[int], gsd_m: Optional[float], overlap_px: Optional[int]
) -> Tuple[int, float, int, str]:
    """Tile size (px), GSD (m), overlap (model px) and where they come from (the model or the options)."""
    if tile_size is None or gsd_m is None or overlap_px is None:
        m_tile, m_gsd, m_max, model_label = _model_defaults(model)
    else:
        m_tile, m_gsd, m_max, model_label = tile_size, gsd_m, overlap_px, "options"
    tile = int(tile_size or m_tile)
    gsd = float(gsd_m or m_gsd)
    if tile < 32 or tile % 32:
        raise InputError(f"tile size {tile}: give a multiple of 32 (e.g. 256)")
    if not (math.isfinite(gsd) and 0 < gsd < 100):
        raise InputError(f"GSD {gsd} m: give a positive number of metres per pixel")
    return tile, gsd, required_overlap(m_max, tile, overlap_px), model_label


def _heights(
    gdf: Any, label: str, height_field: Optional[str], levels_field: Optional[str], storey_m: float
) -> Tuple[Optional[np.ndarray], Optional[str], List[str]]:
    """Heights in metres per feature (NaN: none; ``None`` without a field), their source, warnings."""
    heights = None
    height_source = None
    if height_field is not None:
        heights = numeric_field(gdf, height_field, label, "height field")
        height_source = f"field {height_field} (m)"
    elif levels_field is not None:
        heights = numeric_field(gdf, levels_field, label, "levels field") * float(storey_m)
        height_source = f"field {levels_field} x {storey_m:g} m"
    warnings: List[str] = []
    if heights is not None:
        heights = np.where(heights > 0, heights, np.nan)
        missing = int(np.isnan(heights).sum())
        if missing:
            warnings.append(
                f"{missing} of {len(heights)} features have no usable {height_field or levels_field} "
                "(missing, not a number or not positive): no height"
            )
    return heights, height_source, warnings


def _building_records(
    gdf: Any, label: str, heights: Optional[np.ndarray], src: RasterSource, image: PathLike
) -> Tuple[Any, List[BuildingRecord], int]:
    """The cleaned geometries, one record per footprint part inside the image (source pixels), and the
    number of footprints outside it; :class:`InputError` when none overlaps the image."""
    clean = clean_geometries(list(gdf.geometry))
    try:
        gdf_img = gdf.set_geometry(clean.geoms, crs=gdf.crs).to_crs(src.crs)
    except Exception as exc:
        raise InputError(f"{label} cannot be reprojected to the image CRS ({str(exc)[:120]})") from None
    px = _map_to_pixel([g if g is not None else Polygon() for g in gdf_img.geometry], src.transform)
    frame = box(0, 0, src.width, src.height)
    records: List[BuildingRecord] = []
    outside = 0
    for i, g in enumerate(px):
        if g is None or g.is_empty or clean.geoms[i] is None:
            continue
        if not g.intersects(frame):
            outside += 1
            continue
        for part in _parts(g):  # each part of a multi-polygon is a building of its own
            h = float(heights[i]) if heights is not None and np.isfinite(heights[i]) else None
            records.append(BuildingRecord(fid=i, footprint=part, height_m=h))
    if not records:
        b = gdf_img.total_bounds if len(gdf_img) else None
        bounds = src.ds.bounds
        raise InputError(
            f"no footprint of {label} overlaps {image} (layer bounds in the image CRS "
            f"{_fmt_bounds(b)}, image bounds {_fmt_bounds(bounds)}); check that both cover the same area"
        )
    return clean, records, outside


def _tiles_with_buildings(
    src: RasterSource, records: List[BuildingRecord], tile: int, overlap: int, gsd: float
) -> Tuple[TilePlan, List[TileJob], Dict[int, List[int]]]:
    """The tile plan at ``gsd`` and the tiles that hold a building, with the records each holds."""
    scale = (gsd / src.gsd_xy_m[0], gsd / src.gsd_xy_m[1])
    if max(scale) > 64 or min(scale) < 1 / 64:
        raise InputError(
            f"the image GSD ({src.gsd_m:.3g} m) and the model GSD ({gsd:g} m) differ by more than 64x; "
            "check the image's georeference"
        )
    plan = plan_tiles(src.width, src.height, tile, overlap, scale)
    tree = shapely.STRtree([r.footprint for r in records])
    jobs: List[TileJob] = []
    members: Dict[int, List[int]] = {}
    for job in plan:
        x0, y0, w, h = job.window
        hits = tree.query(box(x0, y0, x0 + w, y0 + h), predicate="intersects")
        if len(hits):
            members[len(jobs)] = sorted(int(k) for k in hits)
            jobs.append(job)
    return plan, jobs, members


@dataclass
class _Buildings:
    """The footprint layer read against the image: its records and what was counted on the way."""

    label: str
    features: int
    clean: Any
    records: List[BuildingRecord]
    outside: int
    view: Any
    height_source: Optional[str]
    warnings: List[str]
    roofs_matched: int = 0
    roofs_unmatched: int = 0
    image_search: Optional[Dict[str, int]] = None


def _read_buildings(
    src: RasterSource,
    image: PathLike,
    footprints: PathLike,
    layer: Optional[str],
    height_spec: Tuple[Optional[str], Optional[str], float],
    roof_spec: Tuple[Optional[PathLike], Optional[str]],
    use_view: bool,
    offsets_from_image: bool = False,
    progress: Optional[ProgressCallback] = None,
    cancel: Optional[CancelToken] = None,
) -> _Buildings:
    """Footprints (source pixels) with heights (``height_spec``: height field, levels field, storey
    metres) and offsets from the roof layer (``roof_spec``: file, layer), the image's view, and with
    ``offsets_from_image`` the image itself."""
    gdf, label = read_layer(footprints, layer)
    heights, height_source, warnings = _heights(gdf, label, *height_spec)
    clean, records, outside = _building_records(gdf, label, heights, src, image)
    view = src.view_metadata()
    if offsets_from_image and not view.complete:
        raise InputError(
            f"--offsets-from-image needs the view angles of {image} (off-nadir and sensor azimuth or "
            "offset angle) and none were found; add IMAGE.view.json with off_nadir_deg and "
            "sensor_azimuth_deg, or keep the image's IMD / DIMAP metadata beside it"
        )
    found = _Buildings(label, len(gdf), clean, records, outside, view, height_source, warnings)
    roofs, roofs_layer = roof_spec
    if roofs is not None:
        found.roofs_matched, found.roofs_unmatched = _match_roofs(
            records, roofs, roofs_layer, src, view.off_nadir_deg
        )
    if use_view and view.complete:
        _offsets_from_view(records, src, view)
    if offsets_from_image:
        found.image_search = _offsets_from_image(records, src, view, progress, cancel)
    elif heights is not None and not view.complete:
        warnings.append(
            "the image has no view angles (IMAGE.view.json, tags, IMD or DIMAP): buildings with heights "
            "are X^H, not X^OH"
        )
    return found


def _report(
    out: Path, image: PathLike, found: _Buildings, tiling: Dict[str, Any], rep: Dict[str, Any], dropped: int
) -> PrepareReport:
    """The report of a written dataset (``tiling``: tile_size, gsd_m, overlap_px, tiles_planned)."""
    records = found.records
    return PrepareReport(
        out=str(out),
        image=str(image),
        footprints=found.label,
        **tiling,
        tiles_written=rep["written"],
        train_tiles=rep["train"],
        val_tiles=rep["val"],
        tiles_dropped_overlap_val=dropped,
        features=found.features,
        buildings=len(records),
        annotations=rep["annotations"],
        truncated=rep["truncated"],
        repaired=found.clean.repaired,
        skipped_invalid=found.clean.invalid,
        skipped_not_polygon=found.clean.not_polygon,
        outside_image=found.outside,
        roofs_matched=found.roofs_matched,
        roofs_unmatched=found.roofs_unmatched,
        offsets_from_image=found.image_search,
        building_levels={k: sum(r.level == k for r in records) for k in LEVELS},
        tile_levels=rep["tile_levels"],
        view=asdict(found.view) if found.view.complete else None,
        height_source=found.height_source,
        warnings=found.warnings,
    )


def _checked_split(jobs: List[TileJob], val_fraction: float, src: RasterSource, tile: int) -> Tuple[set, set]:
    """:func:`_val_split`, with an error when a validation share leaves one side empty."""
    train_ids, val_ids = _val_split(jobs, val_fraction, src.width, src.height)
    if val_fraction > 0 and (not train_ids or not val_ids):
        raise InputError(
            f"the footprints cover {len(jobs)} tile(s) of {tile} px, too few for a validation strip and "
            "training tiles beside it; pass --val-fraction 0, a smaller --tile-size, or a larger area"
        )
    return train_ids, val_ids


def prepare_dataset(
    image: PathLike,
    footprints: PathLike,
    out_dir: PathLike,
    *,
    layer: Optional[str] = None,
    height_field: Optional[str] = None,
    levels_field: Optional[str] = None,
    storey_m: float = 3.0,
    roofs: Optional[PathLike] = None,
    roofs_layer: Optional[str] = None,
    val_fraction: float = 0.1,
    model: Optional[PathLike] = None,
    tile_size: Optional[int] = None,
    gsd_m: Optional[float] = None,
    overlap_px: Optional[int] = None,
    bands: Optional[Sequence[int]] = None,
    use_view: bool = True,
    offsets_from_image: bool = False,
    overwrite: bool = False,
    progress: Optional[ProgressCallback] = None,
    cancel: Optional[CancelToken] = None,
) -> PrepareReport:
    """Cut ``image`` and its footprint layer into a BONAI-format COCO dataset in ``out_dir``.

    Args:
        image: any GDAL raster with a CRS and a geotransform.
        footprints: an OGR polygon layer (any CRS; reprojected to the image's); ``layer`` names the layer
            of a multi-layer file (default: ``buildings`` or the only one).
        height_field: a numeric field of heights in metres; or ``levels_field``: storeys, times
            ``storey_m`` metres. Missing, non-numeric or non-positive values: no height (X^N).
        roofs: an optional layer of roof polygons (``roofs_layer``); each roof goes to the footprint it
            overlaps most, and gives it an offset (X^OH).
        val_fraction: share of the tiles in the validation strip (0..0.5).
        model: the model whose tiling is used (default: the embedded default model): its training tile
            size, GSD and ``max_building_px``; ``tile_size`` (px), ``gsd_m`` (m) and ``overlap_px``
            (model px) override them.
        bands: 1-based band numbers as in ``reconstruct``.
        use_view: derive offsets from heights and the image's view angles (X^OH) when these are known.
        offsets_from_image: roofs of footprints without an offset found in the image along the view
            (:mod:`mlsbrn_geo.roof_search`): pseudo X^OH; unplaced ones become ignore regions.
        progress, cancel: called / checked once per tile.

    Returns a :class:`PrepareReport`. Nothing is left in ``out_dir`` unless the whole dataset is written.
    """
    _check_prepare_values(height_field, levels_field, storey_m, val_fraction)
    out = check_dataset_folder(out_dir, overwrite, [image, sidecar_path(image), footprints, roofs, model])
    tile, gsd, overlap, model_label = _tiling(model, tile_size, gsd_m, overlap_px)

    with RasterSource(image, bands=bands) as src:
        if src.crs is None:  # pragma: no cover - RasterSource refuses it already
            raise InputError(f"{image} has no CRS / georeference; georeference it first")
        heights = (height_field, levels_field, storey_m)
        found = _read_buildings(
            src, image, footprints, layer, heights, (roofs, roofs_layer), use_view, offsets_from_image,
            progress, cancel,
        )  # fmt: skip
        plan, jobs, members = _tiles_with_buildings(src, found.records, tile, overlap, gsd)
        train_ids, val_ids = _checked_split(jobs, val_fraction, src, tile)
        clean_stale_folders(out.resolve().parent)
        tmp = _temp_folder(out)
        tmp.mkdir()
        try:
            rep = _write(
                tmp, src, jobs, members, found.records, train_ids, val_ids, tile, found.view, progress, cancel
            )
            check(cancel)
            tiling = {"tile_size": tile, "gsd_m": gsd, "overlap_px": overlap, "tiles_planned": len(plan)}
            dropped = len(jobs) - len(train_ids) - len(val_ids)
            result = _report(out, image, found, tiling, rep, dropped)
            doc = {"generator": f"mlsbrn-geo {__version__} prepare", "tiling_from": model_label}
            (tmp / "dataset.json").write_text(json.dumps({**doc, **asdict(result)}, indent=2))
            _place_folder(tmp, out)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    return result


def _fmt_bounds(b: Any) -> str:
    if b is None:
        return "(none)"
    return "(" + ", ".join(f"{float(v):.6g}" for v in tuple(b)[:4]) + ")"


def _match_roofs(
    records: List[BuildingRecord],
    roofs: PathLike,
    roofs_layer: Optional[str],
    src: RasterSource,
    off_nadir: Optional[float],
) -> Tuple[int, int]:
    """Give each footprint the roof polygon it overlaps most; offset = roof centroid - footprint centroid."""
    rgdf, rlabel = read_layer(roofs, roofs_layer, "roof layer")
    rclean = clean_geometries(list(rgdf.geometry))
    try:
        rimg = rgdf.set_geometry(rclean.geoms, crs=rgdf.crs).to_crs(src.crs)
    except Exception as exc:
        raise InputError(f"{rlabel} cannot be reprojected to the image CRS ({str(exc)[:120]})") from None
    rpx = [
        g for g in _map_to_pixel([g if g is not None else Polygon() for g in rimg.geometry], src.transform)
    ]
    roofs_px = [_largest(g) for g in rpx if g is not None and not g.is_empty]
    roofs_px = [r for r in roofs_px if r is not None]
    tree = shapely.STRtree([r.footprint for r in records])
    best: Dict[int, Tuple[float, Polygon]] = {}
    unmatched = 0
    for roof in roofs_px:
        hits = tree.query(roof, predicate="intersects")
        if not len(hits):
            unmatched += 1
            continue
        areas = [records[int(k)].footprint.intersection(roof).area for k in hits]
        k = int(hits[int(np.argmax(areas))])
        a = float(max(areas))
        if k not in best or a > best[k][0]:
            if k in best:
                unmatched += 1
            best[k] = (a, roof)
        else:
            unmatched += 1
    tan = math.tan(math.radians(off_nadir)) if off_nadir is not None else 0.0
    for k, (_, roof) in best.items():
        r = records[k]
        fc, rc = r.footprint.centroid, roof.centroid
        r.offset_src_px = (rc.x - fc.x, rc.y - fc.y)
        r.roof = roof
        r.offset_source = "roofs"
        if r.height_m is None and tan > 1e-6:  # the height the offset implies (eq. 1)
            east_north = view_geometry.pixel_vector_to_map(np.array(r.offset_src_px), src.metric_transform)
            r.height_m = float(np.hypot(*east_north) / tan)
    return len(best), unmatched


def _offset_per_m(src: RasterSource, view) -> np.ndarray:
    """Roof - footprint ``(dx, dy)`` source px for 1 m of height, from the image's view angles (eq. 1)."""
    if view.sensor_azimuth_deg is not None:
        v = view_geometry.offset_from_view(
            1.0, view.off_nadir_deg, view.sensor_azimuth_deg, src.metric_transform
        )
    else:
        v = view_geometry.offset_from_height(1.0, src.gsd_m, view.off_nadir_deg, view.offset_angle_deg)
    return np.asarray(v, np.float64).reshape(2)


def _offsets_from_view(records: List[BuildingRecord], src: RasterSource, view) -> None:
    """Offsets (source px) of buildings with a height and no roof, from the image's view angles (eq. 1)."""
    per_m = _offset_per_m(src, view)
    for r in records:
        if r.height_m is None or r.offset_src_px is not None:
            continue
        r.offset_src_px = (float(per_m[0] * r.height_m), float(per_m[1] * r.height_m))
        r.offset_source = "view"


#: Unplaced roofs are ignored over the footprint moved up to this quantile of the placed heights.
IGNORE_HEIGHT_QUANTILE = 0.95


def _offsets_from_image(
    records: List[BuildingRecord],
    src: RasterSource,
    view,
    progress: Optional[ProgressCallback],
    cancel: Optional[CancelToken],
) -> Dict[str, int]:
    """Offsets of buildings that have none, found in the image (:func:`roof_search.search_roofs`), and
    the heights they imply where the layer gives none. A footprint whose roof the search cannot place
    becomes an ignore region: the footprint box moved over the heights placed roofs have."""
    todo = [r for r in records if r.offset_src_px is None]
    per_m = _offset_per_m(src, view)
    if not float(np.hypot(*per_m)) > 1e-6:
        raise InputError(
            f"the image's off-nadir angle is {view.off_nadir_deg:g} deg: roofs are not displaced, so there "
            "is no offset to find; leave out --offsets-from-image"
        )
    fits = roof_search.search_roofs(src, [r.footprint for r in todo], per_m, progress=progress, cancel=cancel)
    placed = [f.height_m for f in fits if f.kept]
    top = float(np.quantile(placed, IGNORE_HEIGHT_QUANTILE)) if placed else roof_search.HEIGHT_RANGE_M[1]
    for r, f in zip(todo, fits):
        if f.kept:
            r.offset_src_px = f.offset_px
            r.offset_source = "image"
            if r.height_m is None:
                r.height_m = round(f.height_m, 2)
            continue
        x0, y0, x1, y1 = r.footprint.bounds
        dx, dy = per_m * top
        r.ignore_box_src_px = (x0 + min(dx, 0.0), y0 + min(dy, 0.0), x1 + max(dx, 0.0), y1 + max(dy, 0.0))
    return {"searched": len(todo), "placed": len(placed), "ignored": len(todo) - len(placed)}


def _tile_view(view, src: RasterSource, job: TileJob) -> Dict[str, float]:
    """Image angles of a tile (tile axes: the source axes scaled by the resampling, not rotated)."""
    if view.sensor_azimuth_deg is not None:
        phi = float(
            view_geometry.offset_angle_from_sensor_azimuth(view.sensor_azimuth_deg, src.metric_transform)
        )
    else:
        phi = float(view.offset_angle_deg)
    c, s = math.cos(math.radians(phi)), math.sin(math.radians(phi))
    phi_tile = float(view_geometry.offset_angle_deg(np.array([c / job.scale[0], s / job.scale[1]])))
    return {"off_nadir_deg": round(float(view.off_nadir_deg), 6), "offset_angle_deg": round(phi_tile, 6)}


def _empty_coco() -> Dict[str, Dict[str, Any]]:
    """The train and val COCO documents before any tile."""
    return {
        s: {
            "info": {"description": f"mlsbrn prepare: {s} tiles", "generator": f"mlsbrn-geo {__version__}"},
            "categories": [{"id": 1, "name": "building", "supercategory": "building"}],
            "images": [],
            "annotations": [],
        }
        for s in ("train", "val")
    }


def _image_record(
    image_id: int, name: str, src: RasterSource, job: TileJob, tile: int, tt: Any, level: str, split: str
) -> Dict[str, Any]:
    """The COCO image entry of one written tile (``tt``: the tile's geotransform)."""
    out_h, out_w = job.out_shape
    return {
        "id": image_id,
        "file_name": f"images/{name}",
        "width": tile,
        "height": tile,
        # metres per tile pixel: the source's metric pixel size times the resampling
        "gsd_m": round(float(np.sqrt(src.gsd_xy_m[0] * job.scale[0] * src.gsd_xy_m[1] * job.scale[1])), 6),
        "window": list(job.window),
        "valid_shape": [out_h, out_w],
        "crs": src.crs.to_string(),
        "transform": [float(v) for v in tuple(tt)[:6]],
        "supervision_level": level,
        "split": split,
    }


def _write(
    tmp: Path,
    src: RasterSource,
    jobs: List[TileJob],
    members: Dict[int, List[int]],
    records: List[BuildingRecord],
    train_ids: set,
    val_ids: set,
    tile: int,
    view,
    progress: Optional[ProgressCallback],
    cancel: Optional[CancelToken],
) -> Dict[str, Any]:
    img_dir = tmp / "images"
    img_dir.mkdir()
    coco = _empty_coco()
    todo = sorted(train_ids | val_ids)
    n_ann = written = truncated = 0
    levels: Dict[str, Dict[str, int]] = {"train": {}, "val": {}}
    report(progress, 0, len(todo), "tiles")
    for k, j in enumerate(todo):
        check(cancel)
        job = jobs[j]
        out_h, out_w = job.out_shape
        rgb, valid = src.read(job.rio_window, out_shape=(out_h, out_w))
        if not valid.any():
            report(progress, k + 1, len(todo), "no valid pixels")
            continue
        img = np.zeros((3, tile, tile), dtype=np.float32)
        img[:, :out_h, :out_w] = np.where(valid[None], rgb, 0.0)
        split = "val" if j in val_ids else "train"
        image_id = written + 1
        clip = box(0, 0, out_w, out_h)
        anns = []
        for m in members[j]:
            a = _annotation(records[m], job, n_ann + len(anns) + 1, image_id, clip)
            if a is not None:
                anns.append(a)
        if not anns:
            report(progress, k + 1, len(todo), "no building left after clipping")
            continue
        level = _image_level(anns)
        _downgrade(anns, level)
        name = f"{image_id:06d}.tif"
        tt = tile_transform(src.transform, job)
        _write_tile(img_dir / name, img, src.crs, tt)
        rec = _image_record(image_id, name, src, job, tile, tt, level, split)
        if view is not None and view.complete:
            rec.update(_tile_view(view, src, job))
        coco[split]["images"].append(rec)
        coco[split]["annotations"].extend(anns)
        n_ann += len(anns)
        truncated += sum(bool(a["truncated"]) for a in anns)
        levels[split][level] = levels[split].get(level, 0) + 1
        written += 1
        report(progress, k + 1, len(todo), f"{n_ann} annotations")
    if written == 0:
        raise InputError("no tile holds a building with valid pixels; check the image's nodata and the layer")
    for s in ("train", "val"):
        (tmp / f"{s}.json").write_text(json.dumps(coco[s]))
    return {
        "written": written,
        "train": len(coco["train"]["images"]),
        "val": len(coco["val"]["images"]),
        "annotations": n_ann,
        "truncated": truncated,
        "tile_levels": levels,
    }


__all__ = [
    "BuildingRecord",
    "PrepareReport",
    "prepare_dataset",
    "read_layer",
    "numeric_field",
    "clean_geometries",
    "tile_transform",
    "check_dataset_folder",
    "clean_stale_folders",
]
