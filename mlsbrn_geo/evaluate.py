"""Polygon metrics for building footprints, shared by ``training/`` and the core.

Two protocols are reported side by side, always named:

* ``strict``: one-to-one matching, greedy by descending score; a prediction takes the unmatched truth
  polygon of highest IoU if that IoU >= the threshold. Every image counts, also those with no truth or no
  prediction. This is the SpaceNet-style protocol and the one the project's targets use.
* ``reference``: the protocol of the public MLS-BRN / LOFT evaluation code: every (prediction, truth) pair
  with IoU >= the threshold counts as a true positive (no one-to-one matching, so TP can exceed the number
  of buildings), FP = predictions - TP, FN = truth - TP, and images with no truth or no prediction are
  skipped.

Polygons are repaired with ``buffer(0)``; polygons with area below ``min_area`` (in the units of the
coordinates squared: 500 px^2 in the reference protocol) are dropped from predictions and truth alike.
Offset end-point error, height errors are computed over the strict matches; angle errors per image.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import shapely
import shapely.affinity
from shapely.geometry.base import BaseGeometry
from shapely.strtree import STRtree

from .geometry import ViewGeometry, angle_diff_deg


def _clean(polys: Sequence[BaseGeometry]) -> np.ndarray:
    arr = np.asarray(list(polys), dtype=object)
    if arr.size == 0:
        return np.empty(0, dtype=object)
    bad = ~shapely.is_valid(arr)
    if bad.any():
        arr[bad] = shapely.buffer(arr[bad], 0)
    return arr


def iou_matrix(pred: Sequence[BaseGeometry], truth: Sequence[BaseGeometry]) -> np.ndarray:
    """Polygon IoU ``[len(pred), len(truth)]``; pairs whose envelopes do not meet are 0.

    Candidate pairs come from an STR-tree query; areas are computed vectorised (shapely 2).
    """
    p = np.asarray(list(pred), dtype=object)
    t = np.asarray(list(truth), dtype=object)
    out = np.zeros((len(p), len(t)), dtype=np.float64)
    if len(p) == 0 or len(t) == 0:
        return out
    tree = STRtree(t)
    pi, ti = tree.query(p, predicate="intersects")
    if len(pi) == 0:
        return out
    inter = shapely.area(shapely.intersection(p[pi], t[ti]))
    union = shapely.area(p[pi]) + shapely.area(t[ti]) - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        out[pi, ti] = np.where(union > 0, inter / union, 0.0)
    return out


def match_greedy(iou: np.ndarray, scores: Sequence[float], threshold: float = 0.5) -> List[Tuple[int, int]]:
    """One-to-one matches ``(pred_index, truth_index)``, predictions taken by descending score.

    Ties in score keep the input order (stable sort).
    """
    matches: List[Tuple[int, int]] = []
    if iou.size == 0:
        return matches
    taken = np.zeros(iou.shape[1], dtype=bool)
    for i in np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable"):
        row = np.where(taken, -1.0, iou[i])
        j = int(np.argmax(row))
        if row[j] >= threshold:
            taken[j] = True
            matches.append((int(i), j))
    return matches


@dataclass
class Counts:
    """True positives, false positives and false negatives, with the derived scores."""

    tp: int = 0
    fp: int = 0
    fn: int = 0

    def add(self, tp: int, fp: int, fn: int) -> None:
        self.tp += tp
        self.fp += fp
        self.fn += fn

    def as_dict(self) -> Dict[str, float]:
        precision = self.tp / (self.tp + self.fp) if self.tp + self.fp else 0.0
        recall = self.tp / (self.tp + self.fn) if self.tp + self.fn else 0.0
        f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
        return {
            "f1": f1,
            "precision": precision,
            "recall": recall,
            "tp": self.tp,
            "fp": self.fp,
            "fn": self.fn,
        }


@dataclass
class FootprintEvaluator:
    """Accumulates per-image results; :meth:`summary` pools them over images.

    Args:
        iou_threshold: IoU for a true positive (0.5).
        min_area: polygons smaller than this (coordinate units squared) are dropped on both sides.
        score_threshold: predictions with a lower score are dropped (the reference uses 0.4).
    """

    iou_threshold: float = 0.5
    min_area: float = 500.0
    score_threshold: float = 0.0
    strict: Counts = field(default_factory=Counts)
    reference: Counts = field(default_factory=Counts)
    _offset_err: List[float] = field(default_factory=list)
    _height_err: List[float] = field(default_factory=list)
    _angle_err: List[float] = field(default_factory=list)
    _tan_err: List[float] = field(default_factory=list)
    n_images: int = 0

    def add_image(
        self,
        pred_polys: Sequence[BaseGeometry],
        pred_scores: Optional[Sequence[float]],
        gt_polys: Sequence[BaseGeometry],
        pred_offsets: Optional[Sequence[Sequence[float]]] = None,
        gt_offsets: Optional[Sequence[Sequence[float]]] = None,
        pred_heights: Optional[Sequence[float]] = None,
        gt_heights: Optional[Sequence[float]] = None,
        pred_view: Optional[ViewGeometry] = None,
        gt_view: Optional[ViewGeometry] = None,
    ) -> List[Tuple[int, int]]:
        """Add one image; returns the strict matches as indices into the *given* sequences.

        Offsets are ``[n, 2]`` pixels (roof - footprint), heights metres; each pair of optional
        arguments is used when both sides are given. Matches where either side's value is NaN
        (missing) do not count in that error.
        """
        self.n_images += 1
        n_pred = len(pred_polys)
        scores = np.ones(n_pred) if pred_scores is None else np.asarray(pred_scores, dtype=np.float64)
        p_all, g_all = _clean(pred_polys), _clean(gt_polys)
        p_keep = np.flatnonzero(
            (shapely.area(p_all) >= self.min_area) & (scores >= self.score_threshold)
            if n_pred
            else np.zeros(0, bool)
        )
        g_keep = np.flatnonzero(shapely.area(g_all) >= self.min_area if len(g_all) else np.zeros(0, bool))
        iou = iou_matrix(p_all[p_keep], g_all[g_keep])

        matches = [
            (int(p_keep[i]), int(g_keep[j])) for i, j in match_greedy(iou, scores[p_keep], self.iou_threshold)
        ]
        self.strict.add(len(matches), len(p_keep) - len(matches), len(g_keep) - len(matches))
        if len(p_keep) and len(g_keep):
            tp_ref = int((iou >= self.iou_threshold).sum())
            self.reference.add(tp_ref, len(p_keep) - tp_ref, len(g_keep) - tp_ref)

        if pred_offsets is not None and gt_offsets is not None and matches:
            po, go = (
                np.asarray(pred_offsets, float).reshape(-1, 2),
                np.asarray(gt_offsets, float).reshape(-1, 2),
            )
            mi, mj = np.array(matches).T
            err = np.hypot(*(po[mi] - go[mj]).T)
            self._offset_err.extend(err[np.isfinite(err)].tolist())  # a missing (NaN) offset: not measured
        if pred_heights is not None and gt_heights is not None and matches:
            ph, gh = np.asarray(pred_heights, float).reshape(-1), np.asarray(gt_heights, float).reshape(-1)
            mi, mj = np.array(matches).T
            dh = ph[mi] - gh[mj]
            self._height_err.extend(dh[np.isfinite(dh)].tolist())
        if pred_view is not None and gt_view is not None:
            self._angle_err.append(
                float(angle_diff_deg(pred_view.offset_angle_deg, gt_view.offset_angle_deg))
            )
            self._tan_err.append(abs(pred_view.tan_off_nadir - gt_view.tan_off_nadir))
        return matches

    def summary(self) -> Dict[str, object]:
        """Pooled metrics; errors are ``None`` where nothing was measured."""

        def mean(v: List[float]) -> Optional[float]:
            return float(np.mean(v)) if v else None

        h = np.asarray(self._height_err)
        return {
            "strict": self.strict.as_dict(),
            "reference": self.reference.as_dict(),
            "offset_epe_px": mean(self._offset_err),
            "height_mae_m": float(np.mean(np.abs(h))) if h.size else None,
            "height_rmse_m": float(np.sqrt(np.mean(h**2))) if h.size else None,
            "offset_angle_mae_deg": mean(self._angle_err),
            "off_nadir_error_tan": mean(self._tan_err),
            "n_images": self.n_images,
            "n_matched": self.strict.tp,
            "iou_threshold": self.iou_threshold,
            "min_area": self.min_area,
            "score_threshold": self.score_threshold,
        }


@dataclass
class ErrorBudget:
    """Where footprint recall is lost, per true building (footprint area >= ``min_area``) at IoU
    ``iou_threshold``:

    * ``roof``: some predicted roof overlaps its true roof (detection and roof mask are right);
    * ``footprint``: some predicted footprint overlaps its true footprint (what strict recall counts, before
      the one-to-one matching);
    * ``oracle_offset``: the predicted roof that best overlaps its true roof, moved back by the building's
      *true* offset, overlaps the true footprint: the recall the model would reach with perfect offsets.

    ``oracle_offset - footprint`` is the recall lost to the offsets, ``1 - oracle_offset`` the recall lost
    to detection and roof masks. Coordinates and offsets in pixels (offset = roof - footprint).
    """

    iou_threshold: float = 0.5
    min_area: float = 500.0
    n: int = 0
    roof: int = 0
    footprint: int = 0
    oracle_offset: int = 0

    def add_image(
        self,
        pred_roofs: Sequence[BaseGeometry],
        pred_footprints: Sequence[BaseGeometry],
        gt_roofs: Sequence[BaseGeometry],
        gt_footprints: Sequence[BaseGeometry],
        gt_offsets: Sequence[Sequence[float]],
    ) -> None:
        if len(pred_roofs) != len(pred_footprints) or not (
            len(gt_roofs) == len(gt_footprints) == len(gt_offsets)
        ):
            raise ValueError("roofs and footprints must come in pairs, one offset per true building")
        g_foot, g_roof = _clean(gt_footprints), _clean(gt_roofs)
        keep = np.flatnonzero(shapely.area(g_foot) >= self.min_area) if len(g_foot) else np.zeros(0, int)
        self.n += len(keep)
        if not len(keep) or not len(pred_roofs):
            return
        p_roof, p_foot = _clean(pred_roofs), _clean(pred_footprints)
        iou_r = iou_matrix(p_roof, g_roof[keep])
        iou_f = iou_matrix(p_foot, g_foot[keep])
        self.roof += int((iou_r.max(0) >= self.iou_threshold).sum())
        self.footprint += int((iou_f.max(0) >= self.iou_threshold).sum())
        best = iou_r.argmax(0)
        off = np.asarray(gt_offsets, float).reshape(-1, 2)[keep]
        moved = [shapely.affinity.translate(p_roof[b], -dx, -dy) for b, (dx, dy) in zip(best, off)]
        inter = shapely.area(shapely.intersection(moved, g_foot[keep]))
        union = shapely.area(moved) + shapely.area(g_foot[keep]) - inter
        with np.errstate(divide="ignore", invalid="ignore"):
            iou_o = np.where(union > 0, inter / union, 0.0)
        self.oracle_offset += int(((iou_o >= self.iou_threshold) & (iou_r.max(0) > 0)).sum())

    def summary(self) -> Dict[str, float]:
        """Recalls (0-1) of the three criteria and the number of true buildings counted."""
        n = max(self.n, 1)
        return {
            "roof_recall": self.roof / n,
            "oracle_offset_recall": self.oracle_offset / n,
            "footprint_recall": self.footprint / n,
            "n_true": self.n,
        }


# --------------------------------------------------------------------------------------------------
# Files (added by the geospatial core: `mlsbrn evaluate PRED.gpkg TRUTH.gpkg`)
# --------------------------------------------------------------------------------------------------


#: Fields of a building's offset (roof - footprint, pixels of the source image, x right, y down), as the
#: synthetic truth (:func:`mlsbrn_geo.synthetic.io.write_truth_gpkg`) and ``mlsbrn reconstruct`` write them.
OFFSET_FIELDS = ("offset_dx_px", "offset_dy_px")


def _offsets(gdf: object) -> Optional[np.ndarray]:
    """``[n, 2]`` offsets (px) from :data:`OFFSET_FIELDS`, or ``None`` when the layer lacks one of them."""
    if not all(name in gdf.columns for name in OFFSET_FIELDS):
        return None
    return np.stack([gdf[name].to_numpy(dtype=float) for name in OFFSET_FIELDS], axis=1)


def _read_buildings_layer(path: object, role: str) -> object:
    """Layer ``buildings`` of a vector file, or its only layer; :class:`InputError` otherwise."""
    from pathlib import Path

    import geopandas as gpd

    from .errors import InputError

    p = Path(str(path))
    if not str(path).startswith("/vsi"):
        if not p.exists():
            raise InputError(f"{role} file {p}: no such file")
        if not p.is_file():
            raise InputError(
                f"{role} file {p} is not a regular file; give a GeoPackage or another vector file"
            )
    try:
        import pyogrio

        layers = [str(row[0]) for row in pyogrio.list_layers(str(p))]
    except ImportError:  # geopandas with fiona (QGIS's Debian Python)
        import fiona

        layers = list(fiona.listlayers(str(p)))
    except Exception as exc:
        raise InputError(
            f"{role} file {p} is not a vector file GDAL can read ({str(exc).splitlines()[0]})"
        ) from None
    if "buildings" in layers:
        layer = "buildings"
    elif len(layers) == 1:
        layer = layers[0]
    else:
        raise InputError(f"{role} file {p} has layers {layers} and none is named 'buildings'; keep one layer")
    try:
        gdf = gpd.read_file(str(p), layer=layer)
    except Exception as exc:  # pyogrio / fiona errors
        raise InputError(
            f"{role} file {p}: layer {layer!r} cannot be read ({str(exc).splitlines()[0][:100]})"
        ) from None
    if not isinstance(gdf, gpd.GeoDataFrame) or gdf.geometry is None or "geometry" not in gdf:
        raise InputError(
            f"{role} file {p}: layer {layer!r} has no geometry; give polygons (e.g. a GeoPackage)"
        )
    gdf = gdf[gdf.geometry.notna() & ~gdf.geometry.is_empty]
    kinds = set(gdf.geom_type)
    if kinds - {"Polygon", "MultiPolygon"}:
        raise InputError(
            f"{role} file {p}: layer {layer!r} holds {', '.join(sorted(kinds))} geometries; building "
            "footprints must be polygons"
        )
    if gdf.crs is not None and gdf.crs.is_geographic and len(gdf):
        x0, y0, x1, y1 = gdf.total_bounds
        if not (-180.5 <= x0 <= x1 <= 360.5 and -90.5 <= y0 <= y1 <= 90.5):
            raise InputError(
                f"{role} file {p}: coordinates up to {max(abs(x0), abs(x1), abs(y0), abs(y1)):.0f} are not "
                f"degrees, yet the CRS is {gdf.crs.to_string()} (geographic); fix the CRS of the file"
            )
    import pandas as pd

    for name in ("height_m", "score", *OFFSET_FIELDS):
        if name in gdf.columns:
            v = pd.to_numeric(gdf[name], errors="coerce")
            if (v.isna() & gdf[name].notna()).any():
                raise InputError(f"{role} file {p}: field '{name}' holds values that are not numbers")
            gdf = gdf.assign(**{name: v.astype(float)})
    return gdf


def evaluate_files(
    pred_gpkg: object, truth_gpkg: object, iou_threshold: float = 0.5, min_area_m2: float = 0.0
) -> Dict[str, object]:
    """Polygon metrics of a prediction file against a truth file (layer ``buildings`` or the only one).

    Both files are taken as one image; the prediction is reprojected to the truth's CRS, and both to a
    local UTM zone when that CRS is geographic, so IoU and ``min_area_m2`` are metric. Heights come
    from a ``height_m`` field when both files have one; scores from ``score`` when present; offsets
    (``offset_epe_px``) from :data:`OFFSET_FIELDS` when both files have them (pixels of the image both
    were made from; empty values are not counted).
    """
    from .errors import InputError

    pred = _read_buildings_layer(pred_gpkg, "prediction")
    truth = _read_buildings_layer(truth_gpkg, "truth")
    if (pred.crs is None) != (truth.crs is None):
        raise InputError(
            "one file has a CRS and the other has none; give both in map coordinates or both in pixels"
        )
    if truth.crs is not None:
        pred = pred.to_crs(truth.crs)
        if truth.crs.is_geographic and len(truth):
            utm = truth.estimate_utm_crs()
            pred, truth = pred.to_crs(utm), truth.to_crs(utm)
    ev = FootprintEvaluator(iou_threshold=iou_threshold, min_area=min_area_m2)
    has_h = "height_m" in pred.columns and "height_m" in truth.columns
    ev.add_image(
        list(pred.geometry),
        pred["score"].to_numpy(dtype=float) if "score" in pred.columns else None,
        list(truth.geometry),
        pred_offsets=_offsets(pred),
        gt_offsets=_offsets(truth),
        pred_heights=pred["height_m"].to_numpy(dtype=float) if has_h else None,
        gt_heights=truth["height_m"].to_numpy(dtype=float) if has_h else None,
    )
    out = ev.summary()
    out["n_pred"] = int(len(pred))
    out["n_truth"] = int(len(truth))
    out["crs"] = truth.crs.to_string() if truth.crs is not None else None
    return out
