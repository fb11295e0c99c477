"""The job's pipeline: the selected stages, each through the cache (checks.preflight ran before)."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from opi_runner.pipeline.cache import StageCache
from opi_runner.pipeline.checks import check_collected
from opi_runner.pipeline.schema import RunConfig
from opi_runner.pipeline.stages import (
    StageResult,
    collect_series,
    collect_stage,
    load_partition,
    load_quotient,
    make_env,
    online_series,
    online_stage,
    partition_metrics,
    partition_stage,
    plan_stage,
    stage_plan,
    transfer_series,
    transfer_stage,
)
from opi_runner.pipeline.tracking import Tracker

log = logging.getLogger("opi_runner")


def _pictures(
    cfg: RunConfig,
    collected: StageResult,
    partitioned: StageResult,
    planned: StageResult | None,
    tracker: Tracker,
    out_dir: Path,
) -> None:
    """Learning curve, quotient graph and (pucks) the predicted blocks over a state."""
    from opi_runner import viz

    out_dir.mkdir(parents=True, exist_ok=True)
    series = collect_series(collected)
    if series.get("step"):
        path = out_dir / "collect_learning_curve.png"
        title = "DQN learning curve (collect=dqn)"
        if cfg.collect.name != "dqn":  # random and mixed collection follow a fixed policy: nothing learns
            title = f"collect={cfg.collect.name}: reward per episode of a fixed random policy (no learning)"
        viz.plot_learning_curve(series["step"], series["episode_reward"], path, title=title)
        tracker.log_artifact(path, "pictures")
    if planned is not None:
        quotient = load_quotient(planned)
        path = out_dir / "quotient_mdp.png"
        viz.plot_quotient_graph(quotient, path)
        tracker.log_artifact(path, "pictures")
    if cfg.env.id.startswith("opi/Pucks"):
        from opi_runner.experience import TransitionStore

        store = TransitionStore.load(collected.path / "dataset.npz")
        result = load_partition(partitioned)
        if any("diag_ari" in row for row in result.trace):
            path = out_dir / "opi_diagnosis.png"
            viz.plot_opi_diagnosis(
                result.trace, path, title=f"{cfg.env.name}: OPI per iteration, against the minimal homomorphism"
            )
            tracker.log_artifact(path, "pictures")
        for hand in (0, 1):
            rows = np.flatnonzero(store.observations["hand"] == hand)
            if not len(rows):
                continue
            i = int(rows[0])
            state = {k: v[i : i + 1] for k, v in store.observations.items()}
            blocks, confidence = result.classifier.predict_all_actions(state)
            size = state["image"].shape[-1]
            path = out_dir / f"partition_hand{hand}.png"
            viz.plot_pucks_partition(
                state["image"][0, 0],
                hand,
                blocks[0].reshape(size, size),
                confidence[0].reshape(size, size),
                path=path,
                num_blocks=result.num_blocks,  # same colour per block in both pictures
            )
            tracker.log_artifact(path, "pictures")


def run_pipeline(cfg: RunConfig, tracker: Tracker, output_dir: str | None) -> dict[str, float]:
    """Run the configured stages; return the summary metrics (also logged to the tracker)."""
    cache = StageCache(cfg.cache_dir)
    out_dir = Path(output_dir) if output_dir else Path(cfg.cache_dir).parent / "last_run"
    summary: dict[str, float] = {}
    stages, need = stage_plan(cfg)
    if skipped := sorted(set(cfg.stages) - stages):
        log.info("transfer.method=%s reads no %s of its source: skipped", cfg.transfer.method, ", ".join(skipped))
    cache_tags: dict[str, str] = {}

    if "online" in stages:
        _online(cfg, cache, tracker, summary, cache_tags, out_dir)
    if not stages & {"collect", "partition", "plan", "transfer"}:
        tracker.set_tags(cache_tags)
        tracker.log_metrics(summary)
        return summary

    collected = partitioned = planned = None
    if "collect" in need:
        collected = collect_stage(cfg, cache, allowed="collect" in stages)
        cache_tags["opi.cache.collect"] = collected.key
        summary.update(collected.metrics)
    if collected is not None and "collect" in stages:
        series = collect_series(collected)
        for name in ("episode_reward", "episode_length"):
            if series.get(name):
                tracker.log_series(f"collect/{name}", series["step"], series[name])
        for name in ("loss", "epsilon"):
            if series.get(name) and series.get(f"{name}_step"):
                tracker.log_series(f"collect/{name}", series[f"{name}_step"], series[name])

    if collected is not None and "partition" in need:
        check_collected(cfg, collected.metrics)
        partitioned = partition_stage(cfg, cache, collected, allowed="partition" in stages)
        cache_tags["opi.cache.partition"] = partitioned.key
        env = make_env(cfg.env)
        result = load_partition(partitioned)
        summary.update(partition_metrics(cfg, collected, result, env))
        env.close()
        for row in result.trace:
            step = int(row.get("iteration", 0))
            tracker.log_metrics(
                {f"opi/{k}": float(v) for k, v in row.items() if k != "iteration" and isinstance(v, (int, float))}, step
            )
    if partitioned is not None and "plan" in need:
        planned = plan_stage(cfg, cache, partitioned, collected)
        cache_tags["opi.cache.plan"] = planned.key
        summary.update(planned.metrics)
    transferred = None
    if "transfer" in stages and cfg.transfer.method != "none":
        transferred = transfer_stage(cfg, cache, collected, partitioned)
        cache_tags["opi.cache.transfer"] = transferred.key
        summary.update(transferred.metrics)
        series = transfer_series(transferred)
        for name in ("episode_reward", "episode_length", "success"):
            tracker.log_series(f"transfer/{name}", series["step"], series[name])

    tracker.set_tags(cache_tags)
    tracker.log_metrics(summary)
    if cfg.pictures and partitioned is not None:
        _pictures(cfg, collected, partitioned, planned, tracker, out_dir)
    if cfg.pictures and transferred is not None:
        from opi_runner import viz

        series = transfer_series(transferred)
        path = out_dir / "transfer_learning_curve.png"
        viz.plot_learning_curve(
            series["step"],
            series["success"],
            path,
            title=f"{cfg.transfer.name}, {cfg.transfer.method}: success per episode",
        )
        tracker.log_artifact(path, "pictures")
    return summary


def _online(
    cfg: RunConfig,
    cache: StageCache,
    tracker: Tracker,
    summary: dict[str, float],
    cache_tags: dict[str, str],
    out_dir: Path,
) -> None:
    """The online stage: its metrics, its per-step series and (pictures) its reward curve."""
    online = online_stage(cfg, cache)
    cache_tags["opi.cache.online"] = online.key
    summary.update(online.metrics)
    series = online_series(cfg, online)
    for name, (steps, values) in series.items():
        tracker.log_series(name, steps, values)
    if cfg.pictures:
        from opi_runner import viz

        out_dir.mkdir(parents=True, exist_ok=True)
        path = out_dir / "online_reward_per_step.png"
        steps, values = series["online/reward_per_step"]
        viz.plot_learning_curve(
            steps,
            values,
            path,
            window=1,
            title=f"{cfg.env.name}: reward per time step (bins of {cfg.online.bin_steps})",
        )
        tracker.log_artifact(path, "pictures")
