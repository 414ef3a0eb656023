"""Loader for BONAI-format COCO JSON (BONAI, OmniCity-view3, HK conventions and the synthetic writer).

Per annotation: ``segmentation`` / ``roof_mask`` (roof polygon, flat ``[x1, y1, ...]``), ``footprint_mask``,
``bbox`` (roof box xywh), ``roof_bbox``, ``footprint_bbox``, ``building_bbox``, ``offset`` ``[dx, dy]`` px,
``building_height`` m (NaN -> 3.0 as upstream), ``iscrowd``, ``ignore_flag``, ``area``.
Per image: ``file_name``, ``height``, ``width`` and optionally ``gsd_m``, ``off_nadir_deg``,
``offset_angle_deg`` (synthetic output); GSD falls back to ``default_gsd_m`` (the reference assumes 0.6).

Field rules (so that split files made by :mod:`mlsbrn_train.data.splits` read back right): the roof is
``roof_mask`` if present, else ``segmentation`` when the annotation has an ``offset``; the footprint is
``footprint_mask`` if present, else roof - offset, else ``segmentation``. Crowd / ignored instances are
kept as ignore regions: their box (``building_bbox``, else ``bbox``), where detections are neither
rewarded nor penalised (as mmdetection's ``gt_bboxes_ignore``). The image level comes from the fields
present in the other annotations (:func:`mlsbrn_train.levels.level_of`).
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Union

import cv2
import numpy as np

from mlsbrn_geo.errors import InputError

from .sample import BuildingSample, Sample

DEFAULT_HEIGHT_M = 3.0


def _poly(value: Any) -> Optional[np.ndarray]:
    """COCO polygon (flat list, or list of flat lists: the largest ring is taken) -> ``[V, 2]``."""
    if value is None or (isinstance(value, (list, tuple)) and len(value) == 0):
        return None
    if isinstance(value, dict):
        raise InputError("RLE masks are not supported in BONAI-format annotations; use polygons")
    if isinstance(value[0], (list, tuple)):
        rings = [np.asarray(r, np.float64).reshape(-1, 2) for r in value if len(r) >= 6]
        if not rings:
            return None
        return max(rings, key=lambda r: abs(_area(r)))
    arr = np.asarray(value, np.float64)
    if arr.size < 6 or arr.size % 2:
        return None
    return arr.reshape(-1, 2)


def _area(r: np.ndarray) -> float:
    x, y = r[:, 0], r[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _height(value: Any) -> Optional[float]:
    if value is None:
        return None
    try:
        h = float(value)
    except (TypeError, ValueError):
        return DEFAULT_HEIGHT_M
    return DEFAULT_HEIGHT_M if not math.isfinite(h) else h


def parse_annotation(ann: Dict[str, Any]) -> Optional[BuildingSample]:
    """One COCO annotation -> :class:`BuildingSample` (``None`` for crowd/ignored/degenerate ones)."""
    if ann.get("iscrowd", 0) or ann.get("ignore_flag", 0):
        return None
    offset = ann.get("offset")
    off = np.asarray(offset, np.float64).reshape(2) if offset is not None else None
    roof = _poly(ann.get("roof_mask"))
    if roof is None and off is not None:
        roof = _poly(ann.get("segmentation"))
    foot = _poly(ann.get("footprint_mask"))
    if foot is None:
        foot = roof - off[None] if (roof is not None and off is not None) else _poly(ann.get("segmentation"))
    if foot is None:
        return None
    return BuildingSample(
        footprint=foot, roof=roof, offset_px=off, height_m=_height(ann.get("building_height"))
    )


def ignore_region(ann: Dict[str, Any]) -> Optional[np.ndarray]:
    """The box polygon ``[4, 2]`` of a crowd / ignored annotation (``building_bbox``, else ``bbox``)."""
    xywh = ann.get("building_bbox") or ann.get("bbox")
    if not xywh or len(xywh) != 4 or not (float(xywh[2]) > 0 and float(xywh[3]) > 0):
        return None
    x, y, w, h = (float(v) for v in xywh)
    return np.array([[x, y], [x + w, y], [x + w, y + h], [x, y + h]], np.float64)


def read_rgb(path: Path) -> np.ndarray:
    """Image file -> ``[H, W, 3]`` uint8 RGB. GeoTIFFs are read with rasterio (no libtiff tag warnings;
    more than 8 bits are scaled by the image maximum), other formats with OpenCV."""
    if path.suffix.lower() in (".tif", ".tiff"):
        import rasterio

        with rasterio.open(path) as src:
            bands = src.read(indexes=list(range(1, min(src.count, 3) + 1)))
        img = np.moveaxis(bands, 0, -1)
        if img.shape[2] == 1:
            img = np.repeat(img, 3, axis=2)
        if img.dtype != np.uint8:
            top = max(float(img.max()), 1.0)
            img = np.clip(img.astype(np.float64) / top * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return np.ascontiguousarray(img)
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"cannot read image {path.name}; use 8-bit PNG, JPEG or TIFF")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


class CocoBuildings:
    """Map-style access to a BONAI-format COCO file: ``len(ds)``, ``ds[i] -> Sample``."""

    def __init__(
        self,
        annotations: Union[str, Path],
        images: Optional[Union[str, Path]] = None,
        default_gsd_m: float = 0.6,
    ) -> None:
        path = Path(annotations)
        if not path.is_file():
            raise InputError(f"annotation file {path} not found; pass the COCO JSON of the split")
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise InputError(f"{path} is not valid JSON ({exc})") from None
        if "images" not in data or "annotations" not in data:
            raise InputError(f"{path} is not a COCO file (needs 'images' and 'annotations')")
        self.path = path
        self.image_dir = Path(images) if images else path.parent / "images"
        self.default_gsd_m = float(default_gsd_m)
        self.images: List[Dict[str, Any]] = sorted(data["images"], key=lambda r: r["id"])
        self._anns: Dict[Any, List[Dict[str, Any]]] = defaultdict(list)
        for a in data["annotations"]:
            self._anns[a["image_id"]].append(a)

    def __len__(self) -> int:
        return len(self.images)

    def image_path(self, rec: Dict[str, Any]) -> Path:
        p = self.image_dir / rec["file_name"]
        if not p.is_file():
            alt = self.path.parent / rec["file_name"]
            if alt.is_file():
                return alt
            raise InputError(f"image {p} (listed in {self.path.name}) not found; pass the images folder")
        return p

    def annotations(self, i: int) -> List[Dict[str, Any]]:
        return self._anns.get(self.images[i]["id"], [])

    def __getitem__(self, i: int) -> Sample:
        rec = self.images[i]
        img = read_rgb(self.image_path(rec))
        anns = self.annotations(i)
        buildings = [b for b in (parse_annotation(a) for a in anns) if b is not None]
        usable = [a for a in anns if not (a.get("iscrowd", 0) or a.get("ignore_flag", 0))]
        ignored = [ignore_region(a) for a in anns if a.get("iscrowd", 0) or a.get("ignore_flag", 0)]
        has_off = all(a.get("offset") is not None for a in usable) if usable else True
        has_h = all(a.get("building_height") is not None for a in usable) if usable else True
        if not has_off:
            for b in buildings:
                b.offset_px = None
                b.roof = None
        if not has_h:
            for b in buildings:
                b.height_m = None
        return Sample(
            image=img,
            buildings=buildings,
            gsd_m=float(rec.get("gsd_m") or self.default_gsd_m),
            has_offsets=has_off,
            has_heights=has_h,
            off_nadir_deg=rec.get("off_nadir_deg"),
            offset_angle_deg=rec.get("offset_angle_deg"),
            name=str(rec.get("file_name", i)),
            ignore_regions=[r for r in ignored if r is not None],
        )

    def level(self, i: int) -> str:
        """Supervision level of image ``i`` ("OH", "H" or "N") from its annotations, without reading it."""
        usable = [a for a in self.annotations(i) if not (a.get("iscrowd", 0) or a.get("ignore_flag", 0))]
        off = all(a.get("offset") is not None for a in usable)
        h = all(a.get("building_height") is not None for a in usable)
        return "OH" if off else ("H" if h else "N")

    def level_counts(self) -> Dict[str, int]:
        out: Dict[str, int] = defaultdict(int)
        for i in range(len(self)):
            out[self.level(i)] += 1
        return dict(out)


def boxes_xywh(poly: Sequence[Sequence[float]]) -> List[float]:
    p = np.asarray(poly, np.float64).reshape(-1, 2)
    x0, y0 = p.min(0)
    x1, y1 = p.max(0)
    return [float(x0), float(y0), float(x1 - x0), float(y1 - y0)]
