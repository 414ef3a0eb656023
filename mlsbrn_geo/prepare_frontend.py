"""What a GUI front end (the QGIS plugin's "Prepare training dataset") needs around
:func:`mlsbrn_geo.prepare.prepare_dataset`: its parameters' labels, the keyword arguments from the
front end's plain values, and the core's messages in the front end's words.

Standard library only (importable where the core's compiled dependencies are missing, like
:mod:`mlsbrn_geo.frontend`).
"""

from __future__ import annotations

import re
from typing import Any, Dict, Mapping, Optional

from . import frontend

#: parameter name -> label, in the order a front end shows them
LABELS: Dict[str, str] = {
    "INPUT": "Image",
    "FOOTPRINTS": "Footprint layer",
    "HEIGHT_FIELD": "Height field (metres)",
    "LEVELS_FIELD": "Levels field (storeys)",
    "STOREY_M": "Storey height (m)",
    "ROOFS": "Roof layer",
    "VAL_FRACTION": "Validation fraction",
    "USE_VIEW": "Derive offsets from view angles",
    "OFFSETS_FROM_IMAGE": "Find roof offsets in the image",
    "MODEL": "Model whose tiling is used",
    "OUTPUT": "Dataset folder",
}
STOREY_M_DEFAULT = 3.0
STOREY_M_MAX = 20.0  # prepare_dataset accepts (0, 20]
VAL_FRACTION_DEFAULT = 0.1
VAL_FRACTION_MAX = 0.5

_OUTPUT = f"'{LABELS['OUTPUT']}'"
#: the CLI's spellings in prepare's messages, and what a front-end user does instead
_INSTEAD = (
    (re.compile(r"say which with --layer NAME"), "choose one of them as the layer"),
    (
        re.compile(r"pass --val-fraction 0, a smaller --tile-size, or a larger area"),
        f"set '{LABELS['VAL_FRACTION']}' to 0, or use a model with smaller tiles or a larger area",
    ),
    (re.compile(r"pass --val-fraction 0"), f"set '{LABELS['VAL_FRACTION']}' to 0"),
    (re.compile(r"leave out --offsets-from-image"), f"untick '{LABELS['OFFSETS_FROM_IMAGE']}'"),
    (re.compile(r"--offsets-from-image"), f"'{LABELS['OFFSETS_FROM_IMAGE']}'"),
    (re.compile(r"a smaller --tile-size"), "a model with smaller tiles"),
    (re.compile(r" even with --overwrite"), ""),
    (re.compile(r"pass --overwrite to replace it"), f"choose another {_OUTPUT}"),
    (re.compile(r"give a new folder name with -o"), f"choose another {_OUTPUT}"),
    (re.compile(r"choose another -o\b"), f"choose another {_OUTPUT}"),
)


def _text(values: Mapping[str, Any], key: str) -> Optional[str]:
    value = values.get(key)
    text = "" if value is None else str(value).strip()
    return text or None


def prepare_kwargs(values: Mapping[str, Any]) -> Dict[str, Any]:
    """The arguments of :func:`~mlsbrn_geo.prepare.prepare_dataset` from a front end's values.

    ``values`` is keyed by the names of :data:`LABELS`: ``INPUT`` (image file), ``FOOTPRINTS`` and
    ``ROOFS`` (vector files), ``HEIGHT_FIELD`` / ``LEVELS_FIELD`` (field names; ``""``, ``None`` or a
    missing key: none), ``STOREY_M`` (m), ``VAL_FRACTION``, ``USE_VIEW``, ``OFFSETS_FROM_IMAGE``, ``MODEL`` (file or empty:
    the embedded default model), ``OUTPUT`` (folder). A front end's output replaces an earlier dataset
    there (``overwrite``); the core still refuses any other non-empty folder. Values are checked by
    ``prepare_dataset`` itself.
    """
    return {
        "image": _text(values, "INPUT"),
        "footprints": _text(values, "FOOTPRINTS"),
        "out_dir": _text(values, "OUTPUT"),
        "height_field": _text(values, "HEIGHT_FIELD"),
        "levels_field": _text(values, "LEVELS_FIELD"),
        "storey_m": float(values.get("STOREY_M", STOREY_M_DEFAULT)),
        "roofs": _text(values, "ROOFS"),
        "val_fraction": float(values.get("VAL_FRACTION", VAL_FRACTION_DEFAULT)),
        "use_view": bool(values.get("USE_VIEW", True)),
        "offsets_from_image": bool(values.get("OFFSETS_FROM_IMAGE", False)),
        "model": _text(values, "MODEL"),
        "overwrite": True,
    }


def for_gui(message: str) -> str:
    """A one-line core error of ``prepare`` in a front end's words: parameter labels instead of CLI flags
    (``pass --val-fraction 0`` -> ``set 'Validation fraction' to 0``); the rest stays as it is."""
    text = message
    for pattern, replacement in _INSTEAD:
        text = pattern.sub(replacement, text)
    return frontend.for_gui(text)


def cancelled_text(output: str = "") -> str:
    """The info-level line a front end shows when the user cancelled a preparation."""
    where = f" ({output} was not written)" if output else ""
    return f"Dataset preparation cancelled{where}."


def summary_text(report: Any) -> str:
    """The lines a front end logs after a run: the report's summary, then its notes."""
    return "\n".join([report.summary(), *(f"note: {w}" for w in report.warnings)])
