"""Sweeps on a real one-node SLURM cluster with accounting (`make test-cluster`).

Each test has a pytest timeout and each sweep a subprocess timeout: a sweep that hangs (what
submitit does when it cannot read a job's state) fails the test instead of blocking the suite.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest
from clusterlib import BLOCKS, ROOT, by_param, children, needs_sweeper, parents

pytestmark = pytest.mark.slurm

SWEEP_TIMEOUT = 300  # a 2-job smoke sweep takes ~30 s on 2 cores


@pytest.mark.timeout(2 * SWEEP_TIMEOUT + 60)
def test_grid_finishes_and_a_rerun_submits_nothing(runner, slurm) -> None:
    runner("-m", *BLOCKS, "seed=0,1", *slurm.overrides, timeout=SWEEP_TIMEOUT)
    runs = runner.runs()
    (parent,) = parents(runs)
    kids = by_param(runs, "seed")
    assert set(kids) == {"0", "1"} and all(k.info.status == "FINISHED" for k in kids.values())
    assert parent.info.status == "FINISHED"
    assert all(k.data.tags["mlflow.parentRunId"] == parent.info.run_id for k in kids.values())
    submitted = slurm.settled()
    assert len(submitted) == 2 and set(submitted.values()) == {"COMPLETED"}, submitted
    # submitit's logs of each job: <sweep dir>/.submitit/<job id>/ (README says so).
    logs = {p.parent.name for p in (runner.tmp / "multirun" / ".submitit").glob("*/*_log.out")}
    assert logs == set(submitted)

    runner("-m", *BLOCKS, "seed=0,1", *slurm.overrides, timeout=SWEEP_TIMEOUT)
    ran = [k.info.run_id for k in children(runner.runs()) if "job/seconds" in k.data.metrics]
    assert sorted(ran) == sorted(k.info.run_id for k in kids.values())  # nothing ran again
    # Finished jobs are skipped in the launching process: nothing reaches the queue.
    needs_sweeper("skipping finished jobs before submission")
    assert slurm.jobs() == submitted


@pytest.mark.timeout(SWEEP_TIMEOUT + 60)
def test_a_bad_value_fails_in_mlflow_while_slurm_says_completed(runner, slurm) -> None:
    proc = runner("-m", *BLOCKS, "seed=0,-1", *slurm.overrides, timeout=SWEEP_TIMEOUT, check=False)
    assert proc.returncode != 0
    kids = by_param(runner.runs(), "seed")
    assert kids["0"].info.status == "FINISHED"
    # To SLURM every submitted job ran to its end, one whose Python raised too (before the
    # launching-process sweeper, seed=-1 was submitted): Hydra catches the error and returns it.
    assert set(slurm.settled().values()) == {"COMPLETED"}
    # MLflow is the source of truth: the bad value is a FAILED child.
    needs_sweeper("a FAILED child for a job that fails before its run opens")
    assert kids["-1"].info.status == "FAILED"
    (parent,) = parents(runner.runs())
    assert parent.info.status == "FAILED"


def _wait(what: str, seconds: float, check) -> object:
    end = time.time() + seconds
    while time.time() < end:
        found = check()
        if found:
            return found
        time.sleep(1)
    raise AssertionError(f"{what} did not happen in {seconds} s")


@pytest.mark.timeout(SWEEP_TIMEOUT + 120)
def test_scancel_ends_the_run_killed_and_the_sweep_returns(runner, slurm) -> None:
    # Job 0 collects for minutes, job 1 for seconds. Cancel job 0 once its MLflow run is RUNNING:
    # submitit's own launcher would stop at job 0 then, not waiting for job 1.
    args = runner.args("-m", *BLOCKS, "collect.steps=3000000,300000", *slurm.overrides)
    env = {**os.environ, "OPI_PROJECT_ROOT": str(ROOT), "PYTHONUNBUFFERED": "1"}
    sweep = subprocess.Popen(
        [sys.executable, str(ROOT / "run.py"), *args],
        cwd=runner.tmp,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:

        def long_job_running():
            try:
                kid = by_param(runner.runs(), "collect.steps").get("3000000")
            except Exception:  # noqa: BLE001 - sqlite busy
                return None
            return kid if kid is not None and kid.info.status == "RUNNING" else None

        # Submitted means the launching process has created the store: reading it earlier races its creation.
        _wait("the sweep's submission", 120, lambda: [j for j in slurm.queued() if j.endswith("_0")])
        _wait("the long job's MLflow run to start", 120, long_job_running)
        (job_id,) = [j for j in slurm.queued() if j.endswith("_0")]
        subprocess.run(["scancel", job_id], check=True, timeout=30)
        out, _ = sweep.communicate(timeout=SWEEP_TIMEOUT)
    finally:
        if sweep.poll() is None:
            sweep.kill()
            sweep.communicate()
    assert sweep.returncode != 0, out[-3000:]
    assert f"SLURM job {job_id} ended without a result" in out  # the launcher waited for the others
    kids = by_param(runner.runs(), "collect.steps")
    assert kids["3000000"].info.status == "KILLED"
    assert kids["300000"].info.status == "FINISHED"
    (parent,) = parents(runner.runs())
    assert parent.info.status in ("FAILED", "KILLED")
    assert slurm.settled()[job_id].startswith("CANCELLED")  # and nothing of the sweep left running
