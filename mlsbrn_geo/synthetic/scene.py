"""In-memory scenes: :func:`render_scene` and the ground-truth records."""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import numpy as np
from affine import Affine
from shapely.geometry import Polygon

from ..geometry import ViewGeometry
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


def _bbox(poly: Polygon) -> BBox:
    x0, y0, x1, y1 = poly.bounds
    return (float(x0), float(y0), float(x1), float(y1))


def collect_truth(model: SceneModel) -> List[BuildingTruth]:
    """Ground truth of the buildings whose footprint or roof overlaps the image."""
    h_img, w_img = model.shape
    out: List[BuildingTruth] = []
    blds = model.layout.buildings
    lin = np.array([model.horizontal_rgb(b.roof_rgb) for b in blds]).reshape(-1, 3)
    disp = model.to_display(lin) if len(blds) else np.zeros((0, 3))
    for i, b in enumerate(blds):
        v = model.offsets[i]
        ext = b.rings[0]
        fb = (float(ext[:, 0].min()), float(ext[:, 1].min()), float(ext[:, 0].max()), float(ext[:, 1].max()))
        rb = (fb[0] + v[0], fb[1] + v[1], fb[2] + v[0], fb[3] + v[1])
        bb = (min(fb[0], rb[0]), min(fb[1], rb[1]), max(fb[2], rb[2]), max(fb[3], rb[3]))
        if bb[2] <= 0 or bb[0] >= w_img or bb[3] <= 0 or bb[1] >= h_img:
            continue
        fp = Polygon(ext, b.rings[1:])
        roof = Polygon(ext + v, [r + v for r in b.rings[1:]])  # the footprint translated by the offset
        truncated = bb[0] < 0 or bb[1] < 0 or bb[2] > w_img or bb[3] > h_img
        rgb = disp[i] if b.roof_type == "flat" else np.full(disp.shape[-1], np.nan)
        out.append(
            BuildingTruth(
                id=b.id,
                footprint=fp,
                roof=roof,
                offset_px=(float(v[0]), float(v[1])),
                height_m=float(b.height_m),
                building_bbox=bb,
                footprint_bbox=_bbox(fp),
                roof_bbox=_bbox(roof),
                truncated=bool(truncated),
                style=b.style,
                shape=b.shape,
                roof_type=b.roof_type,
                roof_rgb=tuple(float(c) for c in np.ravel(rgb)),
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
