"""What counts as a successful episode, for every env the project runs (one rule for the
collectors, the transfer metric and quotient-MDP evaluation)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any


def episode_success(info: Mapping[str, Any], terminated: bool, reward: float) -> bool:
    """Whether an episode that just ended succeeded: ``info["is_success"]`` when the env
    reports it, else a termination with a positive last reward (toy-text envs)."""
    if "is_success" in info:
        return bool(info["is_success"])
    return bool(terminated and reward > 0)
