"""``mlsbrn-train evaluate``: a checkpoint or an exported ONNX model scored through the core's pipeline.

Both kinds run through :func:`mlsbrn_geo.api.reconstruct` (tiling, vectorising, regularising, merging,
heights, angles: what users get): an ``.onnx`` file as it is, a checkpoint behind
:class:`~mlsbrn_train.predictor.TorchPredictor`. Two data sources:

* generated held-out scenes (default): the scene loop of :func:`mlsbrn_geo.heldout.score_held_out`,
  the one ``benchmarks/accuracy.py`` runs, so both report the same TP / FP / FN for the same model and
  scenes (``--seed`` is the first scene's seed, ``--n`` the number of scenes, ``--tile-size`` their side);
* a BONAI-format COCO file (``--data``, e.g. a prepared dataset's ``val.json``): every image is written
  as a GeoTIFF at its GSD (:func:`write_tile_geotiff`), reconstructed, and scored against its
  annotations clipped to the image (:func:`mlsbrn_geo.heldout.score_image`).

Both protocols of :class:`~mlsbrn_geo.evaluate.FootprintEvaluator` are reported (``strict``: one-to-one
greedy by score, empty images counted; ``reference``: every pair over the IoU threshold counts, images
without truth or predictions skipped), plus offset EPE, height MAE/RMSE, offset-angle MAE (wrap-aware)
and off-nadir error (tan).
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from mlsbrn_geo.errors import InputError
from mlsbrn_geo.heldout import HeldOutScores, HeldOutSplit, ImageTruth, score_held_out, score_image
from mlsbrn_geo.io_atomic import atomic_path
from mlsbrn_geo.view import ViewGeometry

from .config import InferenceValue
from .data.sample import Sample

PathLike = Union[str, Path]

PROTOCOLS = {
    "strict": "one-to-one matching greedy by score, every image counted",
    "reference": "every prediction/truth pair over the IoU threshold is a TP; images without truth or "
    "predictions skipped (as the MLS-BRN reference code)",
}
#: Smallest footprint scored on dataset tiles, px^2 (held-out scenes: :attr:`HeldOutSplit.min_area`).
TILE_MIN_AREA_PX = 500.0
#: The projected CRS dataset tiles are written in (their pixel grid at their GSD; any metric CRS would do).
TILE_CRS = "EPSG:32631"


def load_predictor(
    path: PathLike,
    device: str = "cpu",
    tile_size: Optional[int] = None,
    inference: Optional[Mapping[str, InferenceValue]] = None,
):
    """What ``reconstruct`` runs: the core's ``OnnxModel`` for an ``.onnx`` file (its options were fixed
    at export), a :class:`~mlsbrn_train.predictor.TorchPredictor` for a checkpoint (run at ``tile_size``,
    default its training tile, with ``inference`` options)."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"model {p} not found; pass a checkpoint (.pt) or an exported model (.onnx)")
    if p.suffix == ".onnx":
        if inference:
            raise InputError(
                "--inference applies to a checkpoint (.pt); an ONNX model has its options built in"
            )
        from mlsbrn_geo.model import OnnxModel

        return OnnxModel(p)
    from .predictor import TorchPredictor

    return TorchPredictor.from_checkpoint(p, device, tile_size, inference)


def write_tile_geotiff(image: np.ndarray, gsd_m: float, path: PathLike) -> Any:
    """Write an RGB ``[H, W, 3]`` uint8 tile as a GeoTIFF whose pixels are ``gsd_m`` metres (north up,
    :data:`TILE_CRS`); returns its affine transform (pixel -> map)."""
    from affine import Affine

    from mlsbrn_geo.raster import write_rgb_geotiff

    transform = Affine(float(gsd_m), 0.0, 500000.0, 0.0, -float(gsd_m), 5000000.0)  # origin: top-left corner
    img = np.asarray(image)[..., :3].astype(np.uint8)
    with atomic_path(Path(path), overwrite=True) as tmp:
        write_rgb_geotiff(tmp, np.moveaxis(img, -1, 0), TILE_CRS, transform)
    return transform


def sample_truth(s: Sample) -> ImageTruth:
    """The truth of a dataset sample, footprints clipped to the image (as predictions are)."""
    from shapely.geometry import Polygon, box

    tile = box(0, 0, s.image.shape[1], s.image.shape[0])
    n = len(s.buildings)
    offsets = [b.offset_px if b.offset_px is not None else (np.nan, np.nan) for b in s.buildings]
    theta, phi = s.image_angles()
    return ImageTruth(
        footprints=[Polygon(b.footprint).buffer(0).intersection(tile) for b in s.buildings],
        offsets_px=offsets if s.has_offsets else [(np.nan, np.nan)] * n,
        heights_m=[b.height_m if b.height_m is not None else np.nan for b in s.buildings]
        if s.has_heights
        else [np.nan] * n,
        view=ViewGeometry(theta, phi, s.gsd_m) if theta is not None else None,
    )


def score_samples(
    predictor: Any, samples: Sequence[Sample], progress: bool = False, **reconstruct_options: Any
) -> HeldOutScores:
    """Reconstruct every sample's image (written as a GeoTIFF at its GSD) with ``predictor`` and score it
    against its annotations. ``reconstruct_options`` go to :func:`mlsbrn_geo.api.reconstruct`; the
    image angles are the model's when it predicts them (``angle_mode="auto"``: tiles carry no view tags)."""
    from mlsbrn_geo.api import reconstruct

    opts = {"angle_mode": "auto", **reconstruct_options}
    scores = HeldOutScores(min_area=TILE_MIN_AREA_PX)
    it: Any = samples
    if progress:
        from tqdm import tqdm

        it = tqdm(samples, desc="evaluate", unit="img")
    with tempfile.TemporaryDirectory() as tmp:
        for i, s in enumerate(it):
            path = Path(tmp) / f"tile{i}.tif"
            transform = write_tile_geotiff(s.image, s.gsd_m, path)
            res = reconstruct(path, predictor, **opts)
            score_image(scores, res, sample_truth(s), TILE_CRS, transform)
    return scores


def summary_of(scores: HeldOutScores) -> Dict[str, Any]:
    """The overall metrics (top level), ``counts`` (strict TP / FP / FN), ``per_style``,
    ``error_budget``, the protocols and the footprint source / test-time copies the runs used."""
    summary: Dict[str, Any] = dict(scores.overall.summary())
    summary["counts"] = scores.counts()
    sums = scores.summaries()
    if scores.per_style:
        summary["per_style"] = sums["per_style"]
        summary["error_budget"] = sums["error_budget"]
    summary["footprint_source"] = scores.footprint_source
    summary["tta"] = scores.tta
    summary["protocols"] = dict(PROTOCOLS)
    return summary


def evaluate_model(
    model_path: PathLike,
    data: Optional[str] = None,
    images: Optional[str] = None,
    n_synthetic: int = 20,
    seed: int = 12345,
    tile_size: Optional[int] = None,
    score_threshold: Optional[float] = 0.4,
    device: str = "cpu",
    json_out: Optional[str] = None,
    overwrite: bool = False,
    progress: bool = True,
    styles: Sequence[str] = ("suburb", "midrise"),
    off_nadir_deg: Tuple[float, float] = (10.0, 35.0),
    inference: Optional[Mapping[str, InferenceValue]] = None,
    regularise: str = "right_angles",
    angle_mode: str = "predicted",
) -> Dict[str, Any]:
    """Score ``model_path`` (``.pt`` or ``.onnx``) on a COCO file (``data``) or on ``n_synthetic``
    generated held-out scenes from seed ``seed``, through ``reconstruct``.

    ``tile_size`` is the side of the generated scenes (px, default the model's tile) and, for a
    checkpoint, the tile it runs at; ``score_threshold`` (``None``: the model's), ``regularise`` and, for
    generated scenes, ``angle_mode`` are :func:`mlsbrn_geo.api.reconstruct`'s (``benchmarks/accuracy.py``
    defaults). The scenes are ``benchmarks/accuracy.py --scenes N --first-seed SEED --size TILE --gsd
    MODEL_GSD --styles ... --off-nadir ...``.
    """
    if json_out:
        from mlsbrn_geo.io_atomic import check_writable

        check_writable(json_out, overwrite)
    pred = load_predictor(model_path, device, tile_size, inference)
    meta = pred.metadata
    opts: Dict[str, Any] = dict(score_threshold=score_threshold, regularise=regularise)
    if data:
        from .data.coco import CocoBuildings

        ds = CocoBuildings(data, images, default_gsd_m=float(meta.gsd_m))
        scores = score_samples(pred, [ds[i] for i in range(len(ds))], progress, **opts)
        source = str(data)
    else:
        split = HeldOutSplit(
            scenes=int(n_synthetic),
            size=int(tile_size or meta.tile_size),
            gsd_m=float(meta.gsd_m),
            styles=tuple(styles),
            off_nadir_deg=(float(off_nadir_deg[0]), float(off_nadir_deg[1])),
            first_seed=int(seed),
        )
        log = None
        if progress:
            import sys

            log = lambda line: print(line, file=sys.stderr)  # noqa: E731
        scores = score_held_out(pred, split, log=log, angle_mode=angle_mode, **opts)
        source = (
            f"synthetic held-out scenes (seeds {seed}.., {n_synthetic} scenes of {split.size} px at "
            f"{split.gsd_m:g} m, styles {','.join(styles)}, off-nadir {off_nadir_deg[0]:g}-"
            f"{off_nadir_deg[1]:g} deg)"
        )
    summary = summary_of(scores)
    summary["model"] = str(model_path)
    summary["data"] = source
    if json_out:
        with atomic_path(json_out, overwrite=overwrite) as tmp:
            tmp.write_text(json.dumps(summary, indent=2))
    return summary


__all__ = [
    "TILE_CRS",
    "evaluate_model",
    "load_predictor",
    "sample_truth",
    "score_samples",
    "summary_of",
    "write_tile_geotiff",
]
