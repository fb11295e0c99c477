"""What every stage shares: building the env, the stage result, the cache guard, series."""

from __future__ import annotations

import dataclasses
import inspect
import json
import re
import sys
from collections.abc import Mapping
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


def _env_creator(env_id: str) -> Any:
    """The class or function ``gym.make`` calls for ``env_id`` (None if it cannot be loaded)."""
    from gymnasium.envs.registration import load_env_creator

    entry = gym.spec(env_id).entry_point
    try:
        return load_env_creator(entry) if isinstance(entry, str) else entry
    except Exception:  # noqa: BLE001 - a broken entry point: gym.make said what it is
        return None


def _settings(creator: Any) -> list[str]:
    """The keyword arguments an env creator takes, with their defaults."""
    try:
        params = inspect.signature(creator).parameters.values()
    except (TypeError, ValueError):
        return []
    named = [p for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY) and p.name != "self"]
    return [p.name if p.default is p.empty else f"{p.name}={p.default!r}" for p in named]


def _table_keys(creator: Any, value: Any) -> list[str]:
    """The keys of the module-level table of the env's module that ``value`` was looked up in
    (FrozenLake's ``MAPS``): what a KeyError's value could have been."""
    module = sys.modules.get(getattr(creator, "__module__", ""))
    for name, table in vars(module or object()).items():
        if name.isupper() and isinstance(table, Mapping) and table and value not in table:
            if all(isinstance(k, type(value)) for k in table):
                return [str(k) for k in table]
    return []


def _bad_kwarg(env_cfg: EnvConfig, exc: Exception, message: str) -> tuple[str, Any] | None:
    """The setting an env's error (``message``: its first line, without the kwargs Gymnasium
    appends) is about: the one it names, else the one whose value it could not look up
    (``KeyError: '9x9'``)."""
    unexpected = re.search(r"unexpected keyword argument '(\w+)'", message)
    if unexpected and unexpected[1] in env_cfg.kwargs:
        return f"env.kwargs.{unexpected[1]}", env_cfg.kwargs[unexpected[1]]
    for name in ("goal_position", "goal_height"):
        if getattr(env_cfg, name) is not None and re.search(rf"\b{name}\b", message):
            return f"env.{name}", getattr(env_cfg, name)
    for name, value in env_cfg.kwargs.items():
        if re.search(rf"\b{re.escape(str(name))}\b", message):
            return f"env.kwargs.{name}", value
    if isinstance(exc, KeyError) and exc.args:
        for name, value in env_cfg.kwargs.items():
            if value == exc.args[0]:
                return f"env.kwargs.{name}", value
    return None


def env_error(env_cfg: EnvConfig, exc: Exception, key: str = "env") -> ConfigError:
    """Gymnasium's refusal to build the env (any exception from ``gym.make``) as one line naming
    the setting and what is allowed: the values of the table it looked in, or the settings the
    env takes, and :data:`registry.ENV_KWARG_HINTS`' other way to give it."""
    from opi_runner.pipeline.registry import ENV_KWARG_HINTS

    creator = _env_creator(env_cfg.id)
    settings = ", ".join(_settings(creator)) if creator is not None else ""
    takes = f"; {env_cfg.id} takes {settings}" if settings else ""
    detail = (str(exc).strip().splitlines() or [""])[0].split(" was raised from the environment creator")[0]
    found = _bad_kwarg(env_cfg, exc, detail)
    if found is None:
        return ConfigError(
            f"{key}.kwargs={dict(env_cfg.kwargs)!r} is not allowed: {type(exc).__name__}: {detail}{takes}"
        )
    name, value = found
    choices = _table_keys(creator, value) if isinstance(exc, KeyError) else []
    if choices:
        what = f"{env_cfg.id} has no {value!r}; it has {', '.join(choices)}"
    elif isinstance(exc, TypeError) and "unexpected keyword" in detail:
        what = f"{env_cfg.id} has no setting {name.rsplit('.', 1)[-1]}{takes.replace(f'; {env_cfg.id}', '; it')}"
    else:
        what = f"{detail}{takes}"
    hint = ENV_KWARG_HINTS.get((env_cfg.id, name.rsplit(".", 1)[-1]))
    return ConfigError(
        f"{name.replace('env', key, 1)}={value!r} is not allowed: {what}" + (f"; {hint}" if hint else "")
    )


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
    except Exception as exc:  # noqa: BLE001 - an env may refuse a setting with any exception
        raise env_error(env_cfg, exc, key) from None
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
