"""What every stage shares: building the env, the stage result, the cache guard, series."""

from __future__ import annotations

import dataclasses
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from opi_runner.pipeline.cache import StageCache
from opi_runner.pipeline.schema import ConfigError, EnvConfig, RunConfig


def make_env(env_cfg: EnvConfig, **extra: Any) -> gym.Env:
    """``gymnasium.make`` of the configured env (the opi/ ids are registered on import)."""
    import opi_runner  # noqa: F401  (registers opi/ ids)

    return gym.make(env_cfg.id, **{**dict(env_cfg.kwargs), **extra})


def _key_for_env_error(env_cfg: EnvConfig, message: str) -> str:
    """The config key an env's ValueError is about (the env names the parameter)."""
    for name in ("goal_position", "goal_height"):
        if getattr(env_cfg, name) is not None and re.search(rf"\b{name}\b", message):
            return f"env.{name}"
    for name in env_cfg.kwargs:
        if re.search(rf"\b{re.escape(str(name))}\b", message):
            return f"env.kwargs.{name}"
    return "env"


def check_env(env_cfg: EnvConfig, key: str = "env") -> None:
    """Build the env once before any compute: unknown ids, bad kwargs and non-Discrete action
    spaces become :class:`ConfigError` naming the key."""
    import opi_runner  # noqa: F401

    if env_cfg.id not in gym.registry:
        ours = ", ".join(sorted(i for i in gym.registry if i.startswith("opi/")))
        raise ConfigError(
            f"{key}.id={env_cfg.id!r} is not a registered Gymnasium id; use one of {ours}, "
            "or any registered id with a Discrete action space (e.g. FrozenLake-v1)"
        )
    try:
        env = make_env(env_cfg)
    except ValueError as exc:
        raise ConfigError(f"{_key_for_env_error(env_cfg, str(exc)).replace('env', key, 1)}: {exc}") from None
    except TypeError as exc:
        raise ConfigError(f"{key}.kwargs: {exc}") from None
    try:
        if not isinstance(env.action_space, gym.spaces.Discrete):
            raise ConfigError(
                f"{key}.id={env_cfg.id!r} has action space {env.action_space}; OPI needs a Discrete action space"
            )
    finally:
        env.close()


@dataclass
class StageResult:
    """What a stage hands on: its cache key and directory, and its metrics."""

    key: str
    path: Path
    cached: bool
    metrics: dict[str, float] = field(default_factory=dict)

    def read_json(self, name: str, default: Any = None) -> Any:
        """A JSON file of the stage's output (``default`` when the stage wrote none)."""
        path = self.path / name
        return json.loads(path.read_text()) if path.exists() else default


def require_cached(stage: str, cache: StageCache, key: str, allowed: bool) -> None:
    """A stage left out of ``stages`` may only be read from the cache."""
    if not allowed and not cache.has(key):
        raise ConfigError(
            f"stages skips {stage}, but its output for this config is not cached ({key}); add {stage} to stages"
        )


def config_dict(obj: Any) -> dict[str, Any]:
    """A settings dataclass as the plain dict a cache key is made of."""
    return dataclasses.asdict(obj)


def env_dict(env_cfg: EnvConfig) -> dict[str, Any]:
    """An env's settings as a cache key holds them: all but ``drn_steps``, which is the DRN's
    budget (it reaches the partition stage's key as ``classifier.drn.steps``), not the env's."""
    settings = config_dict(env_cfg)
    settings.pop("drn_steps")
    return settings


def dqn_dict(dqn: Any) -> dict[str, Any]:
    """DQN settings as a cache key holds them: ``precision`` only when it is not float32, so
    the entries made before the setting existed (all float32) stay valid."""
    settings = config_dict(dqn)
    if settings["precision"] == "float32":
        settings.pop("precision")
    return settings


def episode_series(rewards: np.ndarray, done: np.ndarray) -> dict[str, list[float]]:
    """Per-episode return and length, keyed by the environment step at which each ended."""
    ends = np.flatnonzero(done)
    returns = np.add.reduceat(rewards, np.r_[0, ends[:-1] + 1]) if len(ends) else np.array([])
    lengths = np.diff(np.r_[-1, ends])
    return {"step": (ends + 1).tolist(), "episode_reward": returns.tolist(), "episode_length": lengths.tolist()}


def dqn_config(cfg: RunConfig, total_steps: int):
    """``collect.dqn`` (a DQNConfig) with a budget: collection and transfer share it."""
    return dataclasses.replace(cfg.collect.dqn, total_steps=total_steps)
