"""What a graphical front end (the QGIS plugin) needs from the core, as plain data and functions.

* :data:`RECONSTRUCT_OPTIONS`: every option of :func:`mlsbrn_geo.api.reconstruct` a front end offers,
  with its parameter name, label, kind, choices and default, built from the options record
  (:mod:`mlsbrn_geo.options`). The QGIS algorithm and its quick dialog are both built from this one list,
  so they cannot offer different options.
* :func:`reconstruct_kwargs`: the front end's values (choice indices, empty = unset) -> ``reconstruct``'s
  keyword arguments.
* :func:`for_gui`: a core error message without the CLI/API spellings (``--pixel-coords``,
  ``angle_mode='metadata'``) a QGIS user cannot type anywhere, with the option labels they can see.
* :func:`progress_text`: readable progress ("tile 3 of 12, 1013 buildings so far").
* :func:`image_problem`: why an image cannot be reconstructed (no georeference, ...), before a run starts.

Standard library only at import time (the plugin lists its parameters in a QGIS that lacks the core's
compiled dependencies).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any, Dict, Mapping, Optional, Tuple

from .options import SPECS, Spec

#: the GeoPackage layers a run writes, in the order a front end adds them (the last is drawn on top):
#: (layer name, display name)
RESULT_LAYERS: Tuple[Tuple[str, str], ...] = (("buildings", "Buildings"), ("roofs", "Roofs"))
HEIGHT_FIELD = "height_m"
#: the 3D extrusion of a footprint, metres (QGIS expression)
EXTRUSION_EXPRESSION = f'coalesce("{HEIGHT_FIELD}", 0)'


@dataclass(frozen=True)
class Option:
    """One option of a reconstruction as a front end shows it.

    ``kind``: ``enum`` (``choices`` of (label, core value); the value is the choice's index), ``number``
    (``minimum``..``maximum``, ``unit``), ``file`` (``extension``) or ``raster`` (a raster layer / file).
    ``optional`` options may stay empty (``None``): the core then decides (e.g. the model's threshold);
    ``empty_text`` says what empty means; ``integer`` numbers are whole.
    """

    name: str
    kwarg: str
    label: str
    kind: str
    default: Any = None
    choices: Tuple[Tuple[str, Any], ...] = ()
    minimum: Optional[float] = None
    maximum: Optional[float] = None
    unit: str = ""
    optional: bool = False
    extension: str = ""
    empty_text: str = ""
    integer: bool = False

    def value(self, index_or_number: Any) -> Any:
        """The core's value for a front-end value (an enum index, a number, a path; None/"" = unset)."""
        if index_or_number is None or index_or_number == "":
            if not self.optional and self.default is None:
                raise ValueError(f"{self.label}: a value is required")
            index_or_number = self.default
            if index_or_number is None:
                return None
        if self.kind == "enum":
            index = int(index_or_number)
            if not 0 <= index < len(self.choices):
                raise ValueError(f"{self.label}: choice {index} is not one of 0..{len(self.choices) - 1}")
            return self.choices[index][1]
        if self.kind == "number":
            number = float(index_or_number)
            if (self.minimum is not None and number < self.minimum) or (
                self.maximum is not None and number > self.maximum
            ):
                raise ValueError(f"{self.label}: {number:g} is outside {self.minimum:g}..{self.maximum:g}")
            return int(round(number)) if self.integer else number
        return str(index_or_number)

    def label_of(self, core_value: Any) -> Optional[str]:
        """The choice label of a core value (None if it is not one of the choices)."""
        for label, value in self.choices:
            if value == core_value:
                return label
        return None


def _from_spec(spec: Spec) -> Option:
    """The front-end form of one option of :class:`~mlsbrn_geo.options.ReconstructOptions`."""
    gui = spec.gui
    assert gui is not None
    if gui.kind == "enum":
        default = [v for _, v in gui.labels].index(spec.default)
        return Option(gui.name, spec.name, gui.label, "enum", default=default, choices=gui.labels)
    low, high = gui.widget_range or spec.bounds or (None, None)
    return Option(
        gui.name, spec.name, gui.label, gui.kind, default=spec.default, minimum=low, maximum=high,
        unit=gui.unit, optional=spec.optional and spec.default is None, empty_text=gui.empty_text,
        integer=spec.kind is int,
    )  # fmt: skip


#: The model (``reconstruct``'s ``model`` argument), then every option of the record that a GUI shows.
RECONSTRUCT_OPTIONS: Tuple[Option, ...] = (
    Option("MODEL", "model", "Model (ONNX; empty = embedded default model)", "file", optional=True,
           extension="onnx", empty_text="embedded default model"),
    *(_from_spec(spec) for spec in SPECS if spec.gui is not None),
)  # fmt: skip

OPTIONS_BY_NAME: Dict[str, Option] = {o.name: o for o in RECONSTRUCT_OPTIONS}
OPTIONS_BY_KWARG: Dict[str, Option] = {o.kwarg: o for o in RECONSTRUCT_OPTIONS}


def reconstruct_kwargs(values: Mapping[str, Any]) -> Dict[str, Any]:
    """``{option name: front-end value}`` -> keyword arguments of :func:`mlsbrn_geo.api.reconstruct`.

    Options missing from ``values`` take their defaults; unknown names are an error (a typo would
    otherwise be ignored silently).
    """
    unknown = sorted(set(values) - set(OPTIONS_BY_NAME))
    if unknown:
        raise ValueError(f"unknown reconstruction options: {', '.join(unknown)}")
    return {o.kwarg: o.value(values.get(o.name)) for o in RECONSTRUCT_OPTIONS}


# ---- messages ------------------------------------------------------------------------------------------
_HINT = re.compile(r"\s*\((?:CLI|API)[^()]*\)")
_ASSIGN = re.compile(r"\b([a-z_]+)=(?:'([^']*)'|([\w.]+))")
_PASS_BOTH = re.compile(r"\bpass ([a-z_]+) and ([a-z_]+)\b")
_PASS_ONE = re.compile(r"\bpass ([a-z_]+)\b(?!=)")
_PASS_FLAG = re.compile(r"\bpass --([a-z][a-z-]*) (\S+)")
_IDENTIFIER = re.compile(r"(?<!['\w])([a-z]+(?:_[a-z0-9]+)+)\b(?!['\w])")
#: phrases about options QGIS does not have, and what a QGIS user does instead
_QGIS_INSTEAD = (
    (re.compile(r"(?:\s*\(e\.g\. gdal_translate[^)]*\))?\s*or pass pixel_coords=True[^;.]*"),
     " first (Raster > Projections > Assign Projection, or Raster > Georeferencer) and save it as a GeoTIFF"),
    (re.compile(r"pass bands=R,G,B[^;.]*"), "make a three-band RGB copy first (Raster > Conversion > "
     "Translate, or Build Virtual Raster with the red, green and blue bands)"),
    (re.compile(r"pass overwrite=True"), "choose another output file"),
    (re.compile(r"pass a model exported by `mlsbrn-train export` with --model PATH\.onnx"),
     "choose a model exported by `mlsbrn-train export` as Model"),
    (re.compile(r"pass --model PATH\.onnx"), "choose an existing .onnx file as Model"),
)  # fmt: skip


def _label(name: str) -> str:
    option = OPTIONS_BY_KWARG.get(name)
    return f"'{option.label}'" if option is not None else name


def for_gui(message: str) -> str:
    """A core error message as a QGIS user can act on it: option labels instead of keyword arguments, no
    CLI spellings. ``angle_mode='metadata'`` -> ``'View angles' = 'Image metadata / overrides'``."""
    text = message
    for pattern, replacement in _QGIS_INSTEAD:
        text = pattern.sub(replacement, text)
    text = _HINT.sub("", text)

    def assign(match: re.Match) -> str:
        option = OPTIONS_BY_KWARG.get(match.group(1))
        if option is None:
            return match.group(0)
        raw = match.group(2) if match.group(2) is not None else match.group(3)
        shown = option.label_of(raw) if option.choices else None
        return f"{_label(option.kwarg)} = '{shown if shown is not None else raw}'"

    text = _PASS_FLAG.sub(
        lambda m: (
            f"set {_label(m.group(1).replace('-', '_'))} to {m.group(2)}"
            if m.group(1).replace("-", "_") in OPTIONS_BY_KWARG
            else m.group(0)
        ),
        text,
    )
    text = _ASSIGN.sub(assign, text)
    text = _PASS_BOTH.sub(
        lambda m: (
            f"set {_label(m.group(1))} and {_label(m.group(2))}"
            if m.group(1) in OPTIONS_BY_KWARG and m.group(2) in OPTIONS_BY_KWARG
            else m.group(0)
        ),
        text,
    )
    text = _PASS_ONE.sub(
        lambda m: f"set {_label(m.group(1))}" if m.group(1) in OPTIONS_BY_KWARG else m.group(0), text
    )
    # what is left of keyword names (snake_case, never plain words such as "model"): their labels
    return _IDENTIFIER.sub(
        lambda m: _label(m.group(1)) if m.group(1) in OPTIONS_BY_KWARG else m.group(0), text
    )


def progress_text(done: int, total: int, message: str = "") -> str:
    """Readable progress of the core's callback: ``tile 3 of 12: 1013 buildings so far``."""
    if total <= 0:
        return message
    if done <= 0:
        return f"{total} tile{'s' if total != 1 else ''} to run"
    head = f"tile {min(done, total)} of {total}"
    if message.endswith(" buildings") and message.split()[0].isdigit():
        return f"{head}: {message} so far"
    return f"{head}: {message}" if message else head


def cancelled_text(output: str = "") -> str:
    """The info-level line a front end shows when the user cancelled a run."""
    where = f" ({output} was not written)" if output else ""
    return f"Reconstruction cancelled{where}."


# ---- checks before a run -------------------------------------------------------------------------------
def image_problem(path: str, layer_crs: str = "") -> str:
    """Why ``path`` cannot be reconstructed ("" when it can), checked by opening it as a run would.

    ``layer_crs`` is the CRS the front end's layer shows (e.g. ``EPSG:32633``): a CRS set only in a QGIS
    project is not in the file, and the core reads the file.
    """
    from .errors import MlsbrnError
    from .raster import RasterSource

    try:
        with RasterSource(path):
            return ""
    except MlsbrnError as exc:
        text = for_gui(str(exc))
        if layer_crs and "no CRS" in text:
            text += (
                f". The layer's CRS ({layer_crs}) is set in QGIS only, not in the file: save the layer "
                "as a GeoTIFF with it (Export > Save As...) and use that"
            )
        return text
