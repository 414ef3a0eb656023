"""Held-out scoring through the product's own pipeline: image -> GeoTIFF -> ``reconstruct`` -> metrics.

One scene loop shared by ``benchmarks/accuracy.py`` and ``mlsbrn-train evaluate``, so both report the
same TP / FP / FN for the same model and scenes:

1. :class:`HeldOutSplit` names generated scenes (seeds from ``first_seed``, styles in turn, off-nadir
   drawn from one seeded generator); :meth:`HeldOutSplit.specs` makes their :class:`SceneSpec`.
2. Each scene is rendered and written as a GeoTIFF, run through :func:`mlsbrn_geo.api.reconstruct`
   exactly as a user would (any model the API accepts: an ``.onnx`` path, ``None`` for the default, or a
   predictor object such as ``mlsbrn_train.predictor.TorchPredictor``).
3. Predicted buildings are brought back to the scene's pixel grid and compared with its truth by
   :class:`~mlsbrn_geo.evaluate.FootprintEvaluator` (overall and per style) and
   :class:`~mlsbrn_geo.evaluate.ErrorBudget`, in :class:`HeldOutScores`.

:func:`score_image` is step 3 for any georeferenced image with pixel truth (e.g. tiles of a dataset).
Coordinates: pixels of the image, x right, y down; offsets roof - footprint in pixels.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
from shapely import affinity

from .evaluate import ErrorBudget, FootprintEvaluator
from .view import ViewGeometry

#: Seed of the first held-out test scene (training tiles use seeds from 1000 on); choose settings on
#: another split (e.g. 800000, the validation split).
FIRST_SEED = 900_000


@dataclass
class HeldOutSplit:
    """Generated held-out scenes: scene ``i`` has seed ``first_seed + i`` and style ``styles[i % n]``.

    Attributes:
        scenes: how many scenes.
        size: scene side, px. gsd_m: metres per pixel.
        styles: city styles, used in turn.
        off_nadir_deg: (lo, hi) range the scenes' off-nadir angles are drawn from (uniform, one generator
            seeded with ``first_seed``), degrees.
        bands, dtype: the generator's bands (``rgb`` or ``pan``) and sample type (``uint8``/``uint16``).
    """

    scenes: int = 12
    size: int = 512
    gsd_m: float = 0.5
    styles: Tuple[str, ...] = ()
    off_nadir_deg: Tuple[float, float] = (5.0, 40.0)
    first_seed: int = FIRST_SEED
    bands: str = "rgb"
    dtype: str = "uint8"

    def __post_init__(self) -> None:
        if not self.styles:
            from .synthetic import STYLES

            self.styles = tuple(STYLES)
        self.styles = tuple(self.styles)

    @property
    def min_area(self) -> float:
        """Smallest footprint scored, in the pixel units the polygons are compared in (500 * gsd^2)."""
        return 500 * self.gsd_m**2

    def specs(self) -> List[Any]:
        """The :class:`~mlsbrn_geo.synthetic.SceneSpec` of every scene, in order."""
        from .synthetic import SceneSpec

        lo, hi = self.off_nadir_deg
        rng = np.random.default_rng(self.first_seed)
        return [
            SceneSpec(
                size=self.size,
                seed=self.first_seed + i,
                style=self.styles[i % len(self.styles)],
                gsd_m=self.gsd_m,
                off_nadir_deg=float(rng.uniform(lo, hi)),
                bands=self.bands,
                dtype=self.dtype,
            )
            for i in range(self.scenes)
        ]


@dataclass
class ImageTruth:
    """The truth of one image, in its pixels: footprints and roofs (shapely polygons), per building
    offsets (roof - footprint, px; NaN where unknown) and heights (m; NaN where unknown), the view."""

    footprints: Sequence[Any]
    roofs: Optional[Sequence[Any]] = None
    offsets_px: Optional[Sequence[Sequence[float]]] = None
    heights_m: Optional[Sequence[float]] = None
    view: Optional[ViewGeometry] = None


def in_pixels(frame: Any, crs: Any, transform: Any) -> Tuple[Any, List[Any]]:
    """``frame`` (a GeoDataFrame) in ``crs``, and its geometries in the pixel grid of ``transform``."""
    if frame.crs != crs:
        frame = frame.to_crs(crs)
    inv = ~transform
    to_px = (inv.a, inv.b, inv.d, inv.e, inv.xoff, inv.yoff)
    return frame, [affinity.affine_transform(g, to_px) for g in frame.geometry]


def predicted_view(res: Any) -> ViewGeometry:
    """The model's image angles (what the angle metrics measure), even when metadata angles were used."""
    d = res.run.get("view_predicted")
    if not d:
        return ViewGeometry(float("nan"), float("nan"), res.view.gsd_m)
    return ViewGeometry(d["off_nadir_deg"], d["offset_angle_deg"], d["gsd_m"])


@dataclass
class HeldOutScores:
    """Metrics pooled over images: ``overall`` and per group (``per_style``) footprint evaluators, and
    the error budget (``"overall"`` and per group; only for images whose truth has roofs)."""

    min_area: float
    groups: Sequence[str] = ()
    overall: FootprintEvaluator = field(init=False)
    per_style: Dict[str, FootprintEvaluator] = field(init=False)
    budget: Dict[str, ErrorBudget] = field(init=False)
    footprint_source: Optional[str] = None  # as the run records said (None until an image has run)
    tta: Optional[int] = None
    seconds: float = 0.0

    def __post_init__(self) -> None:
        self.overall = FootprintEvaluator(min_area=self.min_area)
        self.per_style = {g: FootprintEvaluator(min_area=self.min_area) for g in self.groups}
        self.budget = {g: ErrorBudget(min_area=self.min_area) for g in ["overall", *self.groups]}

    def counts(self) -> Dict[str, int]:
        """Strict TP / FP / FN over every image."""
        s = self.overall.strict
        return {"tp": int(s.tp), "fp": int(s.fp), "fn": int(s.fn)}

    def summaries(self) -> Dict[str, Any]:
        """``overall``, ``per_style`` and ``error_budget`` summaries (as ``benchmarks/accuracy.py`` prints)."""
        return {
            "overall": self.overall.summary(),
            "per_style": {k: v.summary() for k, v in self.per_style.items()},
            "error_budget": {k: v.summary() for k, v in self.budget.items()},
        }


def score_image(
    scores: HeldOutScores, res: Any, truth: ImageTruth, crs: Any, transform: Any, group: Optional[str] = None
) -> ViewGeometry:
    """Add one reconstruction ``res`` of an image (``crs``, ``transform``) against ``truth`` to ``scores``
    (overall and under ``group``); returns the predicted view."""
    scores.footprint_source = res.run["parameters"]["footprint_source"]
    scores.tta = res.run["parameters"]["tta"]
    b, pred_px = in_pixels(res.buildings, crs, transform)
    n = len(truth.footprints)
    nan2 = [(np.nan, np.nan)] * n
    kw = dict(
        pred_polys=pred_px,
        pred_scores=b["score"].to_numpy(float),
        gt_polys=list(truth.footprints),
        pred_offsets=b[["offset_dx_px", "offset_dy_px"]].to_numpy(float),
        gt_offsets=list(truth.offsets_px) if truth.offsets_px is not None else nan2,
        pred_heights=b["height_m"].to_numpy(float),
        gt_heights=list(truth.heights_m) if truth.heights_m is not None else [np.nan] * n,
        pred_view=predicted_view(res),
        gt_view=truth.view,
    )
    keys = ["overall"] + ([group] if group is not None else [])
    scores.overall.add_image(**kw)
    if truth.roofs is not None and truth.offsets_px is not None:
        _, roofs_px = in_pixels(res.roofs, crs, transform)
        for key in keys:
            if key in scores.budget:
                scores.budget[key].add_image(
                    roofs_px, pred_px, list(truth.roofs), kw["gt_polys"], kw["gt_offsets"]
                )
    if group is not None:
        scores.per_style.setdefault(group, FootprintEvaluator(min_area=scores.min_area)).add_image(**kw)
    return kw["pred_view"]


def score_held_out(
    model: Any,
    split: HeldOutSplit,
    log: Optional[Callable[[str], None]] = None,
    **reconstruct_options: Any,
) -> HeldOutScores:
    """Render, write and reconstruct every scene of ``split`` with ``model`` and score it.

    ``reconstruct_options`` go to :func:`mlsbrn_geo.api.reconstruct` (``regularise``, ``angle_mode``,
    ``footprint_source``, ``score_threshold``, ``tta``, ...); ``log`` receives one line per scene.
    """
    from .api import reconstruct
    from .synthetic import render_scene
    from .synthetic.io import write_geotiff

    scores = HeldOutScores(min_area=split.min_area, groups=split.styles)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for i, spec in enumerate(split.specs()):
            scene = render_scene(spec)
            path = Path(tmp) / f"scene{i}" / "image.tif"
            path.parent.mkdir()
            write_geotiff(scene, path)
            res = reconstruct(path, model, **reconstruct_options)
            truth = ImageTruth(
                footprints=[t.footprint for t in scene.buildings],
                roofs=[t.roof for t in scene.buildings],
                offsets_px=[t.offset_px for t in scene.buildings],
                heights_m=[t.height_m for t in scene.buildings],
                view=scene.view,
            )
            pv = score_image(scores, res, truth, scene.crs, scene.transform, spec.style)
            if log is not None:
                s = scores.per_style[spec.style].summary()
                log(
                    f"scene {i} {spec.style} off-nadir {spec.off_nadir_deg:.1f}: {len(res.buildings)} predicted, "
                    f"{len(scene.buildings)} true; offset angle {pv.offset_angle_deg:.0f} deg predicted vs "
                    f"{scene.view.offset_angle_deg:.0f} true; running strict F1 of the style "
                    f"{s['strict']['f1']:.3f}"
                )
    scores.seconds = time.perf_counter() - t0
    return scores


__all__ = [
    "FIRST_SEED",
    "HeldOutScores",
    "HeldOutSplit",
    "ImageTruth",
    "in_pixels",
    "predicted_view",
    "score_held_out",
    "score_image",
]
