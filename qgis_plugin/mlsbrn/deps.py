"""Which of the Python packages the plugin needs are missing from QGIS's Python, and how to install them.

This module imports nothing from QGIS or from the core, so that it works (and can be tested) in any
Python. The plugin never installs anything itself: it shows :func:`install_command` to the user.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import shutil
import sys
import sysconfig
from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple


@dataclass(frozen=True)
class Requirement:
    """One Python package the plugin needs: its import name, pip name and (on Debian/Ubuntu) apt name."""

    module: str
    pip: str
    apt: Optional[str] = None
    min_version: Optional[Tuple[int, ...]] = None


@dataclass(frozen=True)
class Missing:
    """A requirement that cannot be used, and why (``not installed``, a too-old version, an import error)."""

    requirement: Requirement
    reason: str

    def __str__(self) -> str:
        return f"{self.requirement.module} ({self.reason})"


#: What the core (``mlsbrn_geo``) needs at run time, in the order the message lists them. The
#: geospatial stack comes from the operating system where it can (Debian's GDAL bindings), the rest from pip.
REQUIREMENTS: Tuple[Requirement, ...] = (
    Requirement("mlsbrn_geo", "mlsbrn-geo"),
    Requirement("onnxruntime", "onnxruntime"),
    Requirement("numpy", "numpy", "python3-numpy", (1, 24)),
    Requirement("shapely", "shapely>=2.0", "python3-shapely", (2, 0)),
    Requirement("rasterio", "rasterio", "python3-rasterio", (1, 3)),
    Requirement("pyproj", "pyproj", "python3-pyproj", (3, 4)),
    Requirement("geopandas", "geopandas", "python3-geopandas", (0, 12)),
    Requirement("cv2", "opencv-python-headless", "python3-opencv"),
    Requirement("tqdm", "tqdm", "python3-tqdm"),
)


def _version_tuple(text: str) -> Tuple[int, ...]:
    parts = []
    for piece in text.split("."):
        digits = "".join(ch for ch in piece if ch.isdigit())
        if not digits:
            break
        parts.append(int(digits))
        if len(digits) != len(piece):
            break
    return tuple(parts)


def check(requirements: Sequence[Requirement] = REQUIREMENTS, import_modules: bool = False) -> List[Missing]:
    """Return the requirements that are missing or unusable.

    With ``import_modules=False`` only presence is checked (cheap: at QGIS start-up). With ``True``
    every module is imported, which also catches broken installs (e.g. numpy 2 under GDAL built for
    numpy 1: "numpy.dtype size changed") and too-old versions.
    """
    missing: List[Missing] = []
    for req in requirements:
        try:
            found = importlib.util.find_spec(req.module) is not None
        except (ImportError, ValueError):
            found = False
        if not found:
            missing.append(Missing(req, "not installed"))
            continue
        if not import_modules:
            continue
        try:
            module = importlib.import_module(req.module)
        except Exception as exc:  # any failure to import makes the package unusable
            first_line = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            missing.append(Missing(req, f"import failed: {first_line}"))
            continue
        if req.min_version is not None:
            version = str(getattr(module, "__version__", "0"))
            if _version_tuple(version) < req.min_version:
                wanted = ".".join(str(v) for v in req.min_version)
                missing.append(Missing(req, f"version {version} is older than {wanted}"))
    return missing


def python_executable() -> str:
    """The command that runs QGIS's own Python (inside QGIS, ``sys.executable`` may be the QGIS binary)."""
    exe = sys.executable or ""
    if os.path.basename(exe).lower().startswith("python"):
        return exe
    if os.name == "nt":
        candidate = os.path.join(sys.exec_prefix, "python.exe")
        return candidate if os.path.exists(candidate) else "python"
    candidate = os.path.join(sys.exec_prefix, "bin", "python3")
    return candidate if os.path.exists(candidate) else "python3"


def _in_virtualenv() -> bool:
    return sys.prefix != getattr(sys, "base_prefix", sys.prefix)


def _externally_managed() -> bool:
    """True for an OS-managed Python (PEP 668, e.g. Debian 12) where pip needs an explicit opt-in."""
    if _in_virtualenv():
        return False
    stdlib = sysconfig.get_paths().get("stdlib", "")
    return bool(stdlib) and os.path.exists(os.path.join(stdlib, "EXTERNALLY-MANAGED"))


def _numpy_major() -> Optional[int]:
    try:
        from importlib.metadata import version

        return _version_tuple(version("numpy"))[0]
    except Exception:
        return None


def _quote(arg: str) -> str:
    if all(ch.isalnum() or ch in "-_./=:" for ch in arg):
        return arg
    return f'"{arg}"'


def install_command(missing: Sequence[Missing], use_apt: Optional[bool] = None) -> str:
    """The one shell command that installs everything in ``missing`` into QGIS's Python ("" if nothing).

    On a Debian/Ubuntu system Python (``apt-get`` present, not a virtualenv) the geospatial packages
    come from apt (pip wheels of rasterio/GDAL would clash with QGIS's own GDAL); everything else
    comes from pip, with ``numpy<2`` pinned where numpy 1 is installed so pip cannot replace it.
    """
    if not missing:
        return ""
    if use_apt is None:
        use_apt = (
            sys.platform.startswith("linux") and shutil.which("apt-get") is not None and not _in_virtualenv()
        )

    # apt only for packages that are absent: a too-old or broken apt package is replaced from pip
    def from_apt(m: Missing) -> bool:
        return bool(use_apt and m.requirement.apt and m.reason == "not installed")

    apt = [m.requirement.apt for m in missing if from_apt(m)]
    pip = [m.requirement.pip for m in missing if not from_apt(m)]
    commands = []
    if apt:
        commands.append("sudo apt-get install -y " + " ".join(apt))
    if pip:
        args = [python_executable(), "-m", "pip", "install"]
        if not _in_virtualenv():
            args.append("--user")
        if _externally_managed():
            args.append("--break-system-packages")
        if _numpy_major() == 1 and "numpy" not in pip:
            args.append("numpy<2")
        args.extend(pip)
        commands.append(" ".join(_quote(a) for a in args))
    return " && ".join(commands)


def message(missing: Sequence[Missing]) -> str:
    """A user-facing text: what is missing and the command that installs it."""
    if not missing:
        return ""
    what = ", ".join(str(m) for m in missing)
    return (
        f"MLS-BRN 3D Buildings cannot run: missing from QGIS's Python: {what}. "
        f"Install with: {install_command(missing)} — then restart QGIS."
    )
