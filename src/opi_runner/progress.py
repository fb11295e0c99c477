"""Progress where a person watches: a bar on a terminal, a log line now and then elsewhere.

A bar in a CI log, a sweep's log file or a redirected run is thousands of carriage-return
lines, so bars are drawn only when both stdout and stderr are terminals (tqdm draws on
stderr, SB3's rich bar on stdout). Without a terminal, long work logs one line per
:data:`LOG_STEP` of it (``collect: 25% (5000/20000), 1:02 elapsed, ~3:06 left``) so that
``tail -f run.log`` shows it is alive; work shorter than :data:`LOG_AFTER` seconds logs none.
"""

from __future__ import annotations

import logging
import math
import sys
import time
from collections.abc import Iterable, Iterator
from typing import Any

from tqdm.auto import tqdm

__all__ = ["LOG_AFTER", "LOG_STEP", "LoggedProgress", "interactive", "progress_bar"]

#: Without a terminal: a line per this fraction of the work...
LOG_STEP = 0.05
#: ...once this many seconds have passed since it began.
LOG_AFTER = 30.0
log = logging.getLogger("opi_runner.progress")


def interactive() -> bool:
    """True when stdout and stderr are both terminals."""
    return all(stream is not None and stream.isatty() for stream in (sys.stdout, sys.stderr))


def _clock(seconds: float) -> str:
    minutes, seconds = divmod(int(seconds), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{seconds:02d}" if hours else f"{minutes}:{seconds:02d}"


class Bar(tqdm):
    """tqdm's bar, which :meth:`finish` ends at the work done when it stops early."""

    def finish(self) -> None:
        """End the bar at what was done (OPI converged before ``max_iterations``), then close it."""
        if not self.disable and self.total is not None and self.n < self.total:
            self.total = self.n
            self.refresh()
        self.close()


class LoggedProgress:
    """The bar's interface (``update``, ``set_postfix``, iteration, ``with``, ``finish``) as log
    lines: one per :data:`LOG_STEP` of ``total``, none in the first :data:`LOG_AFTER` seconds."""

    def __init__(self, iterable: Iterable[Any] | None = None, *, total: float | None = None, desc: str = "") -> None:
        self.iterable = iterable
        self.total = total if total is not None or iterable is None else _length(iterable)
        self.desc = desc or "progress"
        self.n = 0
        self.postfix = ""
        self._start = time.monotonic()
        self._step = 0
        self._logged = False

    def update(self, n: float = 1) -> None:
        self.n += n
        if not self.total:
            return
        done = self.n / self.total
        step = math.floor(done / LOG_STEP + 1e-9)  # whole steps done (1e-9: 0.6 / 0.05 is 11.999...)
        if step <= self._step:
            return
        self._step = step
        elapsed = time.monotonic() - self._start
        if elapsed < LOG_AFTER:
            return
        left = f", ~{_clock(elapsed / done - elapsed)} left" if done < 1 else ""
        extra = f", {self.postfix}" if self.postfix else ""
        log.info(
            "%s: %d%% (%s/%s), %s elapsed%s%s",
            self.desc,
            round(100 * done),
            _count(self.n),
            _count(self.total),
            _clock(elapsed),
            left,
            extra,
        )
        self._logged = True

    def set_postfix(self, **values: Any) -> None:
        self.postfix = ", ".join(f"{k}={v}" for k, v in values.items())

    def finish(self) -> None:
        """The work stopped early (OPI converged): say so if the run was long enough to log."""
        if self._logged and self.total and self.n < self.total:
            log.info("%s: done after %s of %s, %s", self.desc, _count(self.n), _count(self.total), self.postfix)

    def close(self) -> None:
        pass

    def __iter__(self) -> Iterator[Any]:
        assert self.iterable is not None, "LoggedProgress(total=...) is updated by hand"
        for item in self.iterable:
            yield item
            self.update(1)

    def __enter__(self) -> LoggedProgress:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _length(iterable: Iterable[Any]) -> int | None:
    try:
        return len(iterable)  # type: ignore[arg-type]
    except TypeError:
        return None


def _count(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else f"{value:.4g}"


def progress_bar(iterable: Any = None, *, enabled: bool = True, **kwargs: Any) -> Bar | LoggedProgress:
    """A tqdm bar on a terminal, else log lines (:class:`LoggedProgress`); quiet unless ``enabled``.

    :param iterable: what to iterate over, as for ``tqdm``; ``None`` for a bar updated by hand.
    :param enabled: the caller's own switch (e.g. a ``progress`` argument).
    :param kwargs: other ``tqdm`` arguments (``total``, ``desc``, ...); a log keeps ``total`` and ``desc``.
    """
    if enabled and not interactive():
        return LoggedProgress(iterable, total=kwargs.get("total"), desc=kwargs.get("desc", ""))
    return Bar(iterable, disable=not enabled, **kwargs)
