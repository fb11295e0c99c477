"""Progress bars only when a person watches (opi_runner.progress)."""

from __future__ import annotations

import io
import sys

import pytest

from opi_runner.progress import interactive, progress_bar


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
        assert bar.disable is not watched
        assert list(bar) == [0, 1, 2]  # quiet or not, it iterates
    with progress_bar(total=3, enabled=False) as bar:
        assert bar.disable


def test_no_stream_is_not_a_terminal(monkeypatch) -> None:
    monkeypatch.setattr(sys, "stdout", None)  # pythonw, daemons
    assert not interactive()
