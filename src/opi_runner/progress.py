"""Progress bars only where a person watches: the one place that decides it.

A bar in a CI log, a sweep's log file or a redirected run is thousands of carriage-return
lines, so bars are drawn only when both stdout and stderr are terminals (tqdm draws on
stderr, SB3's rich bar on stdout).
"""

from __future__ import annotations

import sys
from typing import Any

from tqdm.auto import tqdm

__all__ = ["interactive", "progress_bar"]


def interactive() -> bool:
    """True when stdout and stderr are both terminals."""
    return all(stream is not None and stream.isatty() for stream in (sys.stdout, sys.stderr))


def progress_bar(iterable: Any = None, *, enabled: bool = True, **kwargs: Any) -> tqdm:
    """A tqdm bar, quiet (``disable=True``) unless ``enabled`` and :func:`interactive`.

    :param iterable: what to iterate over, as for ``tqdm``; ``None`` for a bar updated by hand.
    :param enabled: the caller's own switch (e.g. a ``progress`` argument).
    :param kwargs: other ``tqdm`` arguments (``total``, ``desc``, ...).
    """
    return tqdm(iterable, disable=not (enabled and interactive()), **kwargs)
