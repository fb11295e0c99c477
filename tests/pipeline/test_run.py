"""run.py end to end as a subprocess at scale=smoke, into a temporary MLflow store."""

from __future__ import annotations

import pytest


def finished(runs):
    return [r for r in runs if r.info.status == "FINISHED"]


@pytest.mark.parametrize("env", ["blocks_world", "grid_pucks"])
def test_tabular_envs_end_to_end(runner, env: str) -> None:
    proc = runner(f"env={env}", "scale=smoke")
    assert "plan/mean_episode_reward" in proc.stdout and "make ui" in proc.stdout
    (run,) = runner.runs()
    assert run.info.status == "FINISHED"
    m, tags, params = run.data.metrics, run.data.tags, run.data.params
    for key in ("partition/num_blocks", "partition/num_state_blocks", "partition/minimal_blocks",
                "partition/minimal_state_blocks", "partition/ari", "plan/mean_episode_reward",
                "plan/optimal_episode_reward"):
        assert key in m, key
    assert m["plan/mean_episode_reward"] <= m["plan/optimal_episode_reward"] + 1e-9
    assert tags["opi.seed"] == "0" and "git.commit" in tags and tags["opi.cache.collect"].startswith("collect-")
    assert params["env.name"] == env and params["scale.name"] == "smoke"
    import mlflow

    client = mlflow.MlflowClient(runner.uri)
    history = client.get_metric_history(run.info.run_id, "collect/episode_reward")
    assert len(history) > 1 and len({h.step for h in history}) == len(history)
    artifacts = {a.path for a in client.list_artifacts(run.info.run_id)}
    assert {"config", "pictures"} <= artifacts


def test_repeated_command_recomputes_nothing(runner) -> None:
    runner("scale=smoke")
    second = runner("scale=smoke")
    log = second.stdout + second.stderr
    for stage in ("collect", "partition", "plan"):
        assert f"cache hit {stage}-" in log
    a, b = runner.runs()
    assert a.data.metrics["plan/mean_episode_reward"] == b.data.metrics["plan/mean_episode_reward"]


def test_stage_subset_needs_cached_inputs(runner) -> None:
    proc = runner("scale=smoke", "stages=[partition]", check=False)
    assert proc.returncode == 2 and "add collect to stages" in proc.stderr
    runner("scale=smoke", "stages=[collect]")
    runner("scale=smoke", "stages=[partition]")
    runs = runner.runs()
    assert "partition/num_blocks" in runs[0].data.metrics and "plan/mean_episode_reward" not in runs[0].data.metrics


@pytest.mark.slow
def test_pucks_dqn_drn_end_to_end(runner) -> None:
    runner("env=pucks_stack2", "collect=dqn", "classifier=drn", "thresholds=pucks", "scale=smoke")
    (run,) = finished(runner.runs())
    m = run.data.metrics
    assert m["collect/dataset_size"] == 200
    assert "partition/num_blocks" in m and "plan/mean_episode_reward" in m
    assert "partition/ari" in m  # scored against the ground-truth labels


@pytest.mark.slow
def test_transfer_methods_through_a_multirun(runner) -> None:
    """The three Table 1 methods on one pair share the cached source stages."""
    proc = runner("-m", "env=pucks_stack2", "collect=dqn", "classifier=drn", "thresholds=pucks", "scale=smoke",
                  "transfer=stack2_to_stack3", "transfer.method=options,baseline,share_weights", "pictures=false")
    kids = [r for r in runner.runs() if "mlflow.parentRunId" in r.data.tags]
    assert sorted(k.data.params["transfer.method"] for k in kids) == ["baseline", "options", "share_weights"]
    assert all(k.info.status == "FINISHED" for k in kids)
    assert len({k.data.tags["opi.cache.partition"] for k in kids}) == 1  # one source for all methods
    assert len({k.data.tags["opi.cache.transfer"] for k in kids}) == 3
    for kid in kids:
        m = kid.data.metrics
        assert "transfer/steps_to_80pct" in m and m["transfer/episodes"] > 0
        assert m["transfer/num_timesteps"] >= 300
    options = next(k for k in kids if k.data.params["transfer.method"] == "options")
    assert options.data.metrics["transfer/option_episode_share"] > 0
    assert proc.returncode == 0
