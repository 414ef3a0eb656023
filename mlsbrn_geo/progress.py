"""Progress reporting and cancellation, shared by the CLI (tqdm), notebooks and the QGIS plugin.

Long operations take ``progress: ProgressCallback | None`` and ``cancel: CancelToken | None``.
``progress(done, total, message)`` is called with counts of work units; ``cancel.check()`` raises
:class:`~mlsbrn_geo.errors.Cancelled` once :meth:`CancelToken.cancel` was called (from any thread).
"""

from __future__ import annotations

import threading
from typing import Callable, Optional

from .errors import Cancelled

ProgressCallback = Callable[[int, int, str], None]


class CancelToken:
    """A thread-safe flag. Pass one to a long operation; call :meth:`cancel` to stop it early."""

    def __init__(self, is_cancelled: Optional[Callable[[], bool]] = None) -> None:
        self._event = threading.Event()
        self._poll = is_cancelled  # e.g. QgsProcessingFeedback.isCanceled

    def cancel(self) -> None:
        self._event.set()

    @property
    def cancelled(self) -> bool:
        if not self._event.is_set() and self._poll is not None and self._poll():
            self._event.set()
        return self._event.is_set()

    def check(self) -> None:
        """Raise :class:`Cancelled` if cancellation was requested."""
        if self.cancelled:
            raise Cancelled("cancelled by the user; no output was written")


def check(cancel: Optional[CancelToken]) -> None:
    if cancel is not None:
        cancel.check()


def report(progress: Optional[ProgressCallback], done: int, total: int, message: str = "") -> None:
    if progress is not None:
        progress(done, total, message)


class TqdmProgress:
    """A :data:`ProgressCallback` drawing a tqdm bar on stderr (CLI). Use as a context manager.

    The bar is drawn on the first report, so a run that stops on bad input before any work starts
    prints its error line alone."""

    def __init__(self, desc: str, unit: str = "it", disable: Optional[bool] = None) -> None:
        self._kw = dict(desc=desc, unit=unit, disable=disable, leave=True)
        self._bar = None

    def __call__(self, done: int, total: int, message: str = "") -> None:
        if self._bar is None:
            from tqdm import tqdm

            self._bar = tqdm(total=total, **self._kw)
        if self._bar.total != total:
            self._bar.total = total
        self._bar.n = done
        if message:
            self._bar.set_postfix_str(message, refresh=False)
        self._bar.refresh()

    def __enter__(self) -> TqdmProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        if self._bar is not None:
            self._bar.close()
