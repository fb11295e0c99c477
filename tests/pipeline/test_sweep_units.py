"""Sweep bookkeeping without running a sweep: names, errors, identity, stale runs."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time

from opi_runner.pipeline import liveness, sweep, tracking


def test_run_names_carry_only_what_varies() -> None:
    grid = [
        [
            "+sweep=thresholds_blocks_world",
            "resume=False",
            "cache_dir=/tmp/x",
            f"thresholds.ta={ta}",
            f"thresholds.tc={tc}",
        ]
        for ta in (0, 5)
        for tc in (0.0, 0.9)
    ]
    varying = sweep.varying_keys(grid)
    assert varying == ["thresholds.ta", "thresholds.tc"]
    assert [sweep.run_name(job, varying) for job in grid] == [
        "ta=0 tc=0.0",
        "ta=0 tc=0.9",
        "ta=5 tc=0.0",
        "ta=5 tc=0.9",
    ]
    # Two varying keys with the same last part keep their full names; paths never show.
    grid = [[f"seed={s}", f"env.kwargs.seed={s}"] for s in (1, 2)]
    assert sweep.run_name(grid[0], sweep.varying_keys(grid)) == "seed=1 env.kwargs.seed=1"
    assert sweep.run_name(["tracking.uri=sqlite:////a/b.db", "cache_dir=/a/c", "env=grid_pucks"]) == "env=grid_pucks"
    assert sweep.run_name(["tracking.uri=sqlite:////a/b.db"]) == "default"


def test_compose_error_names_the_key_it_may_have_meant() -> None:
    exc = RuntimeError("Could not override 'tc'.\nTo append to your config use +tc=0.0")
    text = sweep.compose_error(["cache_dir=/x", "tc=0.0"], exc)
    # One wording for an unknown key, in sweeps and single runs alike (schema.unknown_key_error).
    assert text.startswith(
        "the grid point 'tc=0.0' does not compose: tc is not a setting; the top-level settings are: "
    )
    assert text.endswith("(did you mean thresholds.tc?)")


def test_identity_leaves_out_where_a_job_logs_and_caches() -> None:
    a = {"seed": 0, "cache_dir": "/a", "tracking": {"uri": "sqlite:////a/m.db"}, "pictures": True}
    b = {"seed": 0, "cache_dir": "/b", "tracking": {"uri": "sqlite:////b/m.db"}, "pictures": False}
    assert tracking.config_hash(tracking.job_identity(a)) == tracking.config_hash(tracking.job_identity(b))
    assert tracking.job_identity({**a, "seed": 1}) != tracking.job_identity(a)


def test_artifacts_live_beside_the_store() -> None:
    assert tracking.artifacts_beside("sqlite:////data/x/mlflow.db") == "/data/x/mlruns"
    assert tracking.artifacts_beside("http://server:5000") == ""


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_stale_runs_are_marked_killed(tmp_path) -> None:
    import mlflow

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    exp = tracking.setup_experiment(uri, str(tmp_path / "mlruns"), "e")
    client = mlflow.MlflowClient(uri)
    here = socket.gethostname()
    old = str(int(time.time() - 2 * liveness.STALE_SECONDS))
    tags = {
        "dead": {liveness.PID_TAG: str(_dead_pid()), liveness.HOST_TAG: here},
        "alive": {liveness.PID_TAG: str(os.getpid()), liveness.HOST_TAG: here, liveness.HEARTBEAT_TAG: old},
        "silent": {liveness.PID_TAG: "1", liveness.HOST_TAG: "elsewhere", liveness.HEARTBEAT_TAG: old},
        "beating": {
            liveness.PID_TAG: "1",
            liveness.HOST_TAG: "elsewhere",
            liveness.HEARTBEAT_TAG: str(int(time.time())),
        },
    }
    ids = {name: client.create_run(exp, run_name=name, tags=t).info.run_id for name, t in tags.items()}
    reaped = tracking.reap_stale_runs(uri, exp)
    assert sorted(reaped) == sorted([ids["dead"], ids["silent"]])
    status = {name: client.get_run(i).info.status for name, i in ids.items()}
    assert status == {"dead": "KILLED", "alive": "RUNNING", "silent": "KILLED", "beating": "RUNNING"}
    assert "died" in client.get_run(ids["dead"]).data.tags[tracking.ERROR_TAG]
