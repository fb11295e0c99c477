"""Multiruns: parent and children in MLflow, launchers, failure isolation, resume, parallel writes."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]

BLOCKS = ("scale=smoke", "pictures=false")


def children(runs):
    return [r for r in runs if "mlflow.parentRunId" in r.data.tags]


def parents(runs):
    return [r for r in runs if r.data.tags.get("opi.kind") == "sweep"]


def test_threshold_grid_with_joblib(runner) -> None:
    proc = runner(
        "-m", *BLOCKS, "thresholds.ta=0,5", "thresholds.tc=0.0,0.5", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2"
    )
    runs = runner.runs()
    (parent,) = parents(runs)
    kids = children(runs)
    assert len(kids) == 4 and {k.data.tags["mlflow.parentRunId"] for k in kids} == {parent.info.run_id}
    assert all(k.info.status == "FINISHED" for k in kids) and parent.info.status == "FINISHED"
    grid = {(k.data.params["thresholds.ta"], k.data.params["thresholds.tc"]) for k in kids}
    assert grid == {("0", "0.0"), ("0", "0.5"), ("5", "0.0"), ("5", "0.5")}
    # Run names come from the overrides.
    assert all("thresholds.ta=" in k.info.run_name for k in kids)
    # The dataset was collected once for the whole grid.
    assert len({k.data.tags["opi.cache.collect"] for k in kids}) == 1

    again = runner("-m", *BLOCKS, "thresholds.ta=0,5", "thresholds.tc=0.0,0.5")
    assert (again.stdout + again.stderr).count("already FINISHED") == 4
    assert len(children(runner.runs())) == 4  # nothing re-ran
    assert proc.returncode == 0


def test_failing_job_does_not_stop_its_siblings(runner) -> None:
    runner(*BLOCKS, "seed=1", "stages=[collect]")
    (dataset,) = (runner.tmp / "cache").glob("collect-*/dataset.npz")
    dataset.write_bytes(b"not a zip file")
    proc = runner("-m", *BLOCKS, "seed=0,1,2", check=False)
    assert proc.returncode != 0
    kids = {k.data.params["seed"]: k for k in children(runner.runs())}
    assert kids["1"].info.status == "FAILED"
    assert kids["0"].info.status == kids["2"].info.status == "FINISHED"
    import mlflow

    client = mlflow.MlflowClient(runner.uri)
    assert "traceback.txt" in {a.path for a in client.list_artifacts(kids["1"].info.run_id)}
    text = client.download_artifacts(kids["1"].info.run_id, "traceback.txt", str(runner.tmp))
    assert "DatasetError" in open(text).read()
    (parent,) = parents(runner.runs())
    assert parent.info.status == "FAILED"
    # Running the sweep again redoes only the failed job (still failing: its file is corrupt).
    again = runner("-m", *BLOCKS, "seed=0,1,2", check=False)
    assert (again.stdout + again.stderr).count("already FINISHED") == 2


def test_four_parallel_jobs_lose_nothing(runner) -> None:
    runner("-m", *BLOCKS, "seed=0,1,2,3", "hydra/launcher=joblib", "hydra.launcher.n_jobs=4")
    import mlflow

    client = mlflow.MlflowClient(runner.uri)
    kids = children(runner.runs())
    assert len(kids) == 4 and all(k.info.status == "FINISHED" for k in kids)
    for kid in kids:
        history = client.get_metric_history(kid.info.run_id, "collect/episode_reward")
        assert len(history) == kid.data.metrics["collect/episodes"] > 0
        assert np.isfinite(kid.data.metrics["plan/mean_episode_reward"])


def test_submitit_local_launcher(runner) -> None:
    runner("-m", *BLOCKS, "seed=0,1", "hydra/launcher=submitit_local", "hydra.launcher.timeout_min=10")
    kids = children(runner.runs())
    assert len(kids) == 2 and all(k.info.status == "FINISHED" for k in kids)


def test_sigterm_ends_the_run_killed(runner) -> None:
    args = runner.args("scale=smoke", "collect.steps=2000000", "pictures=false")
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "run.py"), *args],
        cwd=runner.tmp,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        deadline = time.time() + 120
        while time.time() < deadline:
            try:
                runs = runner.runs()
            except Exception:  # noqa: BLE001 - the store may not exist yet
                runs = []
            if runs and runs[0].info.status == "RUNNING":
                break
            time.sleep(0.5)
        else:
            raise AssertionError("the run never started")
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    (run,) = runner.runs()
    assert run.info.status == "KILLED"
    assert proc.returncode != 0
