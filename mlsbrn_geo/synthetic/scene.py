"""In-memory scenes: :func:`render_scene` and the ground-truth records."""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import numpy as np
import shapely
from affine import Affine
from shapely.geometry import Polygon

from ..view import ViewGeometry
from .render import SceneModel, build_model, render_window
from .spec import SceneSpec

BBox = Tuple[float, float, float, float]


@dataclass
class BuildingTruth:
    """Exact ground truth of one building, in scene pixel coordinates (unclipped).

    Attributes:
        id: unique within the scene (not necessarily contiguous).
        footprint: footprint polygon (holes for courtyards), pixel coordinates.
        roof: the full roof polygon = ``footprint`` translated by ``offset_px`` (also where occluded).
        offset_px: ``roof - footprint`` (dx, dy) in pixels (eq. 1 of the paper).
        height_m: building height, metres.
        building_bbox: (x1, y1, x2, y2) px, union of the roof and footprint boxes, NOT clipped to the
            image; ``truncated`` says whether it reaches outside the image.
        footprint_bbox, roof_bbox: (x1, y1, x2, y2) px, unclipped.
        truncated: the building box is not entirely inside the image.
        style, shape, roof_type: the city style, footprint shape ("rect", "L", "T", "U",
            "courtyard", "round") and roof type ("flat", "gable").
        roof_rgb: expected display value (DN, one per band) of the sunlit roof without noise/texture.
    """

    id: int
    footprint: Polygon
    roof: Polygon
    offset_px: Tuple[float, float]
    height_m: float
    building_bbox: BBox
    footprint_bbox: BBox
    roof_bbox: BBox
    truncated: bool
    style: str
    shape: str
    roof_type: str
    roof_rgb: Tuple[float, ...]


@dataclass
class Scene:
    """A rendered scene: the image, its georeference, view and sun, and per-building truth.

    ``image`` is ``[H, W, C]`` (C = 3 for ``"rgb"``, 1 for ``"pan"``) in the spec's dtype (``None``
    for scenes from ``render_large``, whose pixels are in the GeoTIFF).
    ``transform`` is north-up (metres, ``crs`` a UTM zone). ``class_map`` / ``id_map`` are debug buffers
    (``render_scene(..., buffers=True)``): per pixel the visible surface class (``render.CLASS_*``) and
    the building id of visible roofs and facades (0 elsewhere).
    """

    spec: SceneSpec
    image: np.ndarray
    buildings: List[BuildingTruth]
    view: ViewGeometry
    sun_azimuth_deg: float
    sun_elevation_deg: float
    sensor_azimuth_deg: float
    transform: Affine
    crs: str
    class_map: Optional[np.ndarray] = None
    id_map: Optional[np.ndarray] = None
    valid_mask: Optional[np.ndarray] = None  # all pixels are valid; kept for API symmetry

    @property
    def height(self) -> int:
        return self.spec.shape[0]

    @property
    def width(self) -> int:
        return self.spec.shape[1]


def _polygons(
    rings_per_building: List[List[np.ndarray]], shift: Optional[np.ndarray] = None
) -> List[Polygon]:
    """Shapely polygons of buildings' rings, translated by ``shift[k]`` (px) where given; built
    vectorised for the hole-less majority."""
    out: List[Optional[Polygon]] = [None] * len(rings_per_building)
    simple = [k for k, rr in enumerate(rings_per_building) if len(rr) == 1]
    if simple:
        exts = [rings_per_building[k][0] for k in simple]
        lens = [len(e) for e in exts]
        coords = np.concatenate(exts)
        if shift is not None:
            coords = coords + np.repeat(shift[simple], lens, axis=0)
        shells = shapely.linearrings(coords, indices=np.repeat(np.arange(len(exts)), lens))
        for k, poly in zip(simple, shapely.polygons(shells)):
            out[k] = poly
    for k, rr in enumerate(rings_per_building):
        if len(rr) > 1:
            if shift is not None:
                rr = [r + shift[k] for r in rr]
            out[k] = Polygon(rr[0], rr[1:])
    return out  # type: ignore[return-value]


def collect_truth(model: SceneModel) -> List[BuildingTruth]:
    """Ground truth of the buildings whose footprint or roof overlaps the image."""
    h_img, w_img = model.shape
    blds = model.layout.buildings
    if not blds:
        return []
    lens = [len(b.rings[0]) for b in blds]
    coords = np.concatenate([b.rings[0] for b in blds])
    starts = np.concatenate([[0], np.cumsum(lens)[:-1]])
    fmin = np.minimum.reduceat(coords, starts, axis=0)
    fmax = np.maximum.reduceat(coords, starts, axis=0)
    v = model.offsets
    bmin = np.minimum(fmin, fmin + v)
    bmax = np.maximum(fmax, fmax + v)
    keep = np.flatnonzero((bmax[:, 0] > 0) & (bmin[:, 0] < w_img) & (bmax[:, 1] > 0) & (bmin[:, 1] < h_img))
    if not len(keep):
        return []
    kept = [blds[i] for i in keep]
    lin = model.horizontal_rgb(np.array([b.roof_rgb for b in kept], dtype=np.float64).reshape(-1, 3))
    disp = model.to_display(lin)
    nan_rgb = tuple(float(c) for c in np.full(disp.shape[-1], np.nan))
    rings = [b.rings for b in kept]
    foots = _polygons(rings)
    # the roof is the footprint translated by the offset (the same float additions as the renderer)
    roofs = _polygons(rings, v[keep])
    out: List[BuildingTruth] = []
    rows = zip(kept, foots, roofs, fmin[keep].tolist(), fmax[keep].tolist(), v[keep].tolist(), disp.tolist())
    for b, foot, roof, (x0, y0), (x1, y1), (vx, vy), rgb in rows:
        fb = (x0, y0, x1, y1)
        rb = (x0 + vx, y0 + vy, x1 + vx, y1 + vy)
        bb = (min(fb[0], rb[0]), min(fb[1], rb[1]), max(fb[2], rb[2]), max(fb[3], rb[3]))
        truncated = bb[0] < 0 or bb[1] < 0 or bb[2] > w_img or bb[3] > h_img
        out.append(
            BuildingTruth(
                id=b.id,
                footprint=foot,
                roof=roof,
                offset_px=(vx, vy),
                height_m=float(b.height_m),
                building_bbox=bb,
                footprint_bbox=fb,
                roof_bbox=rb,
                truncated=bool(truncated),
                style=b.style,
                shape=b.shape,
                roof_type=b.roof_type,
                roof_rgb=tuple(rgb) if b.roof_type == "flat" else nan_rgb,
            )
        )
    return out


def render_scene(
    spec: SceneSpec, buffers: bool = False, footprints: Optional[Sequence[Tuple[Polygon, float]]] = None
) -> Scene:
    """Render a whole scene in memory (fine up to about 4096 x 4096; use ``render_large`` beyond).

    ``buffers`` adds the debug buffers ``class_map`` / ``id_map``; ``footprints`` (``[(polygon px,
    height_m), ...]``) replaces the generated buildings (see :func:`build_model`).
    """
    model = build_model(spec, footprints)
    h, w = model.shape
    image, cls, ids = render_window(model, (0, 0, h, w), buffers=buffers)
    return scene_from_model(model, image, cls, ids)


def scene_from_model(
    model: SceneModel,
    image: Optional[np.ndarray],
    class_map: Optional[np.ndarray] = None,
    id_map: Optional[np.ndarray] = None,
) -> Scene:
    """A :class:`Scene` of a model's view, georeference and truth, with the given pixels (or ``None``)."""
    return Scene(
        spec=model.spec,
        image=image,  # type: ignore[arg-type]
        buildings=collect_truth(model),
        view=model.view,
        sun_azimuth_deg=model.sun_azimuth_deg,
        sun_elevation_deg=model.sun_elevation_deg,
        sensor_azimuth_deg=model.sensor_azimuth_deg,
        transform=model.transform,
        crs=model.crs,
        class_map=class_map,
        id_map=id_map,
    )
