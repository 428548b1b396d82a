"""Logging and progress bars shared by every stage.

``log`` writes ``liplab: <message>`` lines to stderr (what was written where);
``progress`` wraps tqdm so long loops show a bar on a terminal and stay quiet
in CI logs unless ``LIPLAB_PROGRESS=1``.
"""

from __future__ import annotations

import logging
import os
import sys
from typing import Iterable, TypeVar

T = TypeVar("T")


class _CurrentStderrHandler(logging.StreamHandler):
    """Writes to whatever ``sys.stderr`` is *now* (test capture, redirection after import)."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, _value):
        pass


logger = logging.getLogger("liplab")
if not logger.handlers:
    _handler = _CurrentStderrHandler()
    _handler.setFormatter(logging.Formatter("liplab: %(message)s"))
    logger.addHandler(_handler)
    logger.setLevel(logging.INFO)
    logger.propagate = False


def log(message: str) -> None:
    """Report one line to the user (stderr)."""
    logger.info(message)


def warn(message: str) -> None:
    """Report a warning line to the user (stderr)."""
    logger.warning("warning: %s", message)


def _progress_enabled() -> bool:
    flag = os.environ.get("LIPLAB_PROGRESS")
    if flag is not None:
        return flag not in ("0", "", "false", "no")
    return sys.stderr.isatty()


def progress(iterable: Iterable[T], *, desc: str, total: int | None = None, unit: str = "frame") -> Iterable[T]:
    """tqdm progress bar over ``iterable`` (disabled when stderr is not a terminal: then ``iterable`` itself,
    without importing tqdm, a fifth of a second per process)."""
    if not _progress_enabled():
        return iterable
    from tqdm.auto import tqdm

    return tqdm(iterable, desc=f"liplab {desc}", total=total, unit=unit, leave=False, dynamic_ncols=True)
