"""Table 1's metric: time steps until the agent reaches the goal in >= 80% of a 50-episode window."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def steps_to_success_rate(
    episode_end_steps: Sequence[int],
    successes: Sequence[bool],
    window: int = 50,
    rate: float = 0.8,
) -> int | None:
    """Environment steps until the goal was reached in at least ``rate`` of the episodes of
    some window of ``window`` consecutive episodes (SPEC 5), or None when that never happened.

    The answer is the end step of the window's last episode: the first moment the criterion
    can be checked. A window needs ``window`` finished episodes, so fewer never qualify.

    :param episode_end_steps: cumulative environment step at which each episode ended (increasing).
    :param successes: whether each episode reached the goal.
    """
    ends = np.asarray(episode_end_steps, dtype=np.int64)
    hits = np.asarray(successes, dtype=np.float64)
    if ends.shape != hits.shape:
        raise ValueError(f"{len(ends)} episode end steps but {len(hits)} success flags")
    if window < 1 or not 0.0 < rate <= 1.0:
        raise ValueError(f"window must be >= 1 and rate in (0, 1], got window={window}, rate={rate}")
    if len(hits) < window:
        return None
    in_window = np.convolve(hits, np.ones(window), mode="valid")  # successes of windows ending at i
    reached = np.flatnonzero(in_window >= required_successes(window, rate))
    return int(ends[reached[0] + window - 1]) if len(reached) else None


def required_successes(window: int, rate: float) -> int:
    """Successes a ``window``-episode window needs to reach ``rate``.

    Counts, not fractions, are compared: 40 of 50 is exactly 0.8 without rounding doubt.
    """
    return int(np.ceil(rate * window - 1e-9))
