"""Stage 3, plan: the quotient MDP (Definition 6), value iteration, and episodes acted in the
real env through the classifier (SPEC 4), against the exact optimum where one exists."""

from __future__ import annotations

import json
import pickle
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from opi_runner.pipeline.cache import StageCache, stage_key
from opi_runner.pipeline.registry import exact_model_for
from opi_runner.pipeline.schema import RunConfig
from opi_runner.pipeline.stages.common import StageResult, config_dict, make_env
from opi_runner.pipeline.stages.partition import load_partition, state_keys
from opi_runner.spaces_util import obs_stack


def plan_key(cfg: RunConfig, partitioned_key: str) -> str:
    """Cache key of the plan stage: planning settings, T_c (acting), seed and the partition."""
    spec = {"plan": config_dict(cfg.plan), "tc": cfg.thresholds.tc, "seed": cfg.seed}
    return stage_key("plan", spec, {"partition": partitioned_key})


class StartRecorder(gym.Wrapper):
    """Remembers the first observation of every episode (to score against exact optima)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.starts: list[Any] = []

    def reset(self, **kwargs: Any):
        obs, info = self.env.reset(**kwargs)
        self.starts.append(obs)
        return obs, info


def plan_stage(cfg: RunConfig, cache: StageCache, partitioned: StageResult, collected: StageResult) -> StageResult:
    """Writes ``metrics.json``, ``episodes.json`` and ``quotient.pkl``."""
    key = plan_key(cfg, partitioned.key)

    def compute(out: Path) -> None:
        from opi_runner.quotient import QuotientPolicy, evaluate

        result = load_partition(partitioned)
        keys = state_keys(cfg, cache, partitioned, collected) if cfg.plan.quotient == "state_block" else None
        policy = QuotientPolicy.from_partition(
            result, tc=cfg.thresholds.tc, rng=np.random.default_rng(cfg.seed), gamma=cfg.plan.gamma, state_keys=keys
        )
        quotient = policy.quotient
        env = StartRecorder(make_env(cfg.env))
        evaluation = evaluate(env, policy, episodes=cfg.plan.episodes, seed=cfg.seed, progress=True)
        metrics = {
            "plan/mean_episode_reward": float(evaluation.mean_reward),
            "plan/success_rate": float(evaluation.success_rate),
            "plan/mean_episode_length": float(np.mean(evaluation.episode_lengths)),
            "plan/abstract_states": float(quotient.num_states),
            "plan/abstract_actions": float(quotient.num_abstract_actions),
        }
        model = exact_model_for(cfg.env.id, env)
        if model is not None:
            # The best return from the very start states the evaluation episodes had.
            starts = model.state_indices(obs_stack(env.starts[: cfg.plan.episodes]))
            metrics["plan/optimal_episode_reward"] = float(model.optimal_values()[starts].mean())
        env.close()
        (out / "metrics.json").write_text(json.dumps(metrics))
        episodes = {
            "reward": list(map(float, evaluation.episode_rewards)),
            "length": list(map(int, evaluation.episode_lengths)),
        }
        (out / "episodes.json").write_text(json.dumps(episodes))
        with open(out / "quotient.pkl", "wb") as fh:
            pickle.dump(quotient, fh)

    path, cached = cache.get_or_compute(key, compute)
    result = StageResult(key, path, cached)
    result.metrics = result.read_json("metrics.json")
    return result


def load_quotient(result: StageResult):
    """The plan stage's :class:`opi_runner.quotient.QuotientMDP`."""
    with open(result.path / "quotient.pkl", "rb") as fh:
        return pickle.load(fh)
