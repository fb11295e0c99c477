"""Stage 4, transfer: learn the target task with options from the source's quotient MDP, or one
of the DQN baselines (Section 5.1, Table 1)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from opi_runner.pipeline.cache import StageCache, stage_key
from opi_runner.pipeline.schema import RunConfig
from opi_runner.pipeline.stages.common import StageResult, config_dict, dqn_config, dqn_dict, env_dict
from opi_runner.pipeline.stages.partition import load_partition, state_keys


def transfer_key(cfg: RunConfig, collected_key: str | None, partitioned_key: str | None) -> str:
    """Cache key of the transfer stage: the pair, the method, the DQN, the seed and what the
    method reads of the source.

    A baseline learns the target task from scratch, so its key leaves the source out: the pairs
    of one target task share its baseline trials, as the paper's Table 1 does (its baseline
    numbers repeat per target), and a Table 1 sweep trains 20 baselines, not 50. Share-weights
    reads the source's DQN only (its dataset), not its partition: new OPI thresholds for a
    source leave its share-weights trials valid. ``None`` for what the method does not read
    (``pipeline.stages.TRANSFER_READS``)."""
    settings = {**config_dict(cfg.transfer), "target_env": env_dict(cfg.transfer.target_env)}
    if cfg.transfer.method == "baseline":
        for name in ("name", "source"):
            settings.pop(name)
        # The target task's DQN: the collection's settings with the transfer budget.
        dqn = _transfer_dqn(dqn_dict(dqn_config(cfg, cfg.transfer.steps)))
        return stage_key("transfer", {"transfer": settings, "dqn": dqn, "seed": cfg.seed, "device": cfg.device})
    # The collection's DQN settings, less those of the collection alone (the source's own key has them).
    spec = {
        "transfer": settings,
        "dqn": _transfer_dqn(dqn_dict(cfg.collect.dqn)),
        "seed": cfg.seed,
        "device": cfg.device,
    }
    assert collected_key is not None  # share-weights and options read the source's collection
    if cfg.transfer.method == "share_weights":
        return stage_key("transfer", spec, {"collect": collected_key})
    spec["tc"] = cfg.thresholds.tc
    if cfg.plan.quotient != "block":  # the options plan in the source's quotient
        spec["quotient"] = cfg.plan.quotient
    if cfg.plan.gamma != 0.99:  # ... with its discount (0.99 before it was a setting here)
        spec["plan_gamma"] = cfg.plan.gamma
    assert partitioned_key is not None  # options read its partition
    return stage_key("transfer", spec, {"collect": collected_key, "partition": partitioned_key})


# DQN settings that only the collection uses (guided exploration, the greedy evaluation): a
# target's DQN explores uniformly and is not evaluated greedily, so its trials do not depend on them.
COLLECTION_ONLY = ("explore_succeed_prob", "eval_episodes")


def _transfer_dqn(settings: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in settings.items() if k not in COLLECTION_ONLY}


def transfer_stage(
    cfg: RunConfig, cache: StageCache, collected: StageResult | None, partitioned: StageResult | None
) -> StageResult:
    """Writes ``metrics.json`` (``transfer/steps_to_80pct`` and the rest) and the per-episode
    ``series.json``. ``collected`` and ``partitioned``: the source's stages, None where the
    method does not read them (``pipeline.stages.TRANSFER_READS``)."""
    key = transfer_key(cfg, collected.key if collected else None, partitioned.key if partitioned else None)
    target = cfg.transfer.target_env
    assert target is not None  # preflight checks it

    def compute(out: Path) -> None:
        from opi_runner.quotient import QuotientMDP
        from opi_runner.transfer import TransferSource, train_on_target

        reads: dict[str, Any] = {}
        if partitioned is not None:
            result = load_partition(partitioned)
            keys = None
            if cfg.plan.quotient == "state_block" and collected is not None:
                keys = state_keys(cfg, cache, partitioned, collected)
            reads.update(quotient=QuotientMDP.from_partition(result, state_keys=keys), classifier=result.classifier)
        if collected is not None and (collected.path / "dqn.zip").exists():
            reads["dqn_path"] = collected.path / "dqn.zip"
        source = TransferSource(tc=cfg.thresholds.tc, gamma=cfg.plan.gamma, **reads)
        dqn = dqn_config(cfg, cfg.transfer.steps)
        trained = train_on_target(
            cfg.transfer.settings(),
            source,
            target.id,
            dict(target.kwargs),
            dqn,
            seed=cfg.seed,
            device=cfg.device,
            progress=True,
        )
        metrics = {f"transfer/{k}": v for k, v in trained.summary().items()}
        (out / "metrics.json").write_text(json.dumps(metrics))
        series = {
            "step": trained.episode_end_steps.tolist(),
            "episode_reward": trained.episode_returns.tolist(),
            "episode_length": trained.episode_lengths.tolist(),
            "success": trained.episode_successes.astype(float).tolist(),
            "option": trained.episode_options.tolist(),
        }
        (out / "series.json").write_text(json.dumps(series))

    path, cached = cache.get_or_compute(key, compute)
    result = StageResult(key, path, cached)
    result.metrics = result.read_json("metrics.json")
    return result


def transfer_series(result: StageResult) -> dict[str, list[float]]:
    """Per-episode end step, return, length, success and option share of the target run."""
    return result.read_json("series.json", {})
