"""The ONNX contract between ``training/`` (which exports) and the core (which runs).

An mlsbrn model is an ONNX file whose ``metadata_props`` hold two entries:

* ``mlsbrn_schema_version``: the schema version as a decimal string (this module knows :data:`SCHEMA_VERSION`);
* ``mlsbrn_metadata``: a JSON object, described by :class:`ModelMetadata`.

Graph input (one tile, batch of one)::

    image   float32 [1, 3, H, W]   RGB, values 0..255 (8-bit scale); normalisation happens inside
                                   the graph (recorded in ``normalisation`` for information).
                                   H = W = ``tile_size``.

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
from dataclasses import asdict, dataclass, field
from typing import Any, Dict, List, Mapping

SCHEMA_VERSION = 1
SCHEMA_KEY = "mlsbrn_schema_version"
METADATA_KEY = "mlsbrn_metadata"

INPUT_NAME = "image"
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
MODEL_FOOTPRINT_SOURCES = ("rofe", "roof_offset")
#: Numbers of test-time copies of a tile (:mod:`mlsbrn_geo.tta`).
MODEL_TTA_CHOICES = (1, 2, 4, 8)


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
        except ValueError:
            raise ModelContractError(
                f"{source}: schema version {props[SCHEMA_KEY]!r} is not an integer"
            ) from None
        if version != SCHEMA_VERSION:
            raise ModelContractError(
                f"{source} uses mlsbrn model schema {version}; this mlsbrn-geo reads schema {SCHEMA_VERSION}. "
                "Upgrade mlsbrn-geo or re-export the model with a matching `mlsbrn-train`."
            )
        try:
            raw = json.loads(props[METADATA_KEY])
        except json.JSONDecodeError as exc:
            raise ModelContractError(f"{source}: '{METADATA_KEY}' is not valid JSON ({exc})") from None
        return cls.from_dict(raw, source=source)

    @classmethod
    def from_dict(cls, raw: Mapping[str, Any], source: str = "model") -> ModelMetadata:
        required = {"model_name": str, "model_version": str, "tile_size": int, "gsd_m": (int, float)}
        for key, typ in required.items():
            if key not in raw:
                raise ModelContractError(f"{source}: metadata lacks required field '{key}'")
            if not isinstance(raw[key], typ):
                raise ModelContractError(
                    f"{source}: metadata field '{key}' has the wrong type ({raw[key]!r})"
                )
        known = {f for f in cls.__dataclass_fields__}
        kwargs = {k: v for k, v in raw.items() if k in known}
        if isinstance(kwargs.get("normalisation"), Mapping):
            kwargs["normalisation"] = Normalisation(**kwargs["normalisation"])
        meta = cls(**kwargs)
        meta.validate(source)
        return meta

    def validate(self, source: str = "model") -> None:
        """Check value ranges; raise :class:`ModelContractError` naming the field."""
        problems = []
        if self.tile_size < 32:
            problems.append(f"tile_size {self.tile_size} < 32")
        if not (0 < float(self.gsd_m) < 100):
            problems.append(f"gsd_m {self.gsd_m} outside (0, 100) m")
        if self.channels != 3:
            problems.append(f"channels {self.channels} != 3")
        for name in ("score_threshold", "mask_threshold"):
            v = getattr(self, name)
            if not (0.0 <= float(v) <= 1.0):
                problems.append(f"{name} {v} outside [0, 1]")
        missing = [o for o in OUTPUT_NAMES if o not in self.outputs]
        if missing:
            problems.append(f"outputs lack {missing}")
        unknown = [m for m in self.modules if m not in MODULE_NAMES]
        if unknown:
            problems.append(f"unknown modules {unknown}")
        if self.footprint_source not in MODEL_FOOTPRINT_SOURCES:
            problems.append(
                f"footprint_source {self.footprint_source!r} (a model can name {', '.join(MODEL_FOOTPRINT_SOURCES)})"
            )
        if self.tta not in MODEL_TTA_CHOICES:
            problems.append(f"tta {self.tta!r} (choose one of {', '.join(map(str, MODEL_TTA_CHOICES))})")
        if problems:
            raise ModelContractError(f"{source}: invalid mlsbrn metadata: " + "; ".join(problems))

    def module_on(self, name: str) -> bool:
        return bool(self.modules.get(name, False))
