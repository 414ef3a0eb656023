"""Errors the user can act on. The CLI prints them as one line and exits non-zero, without a traceback."""

from __future__ import annotations


class MlsbrnError(Exception):
    """Base class: an expected problem with the user's input, with a message that names the fix."""

    exit_code = 2


class InputError(MlsbrnError):
    """Bad input raster or vector (not readable, no georeference, unsupported bands, ...)."""


class OutputError(MlsbrnError):
    """Output cannot be written (folder missing or read-only, exists without overwrite, disk full)."""


class Cancelled(MlsbrnError):
    """The run was cancelled through a cancellation token; no output was written."""

    exit_code = 130
