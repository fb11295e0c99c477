"""Stage ``online``: the online abstraction of Section 5.2 (Figure 3). Act in the env, rebuild
the partition and quotient MDP from all experience every ``online.rebuild_every`` steps, plan in
it between rebuilds; scored against the exact minimal partition and the optimal reward rate.

It needs no other stage: ``stages=[online]`` (``+experiment=fig3``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from opi_runner.pipeline.cache import StageCache, stage_key
from opi_runner.pipeline.registry import CLASSIFIERS, exact_model_for
from opi_runner.pipeline.schema import RunConfig
from opi_runner.pipeline.stages.common import StageResult, config_dict, env_dict, make_env
from opi_runner.pipeline.stages.partition import classifier_factory, opi_config


def online_key(cfg: RunConfig) -> str:
    """Cache key: the env, the classifier (its own settings), thresholds, the online schedule,
    the planning discount and the seed (``online.bin_steps`` only bins what is logged)."""
    classifier = config_dict(cfg.classifier)
    own = CLASSIFIERS[cfg.classifier.name].settings
    for name in {s.settings for s in CLASSIFIERS.values()} - {None, own}:
        classifier.pop(name, None)
    online = config_dict(cfg.online)
    online.pop("bin_steps")
    spec = {
        "env": env_dict(cfg.env),
        "classifier": classifier,
        "thresholds": config_dict(cfg.thresholds),
        "online": online,
        "gamma": cfg.plan.gamma,
        "seed": cfg.seed,
        "device": cfg.device,
    }
    return stage_key("online", spec)


def online_stage(cfg: RunConfig, cache: StageCache) -> StageResult:
    """Writes ``rewards.npy`` (every step's reward), ``rebuilds.json`` and ``metrics.json``."""
    key = online_key(cfg)

    def compute(out: Path) -> None:
        from opi_runner.homomorphism import minimal_partition
        from opi_runner.online import optimal_reward_per_step, run_online_abstraction

        # The bare env: the protocol runs 15 000 steps per job and needs no wrapper checks.
        env = make_env(cfg.env).unwrapped
        model = exact_model_for(cfg.env.id, env)
        result = run_online_abstraction(
            env,
            classifier_factory(cfg, env),
            opi_config(cfg),
            total_steps=cfg.online.total_steps,
            rebuild_every=cfg.online.rebuild_every,
            seed=cfg.seed,
            gamma=cfg.plan.gamma,
            # Only an env known to be deterministic may keep one transition per pair.
            deterministic=model is not None and model.is_deterministic,
        )
        np.save(out / "rewards.npy", result.rewards)
        rebuilds = {
            "step": result.rebuild_steps,
            "num_blocks": result.num_blocks,
            "num_state_blocks": result.num_state_blocks,
        }
        (out / "rebuilds.json").write_text(json.dumps(rebuilds))
        metrics = {
            "online/episodes": float(result.episodes),
            "online/mean_reward_per_step": float(result.rewards.mean()),
            "online/final_num_blocks": float(result.num_blocks[-1]) if result.num_blocks else 0.0,
        }
        if model is not None:
            metrics["online/minimal_blocks"] = float(minimal_partition(model).num_blocks)
            metrics["online/optimal_reward_per_step"] = optimal_reward_per_step(
                model, make_env(cfg.env).unwrapped, horizon=getattr(env, "max_steps", None)
            )
        (out / "metrics.json").write_text(json.dumps(metrics))

    path, cached = cache.get_or_compute(key, compute)
    result = StageResult(key, path, cached)
    result.metrics = result.read_json("metrics.json")
    return result


def online_series(cfg: RunConfig, result: StageResult) -> dict[str, tuple[list[int], list[float]]]:
    """What the run logs per step: the reward per time step over bins of ``online.bin_steps``
    (the Figure 3 curve; step = the bin's last step) and the blocks of each rebuild."""
    rewards = np.load(result.path / "rewards.npy")
    width = cfg.online.bin_steps
    bins = rewards[: len(rewards) // width * width].reshape(-1, width).mean(axis=1)
    rebuilds = result.read_json("rebuilds.json")
    bin_ends = ((np.arange(len(bins)) + 1) * width).tolist()
    return {
        "online/reward_per_step": (bin_ends, bins.tolist()),
        "online/num_blocks": (rebuilds["step"], [float(b) for b in rebuilds["num_blocks"]]),
        "online/num_state_blocks": (rebuilds["step"], [float(b) for b in rebuilds["num_state_blocks"]]),
    }
