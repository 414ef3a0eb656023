"""The core's layout rules (docs/contributing.md): short functions, a thin API module."""

from __future__ import annotations

import ast
from pathlib import Path
from typing import List, Tuple

import mlsbrn_geo

CORE = Path(mlsbrn_geo.__file__).resolve().parent
MAX_FUNCTION_LINES = 80
MAX_API_LINES = 250


def long_functions(root: Path, limit: int, skip: Tuple[str, ...] = ("synthetic",)) -> List[str]:
    """``path:line name (N lines)`` of every function or method under ``root`` longer than ``limit``
    lines (decorators and docstring included), outside the folders named in ``skip``."""
    found = []
    for path in sorted(root.rglob("*.py")):
        if set(path.relative_to(root).parts[:-1]) & set(skip):
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                first = min([node.lineno, *(d.lineno for d in node.decorator_list)])
                n = node.end_lineno - first + 1
                if n > limit:
                    found.append(f"{path.relative_to(root)}:{node.lineno} {node.name} ({n} lines)")
    return found


def test_no_core_function_is_longer_than_80_lines():
    assert long_functions(CORE, MAX_FUNCTION_LINES) == []


def test_the_checker_finds_a_long_function(tmp_path):
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_FUNCTION_LINES))
    (tmp_path / "m.py").write_text(f"def short():\n    pass\n\n\ndef long():\n{body}\n")
    (tmp_path / "synthetic").mkdir()
    (tmp_path / "synthetic" / "s.py").write_text(f"def skipped():\n{body}\n")
    assert long_functions(tmp_path, MAX_FUNCTION_LINES) == [f"m.py:5 long ({MAX_FUNCTION_LINES + 1} lines)"]


def test_api_module_is_thin():
    n = len((CORE / "api.py").read_text(encoding="utf-8").splitlines())
    assert n < MAX_API_LINES, f"mlsbrn_geo/api.py has {n} lines; move steps to mlsbrn_geo/pipeline.py"


def test_one_version_string():
    """pyproject.toml reads the version from ``mlsbrn_geo.__version__``; no other file writes one."""
    import re

    root = CORE.parent
    pyproject = (root / "pyproject.toml").read_text(encoding="utf-8")
    assert re.search(r'^dynamic = \["version"\]', pyproject, re.M)
    assert 'version = { attr = "mlsbrn_geo.__version__" }' in pyproject
    assert not re.search(r'^version = "', pyproject, re.M)  # no literal version
    assert re.fullmatch(r"\d+\.\d+\.\d+", mlsbrn_geo.__version__)
    training = (root / "training" / "mlsbrn_train" / "__init__.py").read_text(encoding="utf-8")
    assert "from mlsbrn_geo import __version__" in training and "__version__ =" not in training
