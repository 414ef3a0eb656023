"""The ``mlsbrn`` command. Each sub-command lives in its own module with ``add_parser(subparsers)``.

A sub-command module registers a handler with ``parser.set_defaults(func=...)``; the handler returns an
exit code. Expected problems are raised as :class:`mlsbrn_geo.errors.MlsbrnError` and printed as one
line (no traceback) with a non-zero exit.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import signal
import sys
import threading
from typing import Iterator, List, Optional

from .. import __version__
from ..errors import MlsbrnError

#: Sub-command modules (in ``mlsbrn_geo.cli``), in the order ``mlsbrn --help`` lists them.
COMMANDS = ["synth", "reconstruct", "reconstruct_many", "info", "evaluate", "demo", "prepare"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mlsbrn",
        description="3D buildings (footprints + heights) from one off-nadir satellite or aerial image.",
    )
    parser.add_argument("--version", action="version", version=f"mlsbrn-geo {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"{__name__}.{name}").add_parser(sub)
    return parser


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM (a scheduler, ``kill``) stops a command as Ctrl-C does: cleanly, nothing half-written."""
    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "SIGTERM"):
        yield
        return

    def handler(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def run_command(
    parser: argparse.ArgumentParser, argv: Optional[List[str]] = None, hardened: bool = False
) -> int:
    """Parse ``argv`` and run the chosen sub-command's ``func``; expected errors -> one line, exit code.

    Shared by ``mlsbrn`` and ``mlsbrn-train``: :class:`MlsbrnError` prints ``PROG COMMAND: error: ...``
    on stderr without a traceback and returns its ``exit_code``; Ctrl-C returns 130; a closed stdout
    (``| head``) ends quietly. With ``hardened`` (``mlsbrn``) SIGTERM stops as Ctrl-C does, and an
    unexpected error prints one line saying it is a bug (``MLSBRN_DEBUG=1`` shows its traceback) and
    returns 1.
    """
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    prog = f"{parser.prog} {args.command}"
    try:
        with _sigterm_as_interrupt() if hardened else contextlib.nullcontext():
            code = int(args.func(args) or 0)
            sys.stdout.flush()
            return code
    except MlsbrnError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"{prog}: interrupted; no output was written", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader went away (mlsbrn info --json | head -1)
        with contextlib.suppress(OSError, ValueError):
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        return 0
    except MemoryError:
        if not hardened:
            raise
        print(f"{prog}: error: out of memory; use a smaller image or model tile", file=sys.stderr)
        return 2
    except OSError as exc:
        if not hardened:
            raise
        where = f": {exc.filename}" if getattr(exc, "filename", None) else ""
        print(f"{prog}: error: {exc.strerror or exc}{where}", file=sys.stderr)
        return 2
    except Exception as exc:
        if not hardened or os.environ.get("MLSBRN_DEBUG"):
            raise
        msg = str(exc).splitlines()[0][:200] if str(exc) else ""
        print(
            f"{prog}: internal error: {type(exc).__name__}: {msg} (a bug: please report it; "
            "MLSBRN_DEBUG=1 shows the traceback)",
            file=sys.stderr,
        )
        return 1


def main(argv: Optional[List[str]] = None) -> int:
    return run_command(build_parser(), argv, hardened=True)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
