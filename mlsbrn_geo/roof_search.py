"""Roof offsets from image evidence: where a footprint's outline, moved along the view, meets roof edges.

In an off-nadir image a flat or eaved roof is the footprint translated by ``v = h * u``: ``u`` is the
offset per metre of height that the view gives (pixels, paper eq. 1) and ``h`` the building's height.
With the view known, finding a building's offset is a 1-D search over ``h``. The footprint outline,
moved by ``h * u``, lies on the roof's edges, which are fully visible; the footprint's own edges are
partly hidden by the building, and a neighbour's edges meet only part of the outline.

The score of a height is a low quantile (:data:`SCORE_QUANTILE`) of the image gradient across the
outline, taken at points about a pixel apart along the moved outline. A quantile and not a mean, so that
the outline must meet an edge along most of its length and not only along one strong stretch.

A building's candidates are the local maxima of its scores (:func:`candidates`). Roofs are placed best
candidate first over all buildings, one roof per building: a candidate whose roof overlaps a roof already
placed gives way to that building's next candidate (in a row of alike houses along the view, the outline
also meets a neighbour's roof further along the search line). A placed roof's ``contrast`` is its score
over the median score of all the building's searched heights. A fit is kept when ``contrast`` reaches
:data:`MIN_CONTRAST` and most of the moved outline lies in the image.

Used by :func:`mlsbrn_geo.prepare.prepare_dataset` (``offsets_from_image``) to turn a footprint layer into
pseudo-X^OH labels: estimated offsets and the heights they imply. Pure numpy and OpenCV, no torch.

Axes: pixel coordinates ``(x, y)``, x right, y down, (0, 0) the top-left corner of the top-left pixel.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import cv2
import numpy as np
from rasterio.windows import Window
from shapely import affinity
from shapely.geometry import Polygon

from .progress import CancelToken, ProgressCallback, check, report

#: Gaussian smoothing before the gradient, pixels.
SMOOTH_SIGMA_PX = 1.0
#: The score of a shift: this quantile of the across-outline gradient over the outline's points.
SCORE_QUANTILE = 0.2
#: A shift is scored only when at least this share of the moved outline lies inside the image.
MIN_INSIDE = 0.6
#: A fit is kept when its best score is at least this many times the median score of all heights.
MIN_CONTRAST = 3.0
#: Searched heights, metres.
HEIGHT_RANGE_M = (2.0, 200.0)
#: Search step along the offset, pixels.
STEP_PX = 0.5


@dataclass(frozen=True)
class RoofFit:
    """One building's search result.

    Attributes:
        height_m: the best height, metres.
        offset_px: roof - footprint ``(dx, dy)`` px at that height.
        contrast: the best score over the median score of the searched heights (0: nothing scored).
        kept: whether the fit passes :data:`MIN_CONTRAST` (and something could be scored at all).
    """

    height_m: float
    offset_px: Tuple[float, float]
    contrast: float
    kept: bool


def gradient_image(image: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """``(gx, gy)`` float32 of an ``[H, W]`` or ``[H, W, C]`` image (bands averaged), after a Gaussian of
    :data:`SMOOTH_SIGMA_PX`."""
    img = np.asarray(image, np.float32)
    if img.ndim == 3:
        img = img.mean(axis=2)
    img = cv2.GaussianBlur(img, (0, 0), SMOOTH_SIGMA_PX)
    return cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3)


def outline_samples(poly: Polygon, spacing_px: float = 1.0) -> Tuple[np.ndarray, np.ndarray]:
    """Points ``[M, 2]`` about ``spacing_px`` apart along the exterior ring, and the unit normals
    ``[M, 2]`` of their edges (the sign does not matter: scores use the absolute gradient)."""
    ring = np.asarray(poly.exterior.coords, np.float64)
    d = ring[1:] - ring[:-1]
    length = np.hypot(d[:, 0], d[:, 1])
    edges = length > 1e-9
    d, length, start = d[edges], length[edges], ring[:-1][edges]
    if not len(d):
        return np.zeros((0, 2)), np.zeros((0, 2))
    k = np.maximum(1, np.round(length / spacing_px).astype(int))
    edge = np.repeat(np.arange(len(d)), k)
    t = (np.arange(k.sum()) - np.repeat(np.cumsum(k) - k, k) + 0.5) / k[edge]
    pts = start[edge] + t[:, None] * d[edge]
    nrm = np.stack([-d[:, 1], d[:, 0]], 1) / length[:, None]
    return pts, nrm[edge]


def edge_scores(
    gx: np.ndarray, gy: np.ndarray, points: np.ndarray, normals: np.ndarray, shifts: np.ndarray
) -> np.ndarray:
    """Score ``[K]`` of every shift ``[K, 2]`` px: the :data:`SCORE_QUANTILE` quantile of the absolute
    gradient across the outline at the moved points inside the image; 0 where less than
    :data:`MIN_INSIDE` of them are inside."""
    if len(points) == 0 or len(shifts) == 0:
        return np.zeros(len(shifts))
    h, w = gx.shape
    xy = points[None, :, :] + shifts[:, None, :]  # [K, M, 2]
    # cv2.remap samples pixel centres at integer coordinates: corner-origin coordinates minus 0.5
    mx = (xy[..., 0] - 0.5).astype(np.float32)
    my = (xy[..., 1] - 0.5).astype(np.float32)
    sx = cv2.remap(gx, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    sy = cv2.remap(gy, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    across = np.abs(sx * normals[None, :, 0] + sy * normals[None, :, 1])
    inside = (xy[..., 0] >= 0.5) & (xy[..., 0] <= w - 0.5) & (xy[..., 1] >= 0.5) & (xy[..., 1] <= h - 0.5)
    share = inside.mean(axis=1)
    across = np.where(inside, across, np.nan)
    ok = share >= MIN_INSIDE
    out = np.zeros(len(shifts))
    if ok.any():
        out[ok] = np.nanquantile(across[ok], SCORE_QUANTILE, axis=1)
    return out


def search_heights(height_range_m: Tuple[float, float], offset_per_m_px: Sequence[float]) -> np.ndarray:
    """The searched heights: ``height_range_m`` in steps of :data:`STEP_PX` along the offset."""
    per_m = float(np.hypot(*offset_per_m_px))
    if not per_m > 1e-9:
        raise ValueError("the view gives no offset (off-nadir 0): there is no roof offset to search")
    lo, hi = float(height_range_m[0]), float(height_range_m[1])
    return np.linspace(lo, hi, max(2, int(math.ceil((hi - lo) * per_m / STEP_PX)) + 1))


#: Candidates per building: local maxima of its scores that reach this share of its best score.
CANDIDATE_SHARE = 0.3
#: At most this many candidates per building, best first.
MAX_CANDIDATES = 8
#: A candidate roof overlapping a roof already placed by more than this share of the smaller of the two
#: is taken: one roof per building (a row of alike houses along the view puts a neighbour's roof on the
#: search line).
CLAIM_SHARE = 0.5
#: Grid cell (px) of the index of placed roofs.
_CELL_PX = 64


def score_heights(
    gx: np.ndarray,
    gy: np.ndarray,
    footprint: Polygon,
    offset_per_m_px: Sequence[float],
    heights_m: np.ndarray,
) -> np.ndarray:
    """:func:`edge_scores` of ``footprint`` moved by every height of ``heights_m``: ``[K]``."""
    u = np.asarray(offset_per_m_px, np.float64)
    pts, nrm = outline_samples(footprint)
    return edge_scores(gx, gy, pts, nrm, heights_m[:, None] * u[None, :])


def candidates(scores: np.ndarray) -> np.ndarray:
    """Indices of the local maxima of ``scores`` that reach :data:`CANDIDATE_SHARE` of the best, best
    first, at most :data:`MAX_CANDIDATES`."""
    s = np.asarray(scores, np.float64)
    if not len(s) or float(s.max()) <= 0:
        return np.zeros(0, int)
    left = np.r_[-np.inf, s[:-1]]
    right = np.r_[s[1:], -np.inf]
    peaks = np.flatnonzero((s >= left) & (s > right) & (s >= CANDIDATE_SHARE * float(s.max())))
    return peaks[np.argsort(-s[peaks], kind="stable")][:MAX_CANDIDATES]


class _Claims:
    """Roofs placed so far, indexed by grid cell."""

    def __init__(self) -> None:
        self.polys: List[Polygon] = []
        self.cells: dict = {}

    def _cells(self, poly: Polygon):
        x0, y0, x1, y1 = poly.bounds
        for cx in range(int(x0 // _CELL_PX), int(x1 // _CELL_PX) + 1):
            for cy in range(int(y0 // _CELL_PX), int(y1 // _CELL_PX) + 1):
                yield cx, cy

    def taken(self, poly: Polygon) -> bool:
        near = {k for c in self._cells(poly) for k in self.cells.get(c, ())}
        for k in near:
            other = self.polys[k]
            if poly.intersection(other).area > CLAIM_SHARE * min(poly.area, other.area):
                return True
        return False

    def add(self, poly: Polygon) -> None:
        k = len(self.polys)
        self.polys.append(poly)
        for c in self._cells(poly):
            self.cells.setdefault(c, []).append(k)


def place_roofs(
    footprints: Sequence[Polygon],
    scores: Sequence[np.ndarray],
    offset_per_m_px: Sequence[float],
    heights_m: np.ndarray,
) -> List[RoofFit]:
    """One roof per building from the per-height ``scores`` of every footprint, best candidates first
    over all buildings: a candidate whose roof overlaps a roof already placed (:data:`CLAIM_SHARE`) gives
    way to the building's next one. ``contrast`` is the chosen score over the building's median score."""
    u = np.asarray(offset_per_m_px, np.float64)
    cands = [candidates(s) for s in scores]
    heap = [(-float(scores[i][c[0]]), i, 0) for i, c in enumerate(cands) if len(c)]
    heapq.heapify(heap)
    chosen: dict = {}
    claims = _Claims()
    while heap:
        _, i, r = heapq.heappop(heap)
        k = int(cands[i][r])
        roof = affinity.translate(footprints[i], *(heights_m[k] * u))
        if claims.taken(roof):
            if r + 1 < len(cands[i]):
                heapq.heappush(heap, (-float(scores[i][cands[i][r + 1]]), i, r + 1))
            continue
        claims.add(roof)
        chosen[i] = k
    out = []
    for i, s in enumerate(scores):
        scored = s[s > 0]
        if i not in chosen or not len(scored):
            out.append(
                RoofFit(
                    float(heights_m[0]), (float(heights_m[0] * u[0]), float(heights_m[0] * u[1])), 0.0, False
                )
            )
            continue
        k = chosen[i]
        contrast = float(s[k] / np.median(scored))
        h = float(heights_m[k])
        out.append(RoofFit(h, (float(h * u[0]), float(h * u[1])), contrast, contrast >= MIN_CONTRAST))
    return out


def fit_roofs(
    image: np.ndarray,
    footprints: Sequence[Polygon],
    offset_per_m_px: Sequence[float],
    height_range_m: Tuple[float, float] = HEIGHT_RANGE_M,
) -> List[RoofFit]:
    """The roofs of ``footprints`` (pixels of ``image``, ``[H, W]`` or ``[H, W, C]``): every height
    scored (:func:`score_heights`), then :func:`place_roofs`."""
    heights = search_heights(height_range_m, offset_per_m_px)
    gx, gy = gradient_image(image)
    scores = [score_heights(gx, gy, f, offset_per_m_px, heights) for f in footprints]
    return place_roofs(footprints, scores, offset_per_m_px, heights)


def search_window(
    footprint: Polygon, offset_per_m_px: Sequence[float], height_range_m: Tuple[float, float], width: int,
    height: int, margin_px: int = 4,
) -> Optional[Window]:  # fmt: skip
    """The image window that holds the footprint moved over every searched height (``None`` if it
    misses the ``width`` x ``height`` image)."""
    u = np.asarray(offset_per_m_px, np.float64)
    x0, y0, x1, y1 = footprint.bounds
    ends = [np.asarray(height_range_m, np.float64)[:, None] * u[None, :]]
    dx0, dy0 = np.min(np.vstack([ends[0], [[0.0, 0.0]]]), axis=0)
    dx1, dy1 = np.max(np.vstack([ends[0], [[0.0, 0.0]]]), axis=0)
    c0 = max(0, int(math.floor(x0 + dx0)) - margin_px)
    r0 = max(0, int(math.floor(y0 + dy0)) - margin_px)
    c1 = min(width, int(math.ceil(x1 + dx1)) + margin_px)
    r1 = min(height, int(math.ceil(y1 + dy1)) + margin_px)
    if c1 <= c0 or r1 <= r0:
        return None
    return Window(c0, r0, c1 - c0, r1 - r0)


def search_roofs(
    src,
    footprints: Sequence[Polygon],
    offset_per_m_px: Sequence[float],
    height_range_m: Tuple[float, float] = HEIGHT_RANGE_M,
    progress: Optional[ProgressCallback] = None,
    cancel: Optional[CancelToken] = None,
) -> List[RoofFit]:
    """:func:`fit_roof` of every footprint (source pixels of ``src``, a
    :class:`mlsbrn_geo.raster.RasterSource`), each on the window it can move over, read as the model
    sees it (the source's band choice and stretch). Pixels outside the image's valid mask have no
    gradient."""
    heights = search_heights(height_range_m, offset_per_m_px)
    scores: List[np.ndarray] = []
    for i, fp in enumerate(footprints):
        check(cancel)
        win = search_window(fp, offset_per_m_px, height_range_m, src.width, src.height)
        if win is None:
            scores.append(np.zeros(len(heights)))
            continue
        rgb, valid = src.read(win)
        gx, gy = gradient_image(np.moveaxis(rgb, 0, -1))
        gx[~valid] = 0.0
        gy[~valid] = 0.0
        local = affinity.translate(fp, -win.col_off, -win.row_off)
        scores.append(score_heights(gx, gy, local, offset_per_m_px, heights))
        report(progress, i + 1, len(footprints), "searching roofs")
    return place_roofs(footprints, scores, offset_per_m_px, heights)
