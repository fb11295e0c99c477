"""The 80%-over-50-episodes metric on hand-made episode sequences."""

from __future__ import annotations

import numpy as np
import pytest

from opi_runner.transfer.metrics import steps_to_success_rate


def ends(lengths):
    return np.cumsum(lengths)


def test_never_reached_returns_none() -> None:
    flags = [True, False] * 100  # 50% in every window
    assert steps_to_success_rate(ends([10] * 200), flags) is None


def test_fewer_episodes_than_a_window_never_qualify() -> None:
    assert steps_to_success_rate(ends([5] * 49), [True] * 49) is None


def test_reached_exactly_at_the_window_edge() -> None:
    # 10 failures then 40 successes: the first full window holds exactly 40/50 = 80%.
    flags = [False] * 10 + [True] * 40
    lengths = [20] * 10 + [3] * 40
    assert steps_to_success_rate(ends(lengths), flags) == 10 * 20 + 40 * 3


def test_one_short_of_the_rate_is_not_enough() -> None:
    flags = [False] * 11 + [True] * 39 + [True]
    lengths = [7] * 51
    # Window 0..49 has 39 successes; window 1..50 has 40: reached at the 51st episode's end.
    assert steps_to_success_rate(ends(lengths), flags) == 51 * 7


def test_reached_later_in_a_long_run() -> None:
    rng = np.random.default_rng(0)
    early = list(rng.random(100) < 0.3)
    flags = early + [True] * 60
    lengths = rng.integers(1, 21, size=len(flags))
    got = steps_to_success_rate(ends(lengths), flags)
    # Brute force over windows.
    want = next(int(ends(lengths)[i]) for i in range(49, len(flags)) if sum(flags[i - 49 : i + 1]) >= 40)
    assert got == want


def test_bad_input() -> None:
    with pytest.raises(ValueError, match="success flags"):
        steps_to_success_rate([1, 2], [True])
    with pytest.raises(ValueError, match="window"):
        steps_to_success_rate([1], [True], window=0)
