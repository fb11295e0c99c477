"""Stage 1, collect: the experience OPI partitions (SPEC 2: random or DQN-driven; the last
``collect.last_n`` transitions are kept)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from opi_runner.envs import ENV_SPECS, PUCKS_ENTRY_POINT
from opi_runner.pipeline.cache import StageCache, stage_key
from opi_runner.pipeline.schema import ConfigError, RunConfig
from opi_runner.pipeline.stages.common import (
    StageResult,
    config_dict,
    dqn_config,
    dqn_dict,
    env_dict,
    episode_series,
    make_env,
    require_cached,
)


def collect_key(cfg: RunConfig) -> str:
    """Cache key of the collect stage: the env, the collector (only its own settings) and the seed."""
    spec = {"env": env_dict(cfg.env), "collect": config_dict(cfg.collect), "seed": cfg.seed}
    if cfg.collect.name == "dqn":
        spec["collect"]["dqn"] = dqn_dict(cfg.collect.dqn)
    else:
        spec["collect"].pop("dqn")
    if cfg.collect.name != "mixed":
        spec["collect"].pop("succeed_prob")
    if ENV_SPECS.get(cfg.env.id, ("",))[0] == PUCKS_ENTRY_POINT:
        # Pucks datasets carry every next state's layout (ground truth after collection): a
        # dataset collected before they did is not the same output.
        spec["dataset"] = {"next_layouts": True}
    return stage_key("collect", spec)


def mixed_policy(env: Any, succeed_prob: float):
    """Uniform random, but with probability ``succeed_prob`` a random state-changing action."""
    base = env.unwrapped
    if not hasattr(base, "successful_action_mask"):
        raise ConfigError(f"collect=mixed needs an env with successful_action_mask(); {env.spec.id} has none")

    def policy(obs: Any, rng: np.random.Generator) -> int:
        if rng.random() < succeed_prob:
            candidates = np.flatnonzero(base.successful_action_mask())
            if len(candidates):
                return int(rng.choice(candidates))
        return int(rng.integers(env.action_space.n))

    return policy


def _collect_dqn(cfg: RunConfig, out: Path) -> tuple[Any, dict[str, list[float]]]:
    """Train the DQN on the task; its replay of the last ``last_n`` steps is the dataset."""
    from opi_runner.dqn import collect_with_dqn

    store, model, info = collect_with_dqn(
        cfg.env.id,
        dict(cfg.env.kwargs),
        dqn_config(cfg, cfg.collect.steps),
        seed=cfg.seed,
        last_n=cfg.collect.last_n,
        device=cfg.device,
        progress=True,
    )
    model.save(out / "dqn.zip")  # share_weights transfer starts from it
    (out / "evaluation.json").write_text(json.dumps({"greedy_success_rate": info["greedy_success_rate"]}))
    series = {k: list(map(float, v)) for k, v in info.items() if isinstance(v, (list, tuple, np.ndarray))}
    return store, series


def _collect_random(cfg: RunConfig, out: Path) -> tuple[Any, dict[str, list[float]]]:
    """Uniform random actions (``random``) or the ``mixed`` policy."""
    from opi_runner.experience import collect_random

    env = make_env(cfg.env)
    policy = mixed_policy(env, cfg.collect.succeed_prob) if cfg.collect.name == "mixed" else None
    full = collect_random(env, cfg.collect.steps, seed=cfg.seed, progress=True, policy=policy)
    env.close()
    return full.last(cfg.collect.last_n), episode_series(full.rewards, full.terminated | full.truncated)


def collect_stage(cfg: RunConfig, cache: StageCache, allowed: bool = True) -> StageResult:
    """Collect experience and keep the last ``collect.last_n`` transitions (``dataset.npz``)."""
    from opi_runner.experience import TransitionStore

    key = collect_key(cfg)
    require_cached("collect", cache, key, allowed)

    def compute(out: Path) -> None:
        store, series = (_collect_dqn if cfg.collect.name == "dqn" else _collect_random)(cfg, out)
        store.save(out / "dataset.npz")
        (out / "series.json").write_text(json.dumps(series))

    path, cached = cache.get_or_compute(key, compute)
    result = StageResult(key, path, cached)
    store = TransitionStore.load(path / "dataset.npz", expect_env_id=cfg.env.id)
    result.metrics = {
        "collect/dataset_size": float(len(store)),
        "collect/rewarded_transitions": float(np.sum(store.rewards != np.median(store.rewards))),
        "collect/terminal_transitions": float(np.sum(store.terminated)),
        "collect/episodes": float(len(collect_series(result).get("step", []))),
    }
    # The DQN's own success rate without exploration (DQN collection only; NaN: not evaluated).
    for name, value in result.read_json("evaluation.json", {}).items():
        if not math.isnan(value):
            result.metrics[f"collect/{name}"] = float(value)
    return result


def collect_series(result: StageResult) -> dict[str, list[float]]:
    """The collection's per-episode (and, for the DQN, per-update) series."""
    return result.read_json("series.json", {})
