"""run.py end to end as a subprocess at scale=smoke, into a temporary MLflow store."""

from __future__ import annotations

import pytest

from opi_runner.reports.store import open_client


def finished(runs):
    return [r for r in runs if r.info.status == "FINISHED"]


@pytest.mark.parametrize("env", ["blocks_world", "grid_pucks"])
def test_tabular_envs_end_to_end(runner, env: str) -> None:
    proc = runner(f"env={env}", "scale=smoke")
    # The UI over this store, and a link that opens the run (not MLflow 3's GenAI start page).
    assert f"mlflow ui --backend-store-uri {runner.uri}" in proc.stdout
    (run,) = runner.runs()
    assert f"/runs/{run.info.run_id}?workflowType=machine_learning" in proc.stdout
    # The job's run.log holds the results printed on the console; the name carries no path.
    result = [line for line in proc.stdout.splitlines() if line.startswith("plan/mean_episode_reward")]
    assert result and result[0] in (runner.tmp / "outputs" / "run.log").read_text()
    assert run.info.run_name == f"env={env} scale=smoke"
    assert run.info.status == "FINISHED"
    m, tags, params = run.data.metrics, run.data.tags, run.data.params
    for key in (
        "partition/num_blocks",
        "partition/num_state_blocks",
        "partition/minimal_blocks",
        "partition/minimal_state_blocks",
        "partition/ari",
        "plan/mean_episode_reward",
        "plan/optimal_episode_reward",
    ):
        assert key in m, key
    assert m["plan/mean_episode_reward"] <= m["plan/optimal_episode_reward"] + 1e-9
    # The whole OPI's seconds, every iteration's, not the last iteration's alone.
    assert m["partition/iterations"] > 1 and m["partition/seconds"] > m["partition/last_iteration_seconds"] > 0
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


def test_stage_subset_reads_cached_inputs(runner) -> None:
    # Without the cached dataset `stages=[partition]` is refused: tests/pipeline/test_bad_input.py.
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
    # Scored against the task's minimal homomorphism (3 blocks), and apart against action types.
    assert m["partition/minimal_blocks"] == 3 and "partition/ari" in m and "partition/ari_action_types" in m
    # Every OPI iteration is diagnosed against it, as step metrics.
    client = open_client(runner.uri)
    history = client.get_metric_history(run.info.run_id, "opi/diag_key_accuracy")
    assert len(history) == m["partition/iterations"] and all(0 <= h.value <= 1 for h in history)
    for name in ("diag_missing_rate", "diag_phantom_rate", "diag_uncertain_share", "diag_ari"):
        assert f"partition/{name}" in m


@pytest.mark.slow
def test_the_minimal_homomorphism_as_the_partition(runner) -> None:
    """partition_from=minimal: the planning ceiling of a dataset; its partition is the truth."""
    common = ("env=pucks_stack3", "collect=dqn", "classifier=drn", "thresholds=pucks", "scale=smoke", "pictures=false")
    runner(*common, "partition_from=minimal")
    (run,) = finished(runner.runs())
    m = run.data.metrics
    assert m["partition/ari"] == 1.0 and m["partition/num_blocks"] == m["partition/minimal_blocks"] == 5
    assert m["partition/iterations"] == 1 and "plan/mean_episode_reward" in m
    assert run.data.params["partition_from"] == "minimal"
