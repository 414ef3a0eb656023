"""Which packages the core needs are missing from a Python (QGIS's), and the one command that installs them.

Standard library only, and imported without the rest of the core, so that the QGIS plugin can ask it in
a QGIS whose Python lacks numpy 2-era wheels, onnxruntime or shapely 2. Nothing is installed here: the
plugin shows :func:`install_command` to the user (whole, copyable).

The interpreter named is the one QGIS really runs, found from ``sys.exec_prefix``: inside QGIS
``sys.executable`` is not trustworthy (the QGIS binary, or a ``python3`` shim of another Python found
first on ``PATH``, e.g. pyenv's).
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
    """One Python package the core needs: its import name, pip name and (on Debian/Ubuntu) apt name."""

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


#: The compiled packages the core needs at run time, in the order the message lists them (the core itself
#: is pure Python and ships inside the plugin). The geospatial stack comes from the operating system where
#: it can (built against QGIS's GDAL), the rest from pip.
REQUIREMENTS: Tuple[Requirement, ...] = (
    Requirement("onnxruntime", "onnxruntime"),
    Requirement("numpy", "numpy", "python3-numpy", (1, 24)),
    Requirement("shapely", "shapely>=2.0,<2.1", "python3-shapely", (2, 0)),
    Requirement("rasterio", "rasterio", "python3-rasterio", (1, 3)),
    Requirement("pyproj", "pyproj", "python3-pyproj", (3, 4)),
    Requirement("geopandas", "geopandas", "python3-geopandas", (0, 12)),
    Requirement("cv2", "opencv-python-headless", "python3-opencv"),
    Requirement("tqdm", "tqdm", "python3-tqdm"),
)


def version_tuple(text: str) -> Tuple[int, ...]:
    """``"2.0.1rc1"`` -> ``(2, 0, 1)``: the leading numeric parts of a version string."""
    parts = []
    for piece in text.split("."):
        digits = ""
        for ch in piece:
            if not ch.isdigit():
                break
            digits += ch
        if not digits:
            break
        parts.append(int(digits))
        if len(digits) != len(piece):
            break
    return tuple(parts)


def check(requirements: Sequence[Requirement] = REQUIREMENTS, import_modules: bool = True) -> List[Missing]:
    """The requirements that are missing or unusable.

    With ``import_modules=True`` every module is imported, which also catches broken installs (numpy 2
    under a GDAL built for numpy 1: "numpy.dtype size changed") and too-old versions; ``False`` only
    looks for them (cheap, but then the message may list fewer packages than a run needs).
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
            if version_tuple(version) < req.min_version:
                wanted = ".".join(str(v) for v in req.min_version)
                missing.append(Missing(req, f"version {version} is older than {wanted}"))
    return missing


def python_executable(
    exec_prefix: Optional[str] = None,
    version: Optional[Tuple[int, int]] = None,
    windows: Optional[bool] = None,
) -> str:
    """The interpreter of the running Python, from ``sys.exec_prefix`` (not ``sys.executable``).

    POSIX: ``PREFIX/bin/python3`` when it is the same file as ``PREFIX/bin/python3.X`` (the running
    version), else ``python3.X``; Windows (OSGeo4W, the standalone installer): ``PREFIX\\python.exe``.
    Only when none of these exists is ``sys.executable`` used.
    """
    prefix = sys.exec_prefix if exec_prefix is None else exec_prefix
    major, minor = sys.version_info[:2] if version is None else version
    if windows is None:
        windows = os.name == "nt"
    if windows:
        candidates = [os.path.join(prefix, name) for name in ("python.exe", "python3.exe")]
    else:
        exact = os.path.join(prefix, "bin", f"python{major}.{minor}")
        generic = os.path.join(prefix, "bin", f"python{major}")
        if os.path.exists(exact) and os.path.exists(generic):
            same = os.path.realpath(exact) == os.path.realpath(generic)
            candidates = [generic if same else exact]
        else:
            candidates = [exact, generic, os.path.join(prefix, "bin", "python")]
    for candidate in candidates:
        if os.path.exists(candidate):
            return candidate
    return sys.executable or ("python" if windows else "python3")


def in_virtualenv() -> bool:
    """True when the running Python is a virtualenv (then pip needs neither ``--user`` nor an opt-in)."""
    return sys.prefix != getattr(sys, "base_prefix", sys.prefix)


def externally_managed() -> bool:
    """True for an OS-managed Python (PEP 668, e.g. Debian 12) where pip needs ``--break-system-packages``."""
    if in_virtualenv():
        return False
    stdlib = sysconfig.get_paths().get("stdlib", "")
    return bool(stdlib) and os.path.exists(os.path.join(stdlib, "EXTERNALLY-MANAGED"))


def numpy_major() -> Optional[int]:
    """The installed numpy's major version (None without numpy)."""
    try:
        from importlib.metadata import version

        return version_tuple(version("numpy"))[0]
    except Exception:
        return None


def has_pip() -> bool:
    """True when this Python can run ``-m pip``."""
    try:
        return importlib.util.find_spec("pip") is not None
    except (ImportError, ValueError):
        return False


def quote(arg: str) -> str:
    """Quote one shell argument where needed (the same quoting works in bash and Windows cmd)."""
    if arg and all(ch.isalnum() or ch in "-_./=:\\" for ch in arg):
        return arg
    return f'"{arg}"'


def pip_command(packages: Sequence[str], python: Optional[str] = None, no_deps: bool = False) -> str:
    """``PYTHON -m pip install [--user] [--break-system-packages] [--no-deps] PACKAGES`` for this Python."""
    args = [python or python_executable(), "-m", "pip", "install"]
    if not in_virtualenv():
        args.append("--user")
    if externally_managed():
        args.append("--break-system-packages")
    if no_deps:
        args.append("--no-deps")
    args.extend(packages)
    return " ".join(quote(a) for a in args)


def install_command(
    missing: Sequence[Missing], use_apt: Optional[bool] = None, python: Optional[str] = None
) -> str:
    """The one shell command that installs everything in ``missing`` into this Python ("" if nothing).

    On a Debian/Ubuntu system Python (``apt-get`` present, not a virtualenv) packages that are absent come
    from apt (pip wheels of rasterio/GDAL would clash with QGIS's own GDAL); too-old or broken ones and the
    rest from pip, with ``numpy<2`` pinned where numpy 1 is installed so that pip cannot replace it.
    """
    if not missing:
        return ""
    if use_apt is None:
        use_apt = (
            sys.platform.startswith("linux") and shutil.which("apt-get") is not None and not in_virtualenv()
        )

    def from_apt(m: Missing) -> bool:
        return bool(use_apt and m.requirement.apt and m.reason == "not installed")

    apt = [m.requirement.apt or "" for m in missing if from_apt(m)]
    pip = [m.requirement.pip for m in missing if not from_apt(m)]
    if pip and use_apt and not has_pip():  # Debian's Python has no pip until python3-pip is installed
        apt.append("python3-pip")
    commands = []
    if apt:
        commands.append("sudo apt-get install -y " + " ".join(apt))
    if pip:
        if numpy_major() == 1 and not any(p.startswith("numpy") for p in pip):
            pip.insert(0, "numpy<2")
        commands.append(pip_command(pip, python))
    return " && ".join(commands)


def message(missing: Sequence[Missing], python: Optional[str] = None) -> str:
    """What is missing, from which interpreter, and (on its own last line) the command that installs it."""
    if not missing:
        return ""
    python = python or python_executable()
    what = ", ".join(str(m) for m in missing)
    return (
        f"MLS-BRN 3D Buildings cannot run: missing from QGIS's Python ({python}): {what}. "
        f"Install with this command, then restart QGIS:\n{install_command(missing, python=python)}"
    )


def command_of(text: str) -> str:
    """The install command in a :func:`message` text (its last line), "" if the text has none."""
    lines = text.strip().splitlines()
    return lines[-1] if len(lines) > 1 else ""
