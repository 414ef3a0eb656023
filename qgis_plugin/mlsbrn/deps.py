"""The core (``mlsbrn_geo``) for the plugin: the copy inside the plugin zip first, and what QGIS's Python lacks.

Imports nothing from QGIS, and from the core only its standard-library module :mod:`mlsbrn_geo.deps`, so
that it works (and says what is missing) in a QGIS whose Python lacks the core's compiled dependencies.
The plugin never installs anything itself: it shows the command (whole, copyable).
"""

from __future__ import annotations

import importlib.util
import os
import sys
from dataclasses import dataclass
from types import ModuleType
from typing import List, Optional

HERE = os.path.dirname(os.path.abspath(__file__))
#: where ``qgis_plugin/build_zip.py`` puts the pure-Python core inside the plugin
BUNDLED_CORE = os.path.join(HERE, "core")
#: a checkout of the project, when the plugin is run from one (``qgis_plugin/mlsbrn`` in it)
CHECKOUT = os.path.dirname(os.path.dirname(HERE))


@dataclass(frozen=True)
class Status:
    """What keeps the plugin from running: the unusable packages (``"name (why)"``), the message, the command."""

    missing: List[str]
    text: str = ""
    command: str = ""

    @property
    def ok(self) -> bool:
        return not self.missing


def use_bundled_core() -> bool:
    """Put the core shipped inside the plugin first on ``sys.path``; False when the plugin has none."""
    if not os.path.isdir(os.path.join(BUNDLED_CORE, "mlsbrn_geo")):
        return False
    if BUNDLED_CORE not in sys.path:
        sys.path.insert(0, BUNDLED_CORE)
    return True


def _core_deps() -> Optional[ModuleType]:
    use_bundled_core()
    try:
        from mlsbrn_geo import deps
    except ImportError:
        return None
    return deps


def _checkout_deps() -> Optional[ModuleType]:
    """``mlsbrn_geo/deps.py`` of the checkout the plugin runs from, loaded alone (it is standard library only)."""
    path = os.path.join(CHECKOUT, "mlsbrn_geo", "deps.py")
    if not os.path.isfile(os.path.join(CHECKOUT, "pyproject.toml")) or not os.path.isfile(path):
        return None
    spec = importlib.util.spec_from_file_location("_mlsbrn_checkout_deps", path)
    if spec is None or spec.loader is None:
        return None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def status() -> Status:
    """Import-check every package the core needs (the same answer for the message bar, dialog and algorithms)."""
    deps = _core_deps()
    if deps is None:
        return _core_missing()
    missing = deps.check(import_modules=True)
    text = deps.message(missing)
    return Status([str(m) for m in missing], text, deps.command_of(text))


def _core_missing() -> Status:
    what = "mlsbrn_geo (not installed)"
    checkout = _checkout_deps()
    if checkout is None:
        text = (
            "MLS-BRN 3D Buildings cannot run: its core (the Python package mlsbrn_geo) is neither inside "
            f"the plugin nor in QGIS's Python ({sys.exec_prefix}). Install the plugin from its zip "
            "(Plugins > Manage and Install Plugins > Install from ZIP): the zip contains the core. Build it "
            "in a checkout of mlsbrn-geo with: python3 qgis_plugin/build_zip.py"
        )
        return Status([what], text, "")
    python = checkout.python_executable()
    others = checkout.check(import_modules=True)
    commands = [checkout.pip_command([CHECKOUT], python, no_deps=True)]
    if others:
        commands.append(checkout.install_command(others, python=python))
    command = " && ".join(commands)
    listed = ", ".join([what, *(str(m) for m in others)])
    text = (
        f"MLS-BRN 3D Buildings cannot run: missing from QGIS's Python ({python}): {listed}. "
        "Install them with this command (the core from this checkout; or install the plugin from its zip, "
        f"which contains the core), then restart QGIS:\n{command}"
    )
    return Status([what, *(str(m) for m in others)], text, command)
