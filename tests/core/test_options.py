"""The options record: one declaration per option, read by the API, the CLI and the QGIS plugin."""

from __future__ import annotations

import argparse
import ast
from pathlib import Path

import pytest

from mlsbrn_geo import frontend, options
from mlsbrn_geo.cli import build_parser
from mlsbrn_geo.errors import InputError
from mlsbrn_geo.options import OPTION_NAMES, SPECS, ReconstructOptions

PLUGIN = Path(__file__).resolve().parents[2] / "qgis_plugin" / "mlsbrn"


def _subparser(name: str) -> argparse.ArgumentParser:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[name]


def test_every_option_is_a_flag_of_mlsbrn_reconstruct_with_the_records_default():
    p = _subparser("reconstruct")
    dests = {a.dest: a for a in p._actions}
    missing = [n for n in OPTION_NAMES if n not in dests]
    assert missing == [], f"options without a flag of mlsbrn reconstruct: {missing}"
    args = p.parse_args(["in.tif", "-o", "out.gpkg"])
    assert options.from_args(args) == ReconstructOptions()
    for spec in SPECS:
        if spec.choices:
            assert tuple(dests[spec.name].choices) == spec.choices, spec.name


def test_cli_values_reach_the_record():
    p = _subparser("reconstruct")
    argv = ["in.tif", "-o", "o.gpkg", "--tolerance", "2.5", "--tta", "2", "--bands", "3,2,1"]
    argv += ["--providers", "cuda,cpu", "--regularise", "none", "--pixel-coords", "--max-tiles", "7"]
    opts = options.from_args(p.parse_args(argv))
    assert (opts.tolerance_m, opts.tta, opts.bands, opts.regularise) == (2.5, 2, [3, 2, 1], "none")
    assert opts.providers == ["cuda", "cpu"] and opts.pixel_coords is True and opts.max_tiles == 7
    with pytest.raises(SystemExit):  # argparse refuses a value outside the record's choices
        p.parse_args(["in.tif", "-o", "o.gpkg", "--tta", "3"])
    with pytest.raises(InputError, match="--bands '0,1': give band numbers"):
        options.from_args(p.parse_args(["in.tif", "-o", "o.gpkg", "--bands", "0,1"]))


def test_every_option_is_in_the_plugin_or_says_why_not():
    for spec in SPECS:
        assert (spec.gui is None) == bool(spec.not_in_gui), (
            f"option {spec.name}: give it a Gui(...) so the QGIS plugin offers it, or say in not_in_gui "
            "why QGIS users do not need it"
        )
    shown = {o.kwarg for o in frontend.RECONSTRUCT_OPTIONS}
    assert shown == {s.name for s in SPECS if s.gui is not None} | {"model"}


def test_gui_ranges_lie_inside_the_records_bounds():
    for spec in SPECS:
        if spec.gui is not None and spec.gui.widget_range is not None:
            lo, hi = spec.gui.widget_range
            assert spec.bounds[0] <= lo < hi <= spec.bounds[1], spec.name
            spec.check(lo)
            spec.check(hi)


def _function(tree: ast.AST, name: str) -> ast.FunctionDef:
    return next(n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef) and n.name == name)


def _kinds_handled(fn: ast.FunctionDef) -> set:
    """The ``option.kind == "..."`` strings a function tests."""
    out = set()
    for node in ast.walk(fn):
        if (
            isinstance(node, ast.Compare)
            and isinstance(node.left, ast.Attribute)
            and node.left.attr == "kind"
        ):
            out |= {c.value for c in node.comparators if isinstance(c, ast.Constant)}
    return out


def _loops_over_the_table(fn: ast.FunctionDef) -> bool:
    return any(isinstance(n, ast.For) and "RECONSTRUCT_OPTIONS" in ast.unparse(n.iter) for n in ast.walk(fn))


def test_the_plugin_builds_its_parameters_and_dialog_from_the_table():
    """The Processing algorithm and the dialog add one parameter / widget per entry of the table, for
    every kind the table uses; its file and raster options are resolved by name before a run."""
    kinds = {o.kind for o in frontend.RECONSTRUCT_OPTIONS}
    alg = ast.parse((PLUGIN / "algorithms.py").read_text(encoding="utf-8"))
    dialog = ast.parse((PLUGIN / "dialog.py").read_text(encoding="utf-8"))
    for tree, loops, handlers in (
        (alg, ("initAlgorithm", "_values"), ("_parameter",)),
        (dialog, ("__init__", "parameters"), ("_widget",)),
    ):
        for name in loops:
            assert _loops_over_the_table(_function(tree, name)), name
        for name in handlers:
            assert kinds <= _kinds_handled(_function(tree, name)), (name, kinds)
    by_name = {o.name for o in frontend.RECONSTRUCT_OPTIONS if o.kind in ("file", "raster")}
    recon = next(n for n in ast.walk(alg) if isinstance(n, ast.ClassDef) and n.name == "ReconstructAlgorithm")
    prepare = ast.unparse(_function(recon, "prepareAlgorithm"))
    if "self._model_file(" in prepare:  # the algorithms' shared resolution of the model parameter
        prepare += ast.unparse(_function(alg, "_model_file"))
    missing = {name for name in by_name if f"self.{name}" not in prepare}
    assert not missing, missing


def test_reconstruct_keywords_build_the_record_and_typos_are_named():
    record = ReconstructOptions.from_kwargs(tolerance_m=2.0)
    assert record.tolerance_m == 2.0 and record.regularise == "right_angles"
    assert ReconstructOptions.from_kwargs(record, tta=2) == ReconstructOptions(tolerance_m=2.0, tta=2)
    with pytest.raises(TypeError, match="unknown reconstruct option.*tolerance"):
        ReconstructOptions.from_kwargs(tolerence_m=2.0)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"regularise": "curvy"}, "regularise='curvy': choose one of right_angles, "),
        ({"tta": 3}, r"tta=3: choose one of 1, 2, 4, 8 \(1 = off\)"),
        ({"tolerance_m": -1.0}, r"tolerance_m \(CLI: --tolerance\) = -1.0: give a finite number \[0, 1000\]"),
        ({"off_nadir_deg": 90.0}, r"off_nadir_deg \(CLI: --off-nadir\), the angle at the ground in degrees"),
        ({"max_tiles": 0}, r"max_tiles \(CLI: --max-tiles\) = 0: give a finite number >= 1"),
        ({"threads": True}, r"threads \(CLI: --threads\) = True"),
    ],
)
def test_validate_names_the_bad_value(kwargs, message):
    with pytest.raises(InputError, match=message):
        ReconstructOptions.from_kwargs(**kwargs).validate()


def test_allowed_values_have_one_home():
    from mlsbrn_geo import contract, regularise, tiling, tta, view

    assert regularise.METHODS is options.REGULARISE_METHODS
    assert tiling.FOOTPRINT_SOURCES is options.FOOTPRINT_SOURCES
    assert view.ANGLE_MODES is options.ANGLE_MODES
    assert tta.TTA_CHOICES is options.TTA_CHOICES is contract.MODEL_TTA_CHOICES
    assert set(contract.MODEL_FOOTPRINT_SOURCES) < set(options.FOOTPRINT_SOURCES)
