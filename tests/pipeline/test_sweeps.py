"""Multiruns: parent and children in MLflow, launchers, failure isolation, resume, parallel writes."""

from __future__ import annotations

import contextlib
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
    # Run names: the swept values only, by their short key.
    assert {k.info.run_name for k in kids} == {"ta=0 tc=0.0", "ta=0 tc=0.5", "ta=5 tc=0.0", "ta=5 tc=0.5"}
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
    # Re-sealed, so the cache's integrity check passes and the job fails reading it, in its run.
    from opi_runner.pipeline.cache import write_manifest

    write_manifest(dataset.parent, dataset.parent.name)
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


def _run_statuses(database: Path) -> list[str]:
    """Run statuses in a sqlite store, read without MLflow (so the poll never creates the store
    or holds a client across the job's writes); [] while there is no store yet."""
    import sqlite3

    try:
        with contextlib.closing(sqlite3.connect(f"file:{database}?mode=ro", uri=True, timeout=5)) as con:
            return [status for (status,) in con.execute("SELECT status FROM runs")]
    except sqlite3.Error:
        return []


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
            if _run_statuses(runner.tmp / "mlflow.db") == ["RUNNING"]:
                break
            if proc.poll() is not None:
                raise AssertionError(f"the job ended before its run started:\n{proc.stdout.read()[-3000:]}")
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


def _summary(runner, run_id: str) -> list[dict[str, str]]:
    import csv

    import mlflow

    path = mlflow.MlflowClient(runner.uri).download_artifacts(run_id, "summary.csv", str(runner.tmp))
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_rerun_of_a_finished_grid_submits_nothing_and_lists_every_point(runner) -> None:
    grid = ("-m", *BLOCKS, "thresholds.ta=0,5", "thresholds.tc=0.0,0.9", "resume=true")
    first = runner(*grid)
    (parent,) = parents(runner.runs())
    kids = {k.info.run_name: k for k in children(runner.runs())}
    # Only what varies names a child: no constant override, no path.
    assert set(kids) == {"ta=0 tc=0.0", "ta=0 tc=0.9", "ta=5 tc=0.0", "ta=5 tc=0.9"}
    rows = {r["job"]: r for r in _summary(runner, parent.info.run_id)}
    assert set(rows) == set(kids)
    for name, kid in kids.items():
        assert rows[name]["status"] == "FINISHED" and rows[name]["run"] == kid.info.run_id
        assert float(rows[name]["plan reward"]) == kid.data.metrics["plan/mean_episode_reward"]
        assert int(rows[name]["num_blocks"]) == kid.data.metrics["partition/num_blocks"]
        # The console and the sweep's run.log end with the same one-line-per-job table.
        line = next(x for x in first.stdout.splitlines() if x.startswith(name + " "))
        assert "FINISHED" in line and kid.info.run_id[:8] in line
        assert line in (runner.tmp / "multirun" / "run.log").read_text()
        # Before the table, one line per job (not its metric block).
        job = next(x for x in first.stdout.splitlines() if f"job {name}: " in x)
        assert f"job {name}: FINISHED num_blocks=" in job and f"(run {kid.info.run_id[:8]})" in job
    assert "partition/num_blocks" not in first.stdout + first.stderr
    assert parent.data.metrics["sweep/finished"] == 4

    # The same grid with the cache elsewhere: the same jobs, so nothing is submitted, and the
    # new parent lists every point with the run that computed it.
    again = runner(*grid, f"cache_dir={runner.tmp / 'other-cache'}")
    out = again.stdout + again.stderr
    assert out.count("already FINISHED") == 4 and "Launching" not in out
    runs = runner.runs()
    assert len(children(runs)) == 4
    second = next(p for p in parents(runs) if p.info.run_id != parent.info.run_id)
    assert second.info.status == "FINISHED"
    rows = {r["job"]: r for r in _summary(runner, second.info.run_id)}
    assert {n: (r["status"], r["run"]) for n, r in rows.items()} == {
        n: ("SKIPPED", k.info.run_id) for n, k in kids.items()
    }
    assert all(r["plan reward"] != "-" for r in rows.values())
    note = second.data.tags["mlflow.note.content"]
    assert all(f"runs/{k.info.run_id}" in note for k in kids.values())
    # No absolute path in any run's name or tags.
    for run in runs:
        assert str(runner.tmp) not in run.info.run_name
        assert not [v for v in run.data.tags.values() if str(runner.tmp) in v]


def test_bad_values_become_failed_children_that_never_ran(runner) -> None:
    # tc=1.5: refused by validation in the launching process, never submitted;
    # classifier=drn on blocks world: refused by the job's preflight, before its run opened.
    proc = runner("-m", *BLOCKS, "classifier=decision_tree,drn", "thresholds.tc=0.0,1.5", check=False)
    assert proc.returncode == 1
    assert "error: 3 of 4 jobs failed" in proc.stderr and "Traceback" not in proc.stderr
    assert "Launching 2 jobs" in proc.stdout + proc.stderr
    import mlflow

    client = mlflow.MlflowClient(runner.uri)
    (parent,) = parents(runner.runs())
    assert parent.info.status == "FAILED"
    kids = {k.info.run_name: k for k in children(runner.runs())}
    assert kids["decision_tree tc=0.0"].info.status == "FINISHED"
    for name in ("drn tc=0.0", "decision_tree tc=1.5", "drn tc=1.5"):
        kid = kids[name]
        assert kid.info.status == "FAILED" and kid.data.tags["opi.error"].startswith("error: ")
        assert not kid.data.metrics  # nothing ran
        text = open(client.download_artifacts(kid.info.run_id, "error.txt", str(runner.tmp))).read()
        assert ("thresholds.tc=1.5" if "1.5" in name else "classifier=drn") in text
    rows = {r["job"]: r["status"] for r in _summary(runner, parent.info.run_id)}
    assert sorted(rows.values()) == ["FAILED", "FAILED", "FAILED", "FINISHED"]


def test_a_grid_that_does_not_compose_leaves_nothing(runner) -> None:
    for args, hints in (
        (("thresholds.ta=0,5", "tc=0.0,0.9"), ("tc is not a setting; the top-level", "did you mean thresholds.tc?")),
        (("env=blocksworld,grid_pucks",), ("Available options in 'env': blocks_world",)),
    ):
        proc = runner("-m", *BLOCKS, *args, check=False)
        assert proc.returncode == 2, proc.stderr
        assert proc.stderr.startswith("error: ") and "Traceback" not in proc.stderr
        assert all(hint in proc.stderr for hint in hints), proc.stderr
        assert not (runner.tmp / "mlflow.db").exists()  # no store, no parent


def _wait_for(predicate, timeout: float, what: str):
    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            value = predicate()
        except Exception:  # noqa: BLE001 - the store is still being created
            value = None
        if value:
            return value
        time.sleep(0.3)
    raise AssertionError(f"timed out waiting for {what}")


def test_sigterm_ends_a_joblib_sweep_and_its_workers(runner) -> None:
    import os

    grid = ("-m", *BLOCKS, "collect.steps=100000", "seed=0,1,2,3", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2")
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "run.py"), *runner.args(*grid)],
        cwd=runner.tmp,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,  # its own process group: every worker of the sweep is in it
    )
    try:
        # The parent-run file is written once the store exists (no race on its creation).
        _wait_for(lambda: (runner.tmp / "multirun" / "mlflow_parent_run_id").exists(), 240, "the parent run")
        _wait_for(lambda: sum(k.info.status == "RUNNING" for k in children(runner.runs())) >= 1, 240, "a job")
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
        deadline = time.time() + 10
        while time.time() < deadline:
            try:
                os.killpg(proc.pid, 0)
            except ProcessLookupError:
                break
            time.sleep(0.2)
        else:
            raise AssertionError("processes of the sweep still alive 10 s after SIGTERM")
    finally:
        if proc.poll() is None:
            proc.kill()
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    assert proc.returncode == 143
    runs = runner.runs()
    assert not [r for r in runs if r.info.status == "RUNNING"]
    (parent,) = parents(runs)
    assert parent.info.status == "KILLED"
    assert any(k.info.status == "KILLED" for k in children(runs))

    runner(*grid)
    done = [k for k in children(runner.runs()) if k.info.status == "FINISHED"]
    assert sorted(k.data.params["seed"] for k in done) == ["0", "1", "2", "3"]  # each once
