"""Masks to polygons: building-box-frame probabilities -> polygons in tile pixels -> source pixels -> map.

A mask ``[M, M]`` covers the building box ``x1, y1, x2, y2`` (tile pixels): cell ``(i, j)`` covers
``[x1 + j*w/M, x1 + (j+1)*w/M] x [y1 + i*h/M, ...]``. It is resampled bilinearly (pixel-centre aligned)
to a grid of about half a tile pixel, thresholded and traced (OpenCV contours through the boundary
cells, grown by half a cell to the cell edges), so that polygons follow the 0.5 iso-line to a fraction
of a pixel. The largest connected part is kept with its holes; a light Douglas-Peucker pass removes
the stair steps.
"""

from __future__ import annotations

import math
from typing import List, Optional, Sequence, Tuple

import cv2
import numpy as np
import shapely
from affine import Affine
from shapely.geometry import Polygon

#: Most holes kept per polygon (largest first).
MAX_HOLES = 16
#: Grid cells per tile pixel used when tracing masks.
TRACE_UPSAMPLE = 4


def mask_to_polygon(
    prob: np.ndarray,
    box: Sequence[float],
    threshold: float = 0.5,
    upsample: int = TRACE_UPSAMPLE,
    min_hole_px: float = 4.0,
) -> Optional[Polygon]:
    """Largest polygon (with holes) of ``prob >= threshold`` in tile pixels; ``None`` when empty."""
    traced = _trace(prob, box, threshold, upsample, min_hole_px)
    if traced is None:
        return None
    shell, holes, sx, sy = traced
    return _rings_to_polygon(shell, holes, sx, sy, min_hole_px)


def _trace(
    prob: np.ndarray, box: Sequence[float], threshold: float, upsample: int, min_hole_px: float
) -> Optional[Tuple[np.ndarray, List[np.ndarray], float, float]]:
    """The outline of the largest part of ``prob >= threshold`` and its biggest holes, through the
    centres of the boundary cells (tile pixels), and the trace cell size ``(sx, sy)``; ``None`` if empty."""
    x1, y1, x2, y2 = (float(v) for v in box)
    bw, bh = x2 - x1, y2 - y1
    if not (bw > 0 and bh > 0) or prob.size == 0:
        return None
    # Trace grid: up to `upsample` cells per tile pixel, but no finer than ~4 cells per mask cell
    # (and never coarser than 2 per pixel): sub-pixel edges on small boxes, bounded cost on large ones.
    m_side = max(prob.shape[-2:])
    up = min(float(upsample), max(2.0, 4.0 * m_side / max(bw, bh)))
    nw = max(2, int(math.ceil(bw * up)))
    nh = max(2, int(math.ceil(bh * up)))
    grid = cv2.resize(np.asarray(prob, dtype=np.float32), (nw, nh), interpolation=cv2.INTER_LINEAR)
    binary = (grid >= threshold).astype(np.uint8)
    if not binary.any():
        return None
    sx, sy = bw / nw, bh / nh
    contours, hierarchy = cv2.findContours(binary, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return None
    hier = hierarchy[0]
    if len(contours) > 1:  # several parts or holes: clean on the raster first (specks, tiny holes)
        binary = _clean(binary, min_hole_px / (sx * sy))
        contours, hierarchy = cv2.findContours(binary, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
        hier = hierarchy[0]
    outers = [i for i in range(len(contours)) if hier[i][3] < 0]
    best = max(outers, key=lambda i: cv2.contourArea(contours[i]) + len(contours[i]) * 1e-3)

    def ring(c: np.ndarray) -> np.ndarray:
        # contour through cell centres (grid units) -> tile pixels
        xy = c.reshape(-1, 2).astype(np.float64) + 0.5
        return np.column_stack([x1 + xy[:, 0] * sx, y1 + xy[:, 1] * sy])

    shell = ring(contours[best])
    # Holes of the kept part, largest first; specks (below min_hole_px once traced) are skipped early,
    # and at most MAX_HOLES are kept, so that noisy masks stay cheap.
    cands = []
    child = hier[best][2]
    while child >= 0:
        c = contours[child]
        if len(c) >= 3:
            a = cv2.contourArea(c) * sx * sy
            if a >= min_hole_px:
                cands.append((a, child))
        child = hier[child][0]
    cands.sort(reverse=True)
    holes = [ring(contours[i]) for _, i in cands[:MAX_HOLES]]
    return shell, holes, sx, sy


def _rings_to_polygon(
    shell: np.ndarray, holes: List[np.ndarray], sx: float, sy: float, min_hole_px: float
) -> Optional[Polygon]:
    """Traced rings (cell centres) -> the polygon they bound, simplified by half a cell; ``None`` if empty."""
    # The traced rings run through the centres of the boundary cells: grow by half a cell (mitred) to the
    # cell edges; one-cell-thin parts trace as lines or points, which the buffer restores as well.
    half = 0.5 * min(sx, sy)
    if len(shell) >= 3:
        base = Polygon(shell)
        if not base.is_valid:
            base = base.buffer(0)
    elif len(shell) == 2:
        base = shapely.LineString(shell)
    else:
        base = shapely.Point(shell[0])
    best = base.buffer(half, join_style="mitre", mitre_limit=2.0)
    if holes:
        inner = shapely.buffer(
            shapely.buffer(np.asarray([Polygon(h) for h in holes], dtype=object), 0),
            -half,
            join_style="mitre",
            mitre_limit=2.0,
        )
        inner = inner[~shapely.is_empty(inner) & (shapely.area(inner) >= min_hole_px)]
        if inner.size:
            best = best.difference(shapely.union_all(inner))
    if best.geom_type == "MultiPolygon":
        best = max(best.geoms, key=lambda g: g.area)
    if best.is_empty or best.geom_type != "Polygon":
        return None
    holes = [r for r in best.interiors if Polygon(r).area >= min_hole_px]
    poly = Polygon(best.exterior, holes)
    cell = max(sx, sy)
    poly = poly.simplify(0.5 * cell, preserve_topology=True)
    if not poly.is_valid:
        poly = poly.buffer(0)
        if poly.geom_type == "MultiPolygon":
            poly = max(poly.geoms, key=lambda g: g.area)
    if poly.is_empty or poly.geom_type != "Polygon":
        return None
    return poly


def _clean(binary: np.ndarray, min_hole_cells: float) -> np.ndarray:
    """Keep the largest 4-connected part and fill its holes smaller than ``min_hole_cells``.

    Done on the raster (OpenCV connected components), so that speckled masks trace as one ring with a
    few real holes instead of thousands of specks.
    """
    n, labels, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=4)
    if n <= 1:
        return binary
    keep = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    part = (labels == keep).astype(np.uint8)
    nb, blabels, bstats, _ = cv2.connectedComponentsWithStats(1 - part, connectivity=8)
    if nb > 1:
        h, w = part.shape
        x, y = bstats[:, cv2.CC_STAT_LEFT], bstats[:, cv2.CC_STAT_TOP]
        inner = (
            (x > 0)
            & (y > 0)
            & (x + bstats[:, cv2.CC_STAT_WIDTH] < w)
            & (y + bstats[:, cv2.CC_STAT_HEIGHT] < h)
        )
        small = inner & (bstats[:, cv2.CC_STAT_AREA] < min_hole_cells)
        small[0] = False  # label 0 is the kept part itself
        fill = small[blabels] & (part == 0)
        part[fill] = 1
    return part


def masks_to_polygons(
    masks: np.ndarray, boxes: np.ndarray, threshold: float = 0.5, upsample: int = TRACE_UPSAMPLE
) -> list:
    """:func:`mask_to_polygon` for ``[K, M, M]`` masks and ``[K, 4]`` boxes (``None`` where empty)."""
    return [mask_to_polygon(m, b, threshold, upsample) for m, b in zip(masks, boxes)]


def tile_to_source(
    geoms: Sequence, col_off: float, row_off: float, scale_x: float, scale_y: float
) -> np.ndarray:
    """Tile pixels -> source pixels: ``x_src = col_off + x * scale_x`` (vectorised, exact)."""
    arr = np.asarray(geoms, dtype=object)

    def f(c: np.ndarray) -> np.ndarray:
        return np.column_stack([col_off + c[:, 0] * scale_x, row_off + c[:, 1] * scale_y])

    return shapely.transform(arr, f)


def pixel_to_map(geoms: Sequence, transform: Affine) -> np.ndarray:
    """Source pixels -> map coordinates through the raster's affine transform (vectorised, exact)."""
    a, b, c, d, e, f_ = transform.a, transform.b, transform.c, transform.d, transform.e, transform.f

    def f(xy: np.ndarray) -> np.ndarray:
        return np.column_stack([a * xy[:, 0] + b * xy[:, 1] + c, d * xy[:, 0] + e * xy[:, 1] + f_])

    return shapely.transform(np.asarray(geoms, dtype=object), f)


def reproject(geoms: Sequence, src_crs: object, dst_crs: object) -> np.ndarray:
    """Reproject geometries between CRSs with pyproj (``always_xy``)."""
    from pyproj import Transformer

    tr = Transformer.from_crs(_wkt(src_crs), _wkt(dst_crs), always_xy=True)

    def f(xy: np.ndarray) -> np.ndarray:
        x, y = tr.transform(xy[:, 0], xy[:, 1])
        return np.column_stack([x, y])

    return shapely.transform(np.asarray(geoms, dtype=object), f)


def translate(geoms: Sequence, dxdy: np.ndarray) -> np.ndarray:
    """Translate each geometry by its own (dx, dy) (vectorised; ``None`` entries stay ``None``)."""
    out = np.empty(len(geoms), dtype=object)
    out[:] = list(geoms)
    d = np.asarray(dxdy, dtype=np.float64).reshape(-1, 2)
    ok = ~shapely.is_missing(out)
    if ok.any():
        moved = out[ok].copy()
        coords, index = shapely.get_coordinates(moved, return_index=True)
        out[ok] = shapely.set_coordinates(moved, coords + d[ok][index])
    return out


def _wkt(crs: object) -> str:
    return crs.to_wkt() if hasattr(crs, "to_wkt") else str(crs)
