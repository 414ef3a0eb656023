"""The ONNX contract between ``training/`` (which exports) and the core (which runs).

An mlsbrn model is an ONNX file whose ``metadata_props`` hold two entries:

* ``mlsbrn_schema_version``: the schema version as a decimal string (this module knows :data:`SCHEMA_VERSION`);
* ``mlsbrn_metadata``: a JSON object, described by :class:`ModelMetadata`.

Graph input (one tile, batch of one)::

    image   float32 [1, 3, H, W]   RGB, values 0..255 (8-bit scale); normalisation happens inside
                                   the graph (recorded in ``normalisation`` for information).
                                   H = W = ``tile_size``.

Optional input (a graph input with a default value, an ONNX initializer of the same name)::

    min_score  float32 []          detections scoring below it are dropped before the building heads
                                   run (masks, offsets, heights: most of the graph's per-building
                                   work). The default is the training score threshold (0.05). The
                                   core feeds the lowest score its run can still keep (the run's
                                   score threshold, or the test-time augmentation's candidate score),
                                   so every detection it keeps is the same and the tile runs faster.
                                   Graphs without it (exported before 2026-12-24) run as they are.

Graph outputs (K detections after NMS, sorted by score, descending)::

    boxes                float32 [K, 4]       building box (union of roof and footprint boxes),
                                              x1, y1, x2, y2 in tile pixels
    scores               float32 [K]          detection confidence 0..1
    roof_masks           float32 [K, 1, M, M] roof probability 0..1, in the frame of the building box
    footprint_masks      float32 [K, 1, M, M] footprint probability 0..1 (ROFE), same frame
    offsets              float32 [K, 2]       roof - footprint (dx, dy) in tile pixels
    heights              float32 [K]          building height, metres
    off_nadir_tan        float32 [1]          tan of the image off-nadir angle (PBC)
    offset_angle_sincos  float32 [2]          (sin, cos) of the image offset angle (PBC)

Modules switched off at training time (e.g. LOFT-FOA without ROFE/PBC/height) still export every
output; ``modules`` in the metadata says which outputs are learned, and the core falls back (footprint =
roof shifted by offset; angles from offsets) for the others.

Pixel values are at the model's ``gsd_m``: the core resamples windows to that GSD before inference.
"""

from __future__ import annotations

import json
import math
import numbers
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Dict, List, Mapping, Optional, Tuple

from .options import FOOTPRINT_SOURCES, TTA_CHOICES

SCHEMA_VERSION = 1
SCHEMA_KEY = "mlsbrn_schema_version"
METADATA_KEY = "mlsbrn_metadata"

INPUT_NAME = "image"
#: The optional score floor input (a scalar with a default; see the module docstring).
MIN_SCORE_NAME = "min_score"
OUTPUT_NAMES: List[str] = [
    "boxes",
    "scores",
    "roof_masks",
    "footprint_masks",
    "offsets",
    "heights",
    "off_nadir_tan",
    "offset_angle_sincos",
]

#: Shapes and units of every output, written into the metadata and checked against the graph.
OUTPUT_SPECS: Dict[str, Dict[str, str]] = {
    "boxes": {"shape": "[K, 4]", "units": "px (x1, y1, x2, y2), building box"},
    "scores": {"shape": "[K]", "units": "probability"},
    "roof_masks": {"shape": "[K, 1, M, M]", "units": "probability, building-box frame"},
    "footprint_masks": {"shape": "[K, 1, M, M]", "units": "probability, building-box frame"},
    "offsets": {"shape": "[K, 2]", "units": "px (dx, dy), roof - footprint"},
    "heights": {"shape": "[K]", "units": "m"},
    "off_nadir_tan": {"shape": "[1]", "units": "tan(off_nadir)"},
    "offset_angle_sincos": {"shape": "[2]", "units": "(sin, cos) of offset angle, image axes"},
}

MODULE_NAMES = ("roof_mask", "offset", "rofe", "height", "pbc")


class ModelContractError(ValueError):
    """The file is not an mlsbrn model, or its metadata does not follow a known schema."""


@dataclass
class Normalisation:
    """Per-channel normalisation applied inside the graph: ``(x - mean) / std`` on 0..255 values."""

    mean: List[float] = field(default_factory=lambda: [123.675, 116.28, 103.53])
    std: List[float] = field(default_factory=lambda: [58.395, 57.12, 57.375])
    in_graph: bool = True


#: Footprint sources a model may name as its best (``roof_height`` needs the image's view, not the model's).
MODEL_FOOTPRINT_SOURCES = tuple(s for s in FOOTPRINT_SOURCES if s != "roof_height")
#: Numbers of test-time copies of a tile (:mod:`mlsbrn_geo.tta`; allowed values: :mod:`mlsbrn_geo.options`).
MODEL_TTA_CHOICES = TTA_CHOICES


@dataclass
class ModelMetadata:
    """Everything the core needs to know to run a model, embedded in the ONNX file.

    Attributes:
        model_name, model_version: identity of the model.
        tile_size: input height = width, pixels.
        channels: number of input channels (3, RGB order).
        gsd_m: ground sampling distance the model was trained at, metres per pixel.
        score_threshold: default detection threshold, 0..1.
        mask_threshold: default mask binarisation threshold, 0..1.
        mask_size: M, the side of the predicted masks.
        max_building_px: largest building box (side, pixels at ``gsd_m``) the model is meant to see,
            incl. the roof offset; the core sizes tile overlaps from it.
        modules: which heads were trained (names from :data:`MODULE_NAMES`) -> bool.
        normalisation: see :class:`Normalisation`.
        outputs: output name -> shape/units (defaults to :data:`OUTPUT_SPECS`).
        training: free-form summary of the training data and schedule.
        architecture: free-form summary (backbone, FPN width, head sizes).
        footprint_source: the footprint source the model scores best with (``rofe`` or ``roof_offset``,
            measured by whoever exported it); the core uses it when the caller names none.
        tta: how many mirrored/turned copies of each tile the core runs and fuses by default (1, 2, 4 or
            8; :mod:`mlsbrn_geo.tta`), as measured by whoever exported it; 1 for models that name none.
    """

    model_name: str
    model_version: str
    tile_size: int
    gsd_m: float
    channels: int = 3
    score_threshold: float = 0.5
    mask_threshold: float = 0.5
    mask_size: int = 28
    max_building_px: int = 256
    modules: Dict[str, bool] = field(default_factory=lambda: {m: True for m in MODULE_NAMES})
    normalisation: Normalisation = field(default_factory=Normalisation)
    outputs: Dict[str, Dict[str, str]] = field(default_factory=lambda: dict(OUTPUT_SPECS))
    training: Dict[str, Any] = field(default_factory=dict)
    architecture: Dict[str, Any] = field(default_factory=dict)
    footprint_source: str = "rofe"
    tta: int = 1
    schema_version: int = SCHEMA_VERSION

    # ---------------------------------------------------------------------------------------------
    def to_props(self) -> Dict[str, str]:
        """The ``metadata_props`` entries (key -> string) to embed in the ONNX file."""
        d = asdict(self)
        return {SCHEMA_KEY: str(self.schema_version), METADATA_KEY: json.dumps(d, sort_keys=True)}

    @classmethod
    def from_props(cls, props: Mapping[str, str], source: str = "model") -> ModelMetadata:
        """Parse and validate ``metadata_props``; raise :class:`ModelContractError` with a fix."""
        if SCHEMA_KEY not in props or METADATA_KEY not in props:
            raise ModelContractError(
                f"{source} is an ONNX file but not an mlsbrn model (no '{SCHEMA_KEY}' / '{METADATA_KEY}' "
                "metadata). Export models with `mlsbrn-train export`, or pass a model made by it."
            )
        try:
            version = int(props[SCHEMA_KEY])
        except (ValueError, TypeError):
            raise ModelContractError(
                f"{source}: schema version {str(props[SCHEMA_KEY])[:20]!r} is not an integer; re-export the model"
            ) from None
        if version != SCHEMA_VERSION:
            raise ModelContractError(
                f"{source} uses mlsbrn model schema {version}; this mlsbrn-geo reads schema {SCHEMA_VERSION}. "
                "Upgrade mlsbrn-geo or re-export the model with a matching `mlsbrn-train`."
            )
        try:
            raw = json.loads(props[METADATA_KEY])
        except (json.JSONDecodeError, RecursionError) as exc:
            raise ModelContractError(
                f"{source}: '{METADATA_KEY}' is not valid JSON ({str(exc)[:80]}); re-export the model"
            ) from None
        return cls.from_dict(raw, source=source)

    @classmethod
    def from_dict(cls, raw: Mapping[str, Any], source: str = "model") -> ModelMetadata:
        """Build from the parsed JSON after checking every known field's type and bounds (:data:`FIELD_RULES`)."""
        if not isinstance(raw, Mapping):
            raise ModelContractError(
                f"{source}: '{METADATA_KEY}' must be a JSON object, not {type(raw).__name__}; re-export the model"
            )
        for key in ("model_name", "model_version", "tile_size", "gsd_m"):
            if key not in raw:
                raise ModelContractError(f"{source}: metadata lacks required field '{key}'")
        problems = metadata_problems(raw)
        if problems:
            raise ModelContractError(f"{source}: invalid mlsbrn metadata: " + "; ".join(problems))
        known = {f for f in cls.__dataclass_fields__}
        kwargs = {k: v for k, v in raw.items() if k in known}
        if isinstance(kwargs.get("normalisation"), Mapping):
            kwargs["normalisation"] = Normalisation(**kwargs["normalisation"])
        meta = cls(**kwargs)
        meta.validate(source)
        return meta

    def validate(self, source: str = "model") -> None:
        """Check types and value ranges; raise :class:`ModelContractError` naming the fields."""
        problems = metadata_problems(asdict(self))
        if not problems:
            missing = [o for o in OUTPUT_NAMES if o not in self.outputs]
            if missing:
                problems.append(f"outputs lack {missing}")
        if problems:
            raise ModelContractError(f"{source}: invalid mlsbrn metadata: " + "; ".join(problems))

    def module_on(self, name: str) -> bool:
        return bool(self.modules.get(name, False))


# --------------------------------------------------------------------------------------------------
# The metadata schema: each field's type and bounds
# --------------------------------------------------------------------------------------------------


def _integer(lo: int, hi: int) -> Callable[[Any], Optional[str]]:
    def check(v: Any) -> Optional[str]:
        if isinstance(v, bool) or not isinstance(v, numbers.Integral):
            return f"must be an integer, not {v!r}"[:120]
        return None if lo <= int(v) <= hi else f"{v} is outside [{lo}, {hi}]"

    return check


def _real(lo: float, hi: float, open_lo: bool = False) -> Callable[[Any], Optional[str]]:
    def check(v: Any) -> Optional[str]:
        if isinstance(v, bool) or not isinstance(v, numbers.Real):
            return f"must be a number, not {v!r}"[:120]
        f = float(v)
        ok = math.isfinite(f) and (lo < f if open_lo else lo <= f) and f <= hi
        return None if ok else f"{v} is outside {'(' if open_lo else '['}{lo:g}, {hi:g}]"

    return check


def _text(max_len: int = 200) -> Callable[[Any], Optional[str]]:
    def check(v: Any) -> Optional[str]:
        if not isinstance(v, str) or not v.strip():
            return f"must be a non-empty string, not {v!r}"[:120]
        return None if len(v) <= max_len else f"is {len(v)} characters long (at most {max_len})"

    return check


def _one_of(choices: Tuple[Any, ...]) -> Callable[[Any], Optional[str]]:
    def check(v: Any) -> Optional[str]:
        ok = not isinstance(v, (bool, dict, list)) and v in choices
        return None if ok else f"{v!r} is not one of {', '.join(map(str, choices))}"[:160]

    return check


def _object(v: Any) -> Optional[str]:
    return None if isinstance(v, Mapping) else f"must be a JSON object, not {type(v).__name__}"


def _modules(v: Any) -> Optional[str]:
    if not isinstance(v, Mapping):
        return f"must be a JSON object of module name -> true/false, not {type(v).__name__}"
    unknown = [str(k)[:30] for k in v if k not in MODULE_NAMES]
    if unknown:
        return f"unknown modules {unknown} (known: {', '.join(MODULE_NAMES)})"
    bad = [str(k) for k, on in v.items() if not isinstance(on, bool)]
    return f"modules {bad} must be true or false" if bad else None


def _numbers(v: Any, positive: bool) -> bool:
    return (
        isinstance(v, list)
        and 1 <= len(v) <= 4
        and all(
            isinstance(x, numbers.Real) and not isinstance(x, bool) and math.isfinite(float(x)) for x in v
        )
        and (not positive or all(float(x) > 0 for x in v))
    )


def _normalisation(v: Any) -> Optional[str]:
    if not isinstance(v, Mapping):
        return f"must be a JSON object with mean, std, in_graph, not {type(v).__name__}"
    unknown = [str(k)[:30] for k in v if k not in ("mean", "std", "in_graph")]
    if unknown:
        return f"unknown keys {unknown} (known: mean, std, in_graph)"
    if "mean" in v and not _numbers(v["mean"], False):
        return "mean must be a list of 1 to 4 finite numbers"
    if "std" in v and not _numbers(v["std"], True):
        return "std must be a list of 1 to 4 positive numbers"
    if "in_graph" in v and not isinstance(v["in_graph"], bool):
        return "in_graph must be true or false"
    return None


def _outputs(v: Any) -> Optional[str]:
    if not isinstance(v, Mapping) or not all(isinstance(x, Mapping) for x in v.values()):
        return "must be a JSON object of output name -> {shape, units}"
    return None


#: Field -> check (``None`` when the value is fine, else what is wrong). A model's tile is at most
#: :data:`MAX_TILE_SIZE` px: one tile's input and masks must fit in memory.
MAX_TILE_SIZE = 4096
FIELD_RULES: Dict[str, Callable[[Any], Optional[str]]] = {
    "model_name": _text(),
    "model_version": _text(),
    "tile_size": _integer(32, MAX_TILE_SIZE),
    "gsd_m": _real(0.0, 100.0, open_lo=True),
    "channels": _one_of((3,)),
    "score_threshold": _real(0.0, 1.0),
    "mask_threshold": _real(0.0, 1.0),
    "mask_size": _integer(2, 512),
    "max_building_px": _integer(0, 1_000_000),
    "modules": _modules,
    "normalisation": _normalisation,
    "outputs": _outputs,
    "training": _object,
    "architecture": _object,
    "footprint_source": _one_of(MODEL_FOOTPRINT_SOURCES),
    "tta": _one_of(MODEL_TTA_CHOICES),
    "schema_version": _integer(SCHEMA_VERSION, SCHEMA_VERSION),
}


def metadata_problems(raw: Mapping[str, Any]) -> List[str]:
    """What is wrong with the known fields of a metadata object (empty when nothing)."""
    out = []
    for key, rule in FIELD_RULES.items():
        if key in raw:
            problem = rule(raw[key])
            if problem:
                out.append(f"{key} {problem}")
    return out
