"""Atomic writes: outputs go to a temporary file beside the target and are renamed into place."""

from __future__ import annotations

import contextlib
import errno
import os
import tempfile
from pathlib import Path
from typing import Iterator, Union

from .errors import OutputError

PathLike = Union[str, "os.PathLike[str]"]


def check_writable(path: PathLike, overwrite: bool = False) -> Path:
    """Check that ``path`` can be written; raise :class:`OutputError` naming the problem and the fix."""
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if p.exists() and not overwrite:
        raise OutputError(f"{p} exists; pass overwrite=True (CLI: --overwrite) to replace it")
    if p.exists() and p.is_dir():
        raise OutputError(f"{p} is a folder; give a file name")
    if not parent.is_dir():
        raise OutputError(f"output folder {parent} does not exist; create it first")
    if not os.access(parent, os.W_OK):
        raise OutputError(f"output folder {parent} is not writable; choose another location")
    return p


@contextlib.contextmanager
def atomic_path(path: PathLike, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary path in the target's folder; on success rename it onto ``path``.

    On any error the temporary file is removed and nothing is left at ``path``. Writers that need a
    file name with the right extension (GDAL drivers) get one: the temporary name keeps the suffix.
    """
    target = check_writable(path, overwrite)
    fd, tmp_name = tempfile.mkstemp(
        prefix=f".{target.name}.", suffix=f".part{target.suffix}", dir=target.parent
    )
    os.close(fd)
    tmp = Path(tmp_name)
    tmp.unlink()  # writers create the file themselves (GDAL refuses to open an empty file as GPKG)
    try:
        yield tmp
        os.replace(tmp, target)
    except OSError as exc:
        _cleanup(tmp)
        if exc.errno == errno.ENOSPC:
            raise OutputError(
                f"disk full while writing {target}; free space or choose another location"
            ) from None
        raise
    except BaseException:
        _cleanup(tmp)
        raise


def _cleanup(tmp: Path) -> None:
    for extra in (tmp, Path(str(tmp) + "-journal"), Path(str(tmp) + "-wal"), Path(str(tmp) + "-shm")):
        with contextlib.suppress(FileNotFoundError):
            extra.unlink()
