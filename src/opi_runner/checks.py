"""Small checks shared by the algorithm modules: argument validation and episode success."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np


def check_int(name: str, value: Any, low: int, high: int | None = None) -> int:
    """``value`` as an int in ``[low, high]`` (``high=None``: unbounded), else ValueError naming ``name``."""
    ok = isinstance(value, (int, np.integer)) and not isinstance(value, bool)
    if ok and value >= low and (high is None or value <= high):
        return int(value)
    allowed = f"in [{low}, {high}]" if high is not None else f">= {low}"
    raise ValueError(f"{name} must be an integer {allowed}, got {value!r}")


def check_probability(name: str, value: Any) -> float:
    """``value`` as a float in ``[0, 1]``, else ValueError naming ``name``."""
    try:
        p = float(value)
    except (TypeError, ValueError):
        p = float("nan")
    if isinstance(value, bool) or not 0.0 <= p <= 1.0:
        raise ValueError(f"{name} must be a number in [0, 1], got {value!r}")
    return p


def episode_success(info: Mapping[str, Any], terminated: bool, reward: float) -> bool:
    """Whether an episode that just ended succeeded: ``info["is_success"]`` when the env
    reports it, else a termination with a positive last reward (toy-text envs)."""
    if "is_success" in info:
        return bool(info["is_success"])
    return bool(terminated and reward > 0)
