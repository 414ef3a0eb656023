"""The ``mlsbrn`` command. Each sub-command lives in its own module with ``add_parser(subparsers)``.

A sub-command module registers a handler with ``parser.set_defaults(func=...)``; the handler returns an
exit code. Expected problems are raised as :class:`mlsbrn_geo.errors.MlsbrnError` and printed as one
line (no traceback) with a non-zero exit.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import List, Optional

from .. import __version__
from ..errors import MlsbrnError

#: Sub-command modules (in ``mlsbrn_geo.cli``), in the order ``mlsbrn --help`` lists them.
COMMANDS = ["synth", "reconstruct", "info", "evaluate", "demo"]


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


def run_command(parser: argparse.ArgumentParser, argv: Optional[List[str]] = None) -> int:
    """Parse ``argv`` and run the chosen sub-command's ``func``; expected errors -> one line, exit code.

    Shared by ``mlsbrn`` and ``mlsbrn-train``: :class:`MlsbrnError` prints ``PROG COMMAND: error: ...``
    on stderr without a traceback and returns its ``exit_code``; Ctrl-C returns 130.
    """
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except MlsbrnError as exc:
        print(f"{parser.prog} {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"{parser.prog} {args.command}: interrupted; no output was written", file=sys.stderr)
        return 130


def main(argv: Optional[List[str]] = None) -> int:
    return run_command(build_parser(), argv)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
