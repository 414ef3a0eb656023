"""The options of a reconstruction: one record with their defaults, allowed values and checks.

:class:`ReconstructOptions` is what :func:`mlsbrn_geo.api.reconstruct` runs with (its keyword arguments
build one), what ``mlsbrn reconstruct`` parses (:func:`add_arguments` generates the flags, choices,
defaults and help) and what the QGIS plugin shows (:data:`mlsbrn_geo.frontend.RECONSTRUCT_OPTIONS` is
built from each option's :class:`Gui` part). An option is declared once, as a field of the record with
its :class:`Spec` (the allowed values live here and nowhere else); a test fails when one lacks its CLI
flag or neither shows in the plugin nor says why not.

Standard library only at import time (the plugin lists its parameters in a QGIS that lacks the core's
compiled dependencies).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import numbers
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

from .errors import InputError

#: Footprint regularisation methods (:mod:`mlsbrn_geo.regularise`).
REGULARISE_METHODS: Tuple[str, ...] = ("right_angles", "right_angles_diagonals", "any_angle", "none")
#: Where footprints come from: the ROFE mask, the roof moved back by the predicted offset, or by the
#: offset that the predicted height and the image's view imply (once the view is known).
FOOTPRINT_SOURCES: Tuple[str, ...] = ("rofe", "roof_offset", "roof_height")
#: Where the image angles come from: the model (PBC), the image metadata / overrides, or metadata when
#: complete and the model otherwise.
ANGLE_MODES: Tuple[str, ...] = ("predicted", "metadata", "auto")
#: Numbers of test-time copies of a tile (:mod:`mlsbrn_geo.tta`); 1 = off.
TTA_CHOICES: Tuple[int, ...] = (1, 2, 4, 8)
#: onnxruntime execution providers by their short names (``--providers cuda``).
PROVIDER_NAMES: Dict[str, str] = {"cpu": "CPU", "cuda": "CUDA", "tensorrt": "Tensorrt"}
#: The most tiles a run plans without ``max_tiles`` raised (CLI: ``--max-tiles``): about 40 minutes of
#: the default model (one copy per tile) on a 2-core CPU, a 17000 x 17000 px image at the model's GSD.
DEFAULT_MAX_TILES = 5000


def parse_bands(text: str) -> List[int]:
    """``"3,2,1"`` or ``"1"`` -> 1-based band numbers; :class:`InputError` otherwise."""
    try:
        bands = [int(b) for b in text.split(",")]
    except ValueError:
        bands = []
    if len(bands) not in (1, 3) or min(bands) < 1:
        raise InputError(f"--bands {text[:40]!r}: give band numbers like 3,2,1 or 1")
    return bands


def parse_providers(text: str) -> List[str]:
    """``"cuda,cpu"`` -> ``["cuda", "cpu"]`` (names are checked when the model session opens)."""
    return [p.strip() for p in text.split(",") if p.strip()]


@dataclass(frozen=True)
class Cli:
    """How an option is spelled on the command line; ``parse`` turns its text into the value."""

    flag: str
    help: str
    metavar: Optional[str] = None
    parse: Optional[Callable[[str], Any]] = None


@dataclass(frozen=True)
class Gui:
    """How a graphical front end shows an option (see :class:`mlsbrn_geo.frontend.Option`).

    ``kind``: ``enum`` (``labels``: (label, value) for every allowed value, in the order shown),
    ``number`` (``widget_range``: the widget's range, inside the option's bounds) or ``raster``.
    """

    name: str
    label: str
    kind: str
    labels: Tuple[Tuple[str, Any], ...] = ()
    widget_range: Optional[Tuple[float, float]] = None
    unit: str = ""
    empty_text: str = ""


@dataclass(frozen=True)
class Spec:
    """One option: its value type, allowed values or bounds, and its CLI and GUI forms.

    ``optional``: ``None`` is allowed (the model or the image decides); ``bounds``: inclusive
    ``(lo, hi)`` (``hi`` excluded with ``hi_open``); ``what``: words the error message adds after the
    name; ``gui`` is ``None`` for an option no GUI offers, with the reason in ``not_in_gui``;
    ``recorded``: written to the run record's ``parameters``.
    """

    name: str
    default: Any
    kind: type
    cli: Cli
    gui: Optional[Gui] = None
    not_in_gui: str = ""
    choices: Tuple[Any, ...] = ()
    choice_note: str = ""
    bounds: Optional[Tuple[float, float]] = None
    hi_open: bool = False
    what: str = ""
    optional: bool = False
    recorded: bool = True

    @property
    def label(self) -> str:
        """The name as messages write it: ``tolerance_m (CLI: --tolerance)``."""
        return f"{self.name} (CLI: {self.cli.flag}){self.what}"

    def check(self, value: Any) -> None:
        """:class:`InputError` naming the option when ``value`` is not allowed."""
        if value is None and (self.optional or self.default is None):
            return
        if self.choices:
            if value not in self.choices:
                shown = ", ".join(map(str, self.choices))
                raise InputError(f"{self.name}={value!r}: choose one of {shown}{self.choice_note}")
        elif self.bounds is not None:
            check_number(self.label, value, self.bounds[0], self.bounds[1], self.hi_open)


def check_number(
    name: str, value: Any, lo: float = -math.inf, hi: float = math.inf, hi_open: bool = False
) -> None:
    """``value`` a finite number in ``[lo, hi]`` (``[lo, hi)`` with ``hi_open``), else :class:`InputError`."""
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
    ok = (
        ok
        and math.isfinite(float(value))
        and lo <= float(value)
        and (float(value) < hi if hi_open else float(value) <= hi)
    )
    if not ok:
        bound = f"[{lo:g}, {hi:g}{')' if hi_open else ']'}" if math.isfinite(hi) else f">= {lo:g}"
        raise InputError(f"{name} = {value!r}: give a finite number {bound}")


def _option(default: Any, kind: type, cli: Cli, **spec: Any) -> Any:
    """A record field whose metadata holds the rest of its :class:`Spec`."""
    return field(default=default, metadata={"spec": dict(kind=kind, cli=cli, **spec)})


@dataclass(frozen=True)
class ReconstructOptions:
    """Every option of a reconstruction (see :func:`mlsbrn_geo.api.reconstruct` for their meaning).

    Values are checked by :meth:`validate` (before any file is opened); :meth:`from_kwargs` builds
    one from :func:`~mlsbrn_geo.api.reconstruct`'s keyword arguments, :func:`from_args` from the CLI's.
    Field order is the order a GUI shows them.
    """

    score_threshold: Optional[float] = _option(
        None, float, Cli("--score-threshold", "detection score threshold (default: the model's)"),
        bounds=(0.0, 1.0), optional=True,
        gui=Gui("SCORE_THRESHOLD", "Score threshold (empty = the model's)", "number", empty_text="the model's"),
    )  # fmt: skip
    regularise: str = _option(
        "right_angles", str, Cli("--regularise", "footprint regularisation"), choices=REGULARISE_METHODS,
        gui=Gui("REGULARISE", "Footprint regularisation", "enum", labels=(
            ("Right angles", "right_angles"),
            ("Right angles and diagonals", "right_angles_diagonals"),
            ("Any angle", "any_angle"),
            ("None (mask outline, simplified)", "none"),
        )),
    )  # fmt: skip
    tolerance_m: float = _option(
        1.0, float, Cli("--tolerance", "simplification tolerance, metres", "M"), bounds=(0.0, 1000.0),
        gui=Gui("TOLERANCE", "Regularisation tolerance (m)", "number", widget_range=(0.0, 50.0), unit="m"),
    )  # fmt: skip
    min_area_m2: float = _option(
        10.0, float, Cli("--min-area", "smallest footprint kept, m2", "M2"), bounds=(0.0, math.inf),
        gui=Gui("MIN_AREA", "Minimum footprint area (m²)", "number", widget_range=(0.0, 1e6), unit="m²"),
    )  # fmt: skip
    footprint_source: Optional[str] = _option(
        None, str, Cli(
            "--footprint-source",
            "footprint from the ROFE mask (rofe), the roof shifted back by the predicted offset "
            "(roof_offset), or by the offset implied by the predicted height and the image's view angles "
            "(roof_height); default: the one the model names (mlsbrn info: footprint_source)",
        ), choices=FOOTPRINT_SOURCES, optional=True,
        gui=Gui("FOOTPRINT_SOURCE", "Footprint source", "enum", labels=(
            ("The model's choice", None),
            ("Footprint head (ROFE)", "rofe"),
            ("Roof shifted back by its offset", "roof_offset"),
            ("Roof shifted back by the offset its height implies (needs view angles)", "roof_height"),
        )),
    )  # fmt: skip
    angle_mode: str = _option(
        "auto", str, Cli(
            "--angle-mode",
            "image angles from the model (predicted), the image metadata, or metadata when present; "
            "metadata angles also give every roof offset its direction",
        ), choices=ANGLE_MODES,
        gui=Gui("ANGLE_MODE", "View angles", "enum", labels=(
            ("Auto (image metadata if present, else predicted)", "auto"),
            ("Predicted from the image", "predicted"),
            ("Image metadata / overrides", "metadata"),
        )),
    )  # fmt: skip
    min_height_m: float = _option(
        4.0, float, Cli(
            "--min-height",
            "lowest building, metres: with the image's view metadata each model offset, projected onto "
            "the view, is at least this building's, so a too-short one cannot leave a footprint on its "
            "roof (0 = the model's lengths)",
            "M",
        ), bounds=(0.0, 1000.0),
        gui=Gui("MIN_HEIGHT", "Lowest building (m), with view metadata", "number", widget_range=(0.0, 100.0),
                unit="m"),
    )  # fmt: skip
    tta: Optional[int] = _option(
        None, int, Cli(
            "--tta",
            "test-time augmentation: run the model on N mirrored/turned copies of each tile and fuse them "
            "(1 = off, 2, 4, 8; N model runs per tile); default: the model's (mlsbrn info: tta)", "N",
        ), choices=TTA_CHOICES, choice_note=" (1 = off)", optional=True,
        gui=Gui("TTA", "Test-time augmentation", "enum", labels=(
            ("The model's choice", None),
            ("Off: 1 run per tile (fastest)", 1),
            ("2 copies: the tile and its half turn", 2),
            ("4 copies: + both mirrors", 4),
            ("8 copies: every mirror and quarter turn", 8),
        )),
    )  # fmt: skip
    off_nadir_deg: Optional[float] = _option(
        None, float, Cli("--off-nadir", "off-nadir angle at the ground (override)", "DEG"),
        bounds=(0.0, 90.0), hi_open=True, what=", the angle at the ground in degrees", optional=True,
        gui=Gui("OFF_NADIR", "Off-nadir angle override (degrees from vertical)", "number",
                widget_range=(0.0, 89.0), unit="°", empty_text="from the image"),
    )  # fmt: skip
    sensor_azimuth_deg: Optional[float] = _option(
        None, float, Cli("--azimuth", "sensor azimuth, bearing ground->sensor (override)", "DEG"),
        bounds=(-360.0, 360.0), what=", degrees clockwise from north", optional=True,
        gui=Gui("SENSOR_AZIMUTH", "Sensor azimuth override (degrees clockwise from north)", "number",
                widget_range=(0.0, 360.0), unit="°", empty_text="from the image"),
    )  # fmt: skip
    dem: Optional[str] = _option(
        None, str, Cli("--dem", "DEM raster for CityJSON base elevations", "DEM.tif"), optional=True,
        recorded=False, gui=Gui("DEM", "Terrain model (DEM)", "raster", empty_text="none"),
    )  # fmt: skip
    max_tiles: Optional[int] = _option(
        DEFAULT_MAX_TILES, int, Cli(
            "--max-tiles",
            f"most tiles a run may plan (default {DEFAULT_MAX_TILES}; mlsbrn info IMAGE shows a run's estimate)",
            "N",
        ), bounds=(1, math.inf), optional=True,
        gui=Gui("MAX_TILES", "Most tiles a run may plan (a safety limit)", "number",
                widget_range=(1, 10_000_000)),
    )  # fmt: skip
    bands: Optional[Sequence[int]] = _option(
        None, list, Cli("--bands", "band numbers to use as red, green, blue (or one band)", "R,G,B",
                        parse_bands), optional=True,
        not_in_gui="a QGIS user makes a three-band RGB copy (Raster > Conversion > Translate)",
    )  # fmt: skip
    pixel_coords: bool = _option(
        False, bool, Cli("--pixel-coords", "accept an image without georeference"),
        not_in_gui="QGIS results are map layers: the plugin needs a georeferenced image",
    )  # fmt: skip
    out_crs: Any = _option(
        None, object, Cli("--out-crs", "output CRS, e.g. EPSG:4326 (default: the image's)", "CRS"),
        optional=True, not_in_gui="QGIS reprojects layers itself; results keep the image's CRS",
    )  # fmt: skip
    tile_overlap_px: Optional[int] = _option(
        None, int, Cli("--overlap", "tile overlap in model pixels (default: model's)", "PX"),
        bounds=(0, 1_000_000), optional=True,
        not_in_gui="an expert setting: the model's overlap fits its biggest building",
    )  # fmt: skip
    threads: Optional[int] = _option(
        None, int, Cli("--threads", "onnxruntime intra-op threads"), bounds=(1, 1024), optional=True,
        not_in_gui="QGIS runs onnxruntime with its default threads",
    )  # fmt: skip
    providers: Optional[Sequence[str]] = _option(
        None, list, Cli("--providers", "onnxruntime providers, e.g. cuda,cpu (default cpu)", "LIST",
                        parse_providers), optional=True,
        not_in_gui="QGIS runs on the CPU provider",
    )  # fmt: skip

    @classmethod
    def from_kwargs(cls, options: Optional[ReconstructOptions] = None, **kwargs: Any) -> ReconstructOptions:
        """``options`` (default: the defaults) with ``kwargs`` replacing fields; a typo is a TypeError."""
        unknown = sorted(set(kwargs) - set(OPTION_NAMES))
        if unknown:
            raise TypeError(
                f"unknown reconstruct option(s) {', '.join(unknown)}; the options are {', '.join(OPTION_NAMES)}"
            )
        return dataclasses.replace(options or cls(), **kwargs)

    def validate(self) -> ReconstructOptions:
        """Check every value (before any file is opened); :class:`InputError` names the bad one."""
        for spec in SPECS:
            spec.check(getattr(self, spec.name))
        return self

    def recorded(self) -> Dict[str, Any]:
        """The values the run record's ``parameters`` keep (lists for sequences)."""
        out: Dict[str, Any] = {}
        for spec in SPECS:
            if spec.recorded:
                value = getattr(self, spec.name)
                out[spec.name] = list(value or []) if spec.name == "providers" else value
        return out


SPECS: Tuple[Spec, ...] = tuple(
    Spec(name=f.name, default=f.default, **f.metadata["spec"]) for f in dataclasses.fields(ReconstructOptions)
)
SPECS_BY_NAME: Dict[str, Spec] = {s.name: s for s in SPECS}
OPTION_NAMES: Tuple[str, ...] = tuple(s.name for s in SPECS)


def _check_gui_labels() -> None:
    """Every enum's labels name exactly its allowed values (plus ``None`` when optional)."""
    for spec in SPECS:
        if spec.gui is not None and spec.gui.kind == "enum":
            shown = [v for _, v in spec.gui.labels]
            allowed = [*((None,) if spec.optional else ()), *spec.choices]
            if sorted(shown, key=repr) != sorted(allowed, key=repr):
                raise AssertionError(f"option {spec.name}: GUI labels {shown} differ from {allowed}")


_check_gui_labels()


def add_arguments(parser: argparse.ArgumentParser, names: Optional[Sequence[str]] = None) -> None:
    """Add the CLI flags of ``names`` (default: every option) to ``parser``, with ``dest`` = field name."""
    for spec in SPECS if names is None else [SPECS_BY_NAME[n] for n in names]:
        cli = spec.cli
        shown = spec.default is not None and spec.kind is not bool and "default" not in cli.help
        kw: Dict[str, Any] = {
            "dest": spec.name,
            "help": f"{cli.help} (default {spec.default})" if shown else cli.help,
        }
        if spec.kind is bool:
            kw.update(action="store_true")
        else:
            kw.update(default=spec.default, metavar=cli.metavar)
            if cli.parse is None and spec.kind in (int, float):
                kw["type"] = spec.kind
            if spec.choices:
                kw["choices"] = spec.choices
                if spec.kind is str:
                    kw.pop("metavar")
        parser.add_argument(cli.flag, **kw)


def from_args(args: argparse.Namespace, names: Optional[Sequence[str]] = None) -> ReconstructOptions:
    """The options a parsed command line gives (flags of :func:`add_arguments`; text parsed here)."""
    values: Dict[str, Any] = {}
    for spec in SPECS if names is None else [SPECS_BY_NAME[n] for n in names]:
        value = getattr(args, spec.name)
        if spec.cli.parse is not None and isinstance(value, str):
            value = spec.cli.parse(value)
        values[spec.name] = value
    return ReconstructOptions.from_kwargs(**values)
