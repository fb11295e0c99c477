"""Progress where a person watches: bars on a terminal, log lines elsewhere (opi_runner.progress)."""

from __future__ import annotations

import io
import logging
import sys

import pytest

from opi_runner import progress
from opi_runner.progress import Bar, LoggedProgress, interactive, progress_bar


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.mark.parametrize("stdout_tty, stderr_tty", [(True, True), (True, False), (False, True), (False, False)])
def test_bars_only_when_stdout_and_stderr_are_terminals(monkeypatch, stdout_tty: bool, stderr_tty: bool) -> None:
    monkeypatch.setattr(sys, "stdout", Terminal() if stdout_tty else io.StringIO())
    monkeypatch.setattr(sys, "stderr", Terminal() if stderr_tty else io.StringIO())
    watched = stdout_tty and stderr_tty
    assert interactive() is watched
    with progress_bar(range(3), desc="x", file=sys.stderr) as bar:
        # A bar on a terminal; elsewhere log lines (no carriage returns in a log file).
        assert isinstance(bar, Bar if watched else LoggedProgress)
        assert list(bar) == [0, 1, 2]  # drawn or logged, it iterates
    with progress_bar(total=3, enabled=False) as bar:
        assert isinstance(bar, Bar) and bar.disable


def test_no_stream_is_not_a_terminal(monkeypatch) -> None:
    monkeypatch.setattr(sys, "stdout", None)  # pythonw, daemons
    assert not interactive()


def test_long_work_without_a_terminal_logs_every_few_percent(monkeypatch, caplog) -> None:
    """`tail -f run.log` shows a long collection alive: a line per 5%, with the time left."""
    now = [0.0]
    monkeypatch.setattr(progress.time, "monotonic", lambda: now[0])
    caplog.set_level(logging.INFO, logger="opi_runner.progress")
    bar = LoggedProgress(total=200, desc="collect")
    for _ in range(200):
        now[0] += 10  # each step takes 10 s
        bar.update(1)
    lines = [r.getMessage() for r in caplog.records]
    # One line per 10 updates (5% of 200), with the time left; short work logs none (below).
    assert len(lines) == 20 and lines[0].startswith("collect: 5% (10/200), 1:40 elapsed, ~31:40 left")
    assert lines[-1] == "collect: 100% (200/200), 33:20 elapsed"


def test_short_work_logs_nothing(caplog) -> None:
    caplog.set_level(logging.INFO, logger="opi_runner.progress")
    for _ in LoggedProgress(range(1000), desc="evaluate"):
        pass
    assert not caplog.records


def test_a_bar_that_stops_early_ends_at_the_work_done() -> None:
    """OPI converged after 7 of max_iterations=50: the bar reads 7/7, not "14% 7/50"."""
    out = io.StringIO()
    bar = Bar(total=50, desc="OPI", file=out)
    bar.update(7)
    bar.finish()
    assert bar.total == bar.n == 7 and "100%" in out.getvalue().split("\r")[-1]
