"""Atomic writes: outputs go to a temporary file beside the target and are renamed into place.

One file: :func:`atomic_path`. Several files of one run: :class:`OutputTransaction`, a context under which
every :func:`atomic_path` (and so every writer of the project) writes its temporary and defers the rename
to the end of the transaction, when all outputs are complete. The commit then renames every temporary onto
its target under a lock on each target folder; an old file is kept (as a hard link, or renamed aside)
until every new file is in place, and is put back if any rename fails. A failure or an interruption at
any point before or during the commit leaves all old files; after it, all new ones.

Without ``overwrite`` a target created by someone else while the run worked is not replaced: the rename
is an atomic "create only" (a hard link), and the run that comes second fails with a clear message.

Temporaries are named ``.NAME.mlsbrn-HOSTPID-TOKEN.part.EXT`` (NAME cut and ended by ``~`` where a
long name needs it) and old files kept aside ``....old.EXT``; those left by a killed run of this host
(its process is gone) are removed by the next run writing to the same folder, and an old file kept
aside is put back if its target is missing. Nothing else is ever removed.
"""

from __future__ import annotations

import contextlib
import contextvars
import errno
import os
import re
import secrets
import signal
import socket
import threading
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, List, Optional, Sequence, Union

from .errors import OutputError

PathLike = Union[str, "os.PathLike[str]"]

#: Extra files SQLite (GeoPackage) may create next to a database.
_SQLITE_EXTRAS = ("-journal", "-wal", "-shm")
#: Room kept in a temporary name for the longest SQLite extra.
_EXTRA_ROOM = max(len(s) for s in _SQLITE_EXTRAS)
_HOST = format(zlib.crc32(socket.gethostname().encode()) & 0xFFFF, "04x")
_TEMP_RE = re.compile(
    r"^\.(?P<stem>.*)\.mlsbrn-(?P<host>[0-9a-f]{4})(?P<pid>\d+)-[0-9a-f]+\.(?P<kind>part|old)[^/]*$"
)
#: Ends the NAME part of a temporary name that had to be cut short.
_CUT = "~"


def _name_max(folder: Path) -> int:
    try:
        return int(os.pathconf(folder, "PC_NAME_MAX"))
    except (OSError, ValueError, AttributeError):
        return 255


def _folder(p: Path) -> Path:
    return p.parent if str(p.parent) else Path(".")


def check_writable(path: PathLike, overwrite: bool = False) -> Path:
    """Check that ``path`` can be written; raise :class:`OutputError` naming the problem and the fix.

    Returns the resolved target (symbolic links followed, ``..`` removed).
    """
    raw = Path(path)
    if not str(path) or raw.name in ("", ".", ".."):
        raise OutputError(f"output {str(path)!r} is not a file name; give a path like out.gpkg")
    if str(path).startswith("/vsi"):
        raise OutputError(f"{path}: outputs are written to local files only; give a local path")
    folder = _folder(raw)
    limit = _name_max(folder) if folder.is_dir() else 255
    if len(os.fsencode(raw.name)) > limit:
        raise OutputError(
            f"output name {raw.name[:40]}... is {len(os.fsencode(raw.name))} bytes long; this file system "
            f"allows at most {limit}: choose a shorter name"
        )
    try:
        p = raw.resolve()
    except OSError as exc:
        raise OutputError(f"output {raw}: {exc.strerror or exc}; choose another path") from None
    parent = _folder(p)
    if p.exists() or p.is_symlink():
        if p.is_dir():
            raise OutputError(f"{raw} is a folder; give a file name")
        if not p.is_file():
            raise OutputError(
                f"{raw} exists and is not a regular file (a device, pipe or socket); give a file path"
            )
        if not overwrite:
            raise OutputError(f"{raw} exists; pass overwrite=True (CLI: --overwrite) to replace it")
    if not parent.is_dir():
        raise OutputError(f"output folder {_folder(raw)} does not exist; create it first")
    if not os.access(parent, os.W_OK):
        raise OutputError(f"output folder {_folder(raw)} is not writable; choose another location")
    return p


def check_outputs(
    outputs: Sequence[PathLike], overwrite: bool = False, inputs: Sequence[Optional[PathLike]] = ()
) -> List[Path]:
    """Check a run's outputs before any work: each writable, all different, none of them an input.

    ``inputs`` (the image, the model, a DEM; ``None`` and ``/vsi`` paths are skipped) are compared by
    resolved path and :func:`os.path.samefile`, so that no spelling of a path lets an output replace
    an input. Returns the resolved targets.
    """
    resolved: List[Path] = []
    for o in outputs:
        check_writable(o, overwrite=True)  # names, folders
        p = Path(o).resolve()
        for q, prev in zip(resolved, outputs):
            if p == q:
                raise OutputError(f"outputs {prev} and {o} are the same file; give each output its own name")
        for i in inputs:
            if i is None or str(i).startswith("/vsi") or not Path(i).exists():
                continue
            same = p == Path(i).resolve() or (p.exists() and os.path.samefile(p, i))
            if same:
                raise OutputError(f"output {o} is the input {i}; choose another output name")
        resolved.append(p)
    return [check_writable(o, overwrite) for o in outputs]


# ----------------------------------------------------------------------------------------------------
# Temporaries
# ----------------------------------------------------------------------------------------------------


def _temp_name(target: Path, kind: str) -> Path:
    """``.NAME.mlsbrn-HOSTPID-TOKEN.KIND.EXT`` beside ``target``, NAME cut so that the name stays legal."""
    suffix = target.suffix if len(target.suffix) <= 16 else ""
    tag = f".mlsbrn-{_HOST}{os.getpid()}-{secrets.token_hex(3)}.{kind}{suffix}"
    room = _name_max(target.parent) - _EXTRA_ROOM - len(tag) - 1
    name = os.fsencode(target.name)
    stem = target.name
    if len(name) > room or stem.endswith(_CUT):
        stem = name[: max(room - len(_CUT), 1)].decode("utf-8", "ignore") + _CUT
    return target.with_name(f".{stem}{tag}")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True
    return True


def clean_stale_temporaries(folder: PathLike) -> List[Path]:
    """Remove the temporaries that killed runs of this host left in ``folder``; returns what went.

    Only names of this module's pattern whose process no longer runs are touched. An old file that such
    a run had moved aside is put back when its target is missing (else removed: the target is newer).
    """
    removed: List[Path] = []
    try:
        names = os.listdir(folder)
    except OSError:
        return removed
    for name in names:
        m = _TEMP_RE.match(name)
        if not m or m["host"] != _HOST or int(m["pid"]) == os.getpid() or _alive(int(m["pid"])):
            continue
        p = Path(folder) / name
        with contextlib.suppress(OSError):
            if not p.is_file() or p.is_symlink():
                continue
            if m["kind"] == "old":  # an old file kept aside by a run killed while it committed
                if m["stem"].endswith(_CUT):
                    continue  # its target's name is unknown: keep it
                target = Path(folder) / m["stem"]
                if not target.exists():
                    os.rename(p, target)  # the old file back where it was
                    continue
            p.unlink()
            removed.append(p)
    return removed


def _cleanup(tmp: Path) -> None:
    for extra in (tmp, *(Path(str(tmp) + s) for s in _SQLITE_EXTRAS)):
        with contextlib.suppress(FileNotFoundError):
            extra.unlink()


def _disk_full(target: Path) -> OutputError:
    return OutputError(f"disk full while writing {target}; free space or choose another location")


# ----------------------------------------------------------------------------------------------------
# One file, or one of a transaction
# ----------------------------------------------------------------------------------------------------


@contextlib.contextmanager
def atomic_path(path: PathLike, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary path in the target's folder; on success rename it onto ``path``.

    On any error the temporary file is removed and nothing is left at ``path``. Writers that need a
    file name with the right extension (GDAL drivers) get one: the temporary name keeps the suffix.
    Inside an :class:`OutputTransaction` the rename waits for the transaction's commit.
    """
    tx = _CURRENT.get()
    target = check_writable(path, overwrite or (tx is not None and tx.overwrite))
    if tx is not None:
        tx._check_new(target, path)
    clean_stale_temporaries(target.parent)
    tmp = _temp_name(target, "part")
    try:
        yield tmp
        if not tmp.is_file():
            raise OutputError(f"the writer of {path} produced no file; nothing was written")
        if tx is not None:
            tx._add(target, tmp, path)
        else:
            single = OutputTransaction(overwrite=overwrite)
            single._add(target, tmp, path)
            single.commit()
    except OSError as exc:
        _cleanup(tmp)
        if exc.errno == errno.ENOSPC:
            raise _disk_full(target) from None
        raise
    except BaseException:
        _cleanup(tmp)
        raise


@dataclass
class _Entry:
    target: Path
    tmp: Path
    shown: str
    backup: Optional[Path] = None
    moved_aside: bool = False
    done: bool = False


_CURRENT: contextvars.ContextVar[Optional[OutputTransaction]] = contextvars.ContextVar(
    "mlsbrn_output_transaction", default=None
)


class OutputTransaction:
    """All outputs of one run, renamed into place together (see the module docstring).

    Use as a context manager around the writers; leaving it normally commits, an exception aborts::

        with OutputTransaction(overwrite=False) as tx:
            res.to_gpkg("b.gpkg"); res.to_cityjson("b.city.json")
        print("wrote", tx.committed)
    """

    def __init__(self, overwrite: bool = False) -> None:
        self.overwrite = bool(overwrite)
        self.entries: List[_Entry] = []
        self.committed: List[Path] = []
        self._token: Optional[contextvars.Token] = None

    # -- building ------------------------------------------------------------------------------------
    def _check_new(self, target: Path, shown: PathLike) -> None:
        for e in self.entries:
            if e.target == target:
                raise OutputError(f"{shown} is written twice by this run; give each output its own name")

    def _add(self, target: Path, tmp: Path, shown: PathLike) -> None:
        self._check_new(target, shown)
        self.entries.append(_Entry(target, tmp, str(shown)))

    def abort(self) -> None:
        """Remove every temporary; no target is touched."""
        for e in self.entries:
            _cleanup(e.tmp)
        self.entries = []

    # -- commit --------------------------------------------------------------------------------------
    def commit(self) -> List[Path]:
        """Rename every temporary onto its target (all or none); returns the targets written."""
        with _signals_deferred(), _folder_locks(sorted({e.target.parent for e in self.entries})):
            try:
                self._check_targets()
                for e in self.entries:
                    self._keep_old(e)
                for e in self.entries:
                    self._place(e)
            except BaseException as exc:
                self._roll_back()
                self.abort()
                if isinstance(exc, OSError):
                    if exc.errno == errno.ENOSPC:
                        raise _disk_full(self.entries[0].target if self.entries else Path("?")) from None
                    raise OutputError(
                        f"could not put the outputs in place ({exc.strerror or exc}); the old files are kept"
                    ) from None
                raise
            for e in self.entries:
                if e.backup is not None:
                    with contextlib.suppress(OSError):
                        e.backup.unlink()
        self.committed = [Path(e.shown) for e in self.entries if e.target.is_file()]
        self.entries = []
        return self.committed

    def _check_targets(self) -> None:
        for e in self.entries:
            t = e.target
            if t.exists() and not t.is_file():
                raise OutputError(f"{e.shown} became something other than a file while this run worked")
            if t.exists() and not self.overwrite:
                raise OutputError(
                    f"{e.shown} was created by someone else while this run worked; nothing was written "
                    "(pass --overwrite to replace it)"
                )

    def _keep_old(self, e: _Entry) -> None:
        """Keep the old target under a temporary name until the new one is in place."""
        if not e.target.exists():
            return
        e.backup = _temp_name(e.target, "old")
        try:
            os.link(e.target, e.backup)
        except OSError:  # no hard links here (some network / FAT file systems): move it aside
            os.rename(e.target, e.backup)
            e.moved_aside = True

    def _place(self, e: _Entry) -> None:
        if self.overwrite or e.moved_aside:
            os.replace(e.tmp, e.target)
        else:
            try:
                os.link(e.tmp, e.target)  # atomic: fails if the target appeared meanwhile
            except FileExistsError:
                raise OutputError(
                    f"{e.shown} was created by another run at the same moment; nothing was written "
                    "(pass --overwrite to replace it)"
                ) from None
            except OSError as exc:
                if exc.errno not in (errno.EPERM, errno.EXDEV, errno.ENOTSUP, errno.EMLINK, errno.ENOSYS):
                    raise
                if e.target.exists():  # no hard links: check and rename (under the folder lock)
                    raise OutputError(f"{e.shown} was created by another run at the same moment") from None
                os.rename(e.tmp, e.target)
            _cleanup(e.tmp)
        e.done = True

    def _roll_back(self) -> None:
        for e in reversed(self.entries):
            with contextlib.suppress(OSError):
                if e.backup is not None and (e.done or e.moved_aside):
                    os.replace(e.backup, e.target)
                elif e.done:
                    e.target.unlink()
                if e.backup is not None:
                    with contextlib.suppress(FileNotFoundError):
                        e.backup.unlink()
            e.done = False

    # -- context -------------------------------------------------------------------------------------
    def __enter__(self) -> OutputTransaction:
        self._token = _CURRENT.set(self)
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self._token is not None:
            _CURRENT.reset(self._token)
            self._token = None
        if exc_type is not None:
            self.abort()
            return
        self.commit()


@contextlib.contextmanager
def _folder_locks(folders: Sequence[Path]) -> Iterator[None]:
    """Exclusive ``flock`` on each folder (sorted: no deadlock) where the platform offers one."""
    try:
        import fcntl
    except ImportError:  # Windows: rename onto an existing file fails there anyway
        yield
        return
    fds = []
    try:
        for f in folders:
            try:
                fd = os.open(f, os.O_RDONLY)
            except OSError:
                continue
            fds.append(fd)
            with contextlib.suppress(OSError):
                fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        for fd in fds:
            os.close(fd)  # closing releases the lock


@contextlib.contextmanager
def _signals_deferred() -> Iterator[None]:
    """SIGINT and SIGTERM wait until the block is done (main thread only), so a commit is never cut.

    A signal that came meanwhile is dropped: the run's work is then complete and the process ends anyway.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: List[int] = []
    sigs = [s for s in (signal.SIGINT, getattr(signal, "SIGTERM", None)) if s is not None]
    old = {}
    for s in sigs:
        prev = signal.getsignal(s)
        if prev is None:  # a handler installed outside Python: leave it alone
            continue
        with contextlib.suppress(ValueError, OSError, TypeError):
            signal.signal(s, lambda n, f: caught.append(n))
            old[s] = prev
    try:
        yield
    finally:
        for s, h in old.items():
            with contextlib.suppress(ValueError, OSError, TypeError):
                signal.signal(s, h)
