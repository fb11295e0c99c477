"""The sqlite store: first contact from several processes at once, killed at any moment, damaged."""

from __future__ import annotations

import os
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from opi_runner.pipeline import sqlite_store

ROOT = Path(__file__).resolve().parents[2]
SETUP = "import sys; from opi_runner.pipeline.tracking import setup_experiment; print(setup_experiment(sys.argv[1], '', 'x'))"
# Prepended to a process: SIGKILL itself just before its KILL_AT-th sqlite statement (of any
# connection), i.e. at a chosen point of MLflow's ~1800 statements creating a store's tables.
KILL_HOOK = """
import os, signal, sqlite3
_kill_at, _count, _connect = int(os.environ["KILL_AT"]), [0], sqlite3.connect
def _traced(*args, **kwargs):
    conn = _connect(*args, **kwargs)
    def trace(statement):
        _count[0] += 1
        if _count[0] == _kill_at:
            os.kill(os.getpid(), signal.SIGKILL)
    conn.set_trace_callback(trace)
    return conn
sqlite3.connect = sqlite3.dbapi2.connect = _traced
"""


def killed_at(statement: int, code: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    """Run ``code`` in a fresh interpreter that SIGKILLs itself at sqlite statement ``statement``."""
    env = {**os.environ, "KILL_AT": str(statement), "OPI_PROJECT_ROOT": str(ROOT)}
    return subprocess.run(
        [sys.executable, "-c", KILL_HOOK + code, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=300
    )


def head_revision(database: Path) -> str:
    with sqlite3.connect(database) as db:
        return db.execute("SELECT version_num FROM alembic_version").fetchone()[0]


def test_processes_creating_a_fresh_store_at_once_all_succeed(tmp_path: Path) -> None:
    """Without the lock beside the database, MLflow's table creation races and all but one
    of four processes die ("table latest_metrics already exists")."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    procs = [
        subprocess.Popen([sys.executable, "-c", SETUP, uri], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for _ in range(4)
    ]
    results = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0, 0, 0], [err[-2000:] for _, err in results]
    # All four agree on one experiment.
    assert len({out.strip() for out, _ in results}) == 1


def test_a_job_killed_while_creating_the_store_leaves_none_and_the_next_job_finishes(runner) -> None:
    """Issue 32: a job SIGKILLed while MLflow made a fresh store's tables left a store every
    later job died on (``table _alembic_tmp_metrics already exists``). Jobs killed at three
    points of the creation leave only a temporary; the next job finishes on the store."""
    tmp_path = runner.tmp
    database = tmp_path / "mlflow.db"
    job = "import runpy, sys; sys.argv[0] = sys.argv[1]; del sys.argv[1]; runpy.run_path(sys.argv[0], run_name='__main__')"
    args = runner.args("scale=smoke", "stages=[collect]", "pictures=false")
    for statement in (20, 900, 1750):  # of ~1800: the first tables, mid-migration, the last ones
        proc = killed_at(statement, job, str(ROOT / "run.py"), *args, cwd=tmp_path)
        assert proc.returncode == -9, proc.stderr[-3000:]
        assert not database.exists(), f"killed at statement {statement}, the job left a store behind"
        assert list(tmp_path.glob(f"mlflow.db{sqlite_store.TEMP_INFIX}*")), "the kill missed the store's creation"
    proc = runner("scale=smoke", "stages=[collect]", "pictures=false")
    assert "collect/dataset_size" in proc.stdout + proc.stderr
    assert [r.info.status for r in runner.runs()] == ["FINISHED"]
    assert not list(tmp_path.glob(f"mlflow.db{sqlite_store.TEMP_INFIX}*")), "temporaries of the killed jobs are left"


@pytest.mark.parametrize("statement", [30, 700, 1500])
def test_a_store_left_half_made_is_made_anew_with_a_warning(tmp_path: Path, statement: int) -> None:
    """MLflow's own in-place creation (what a reader's first contact still does), killed: the
    next job's first contact says so, rebuilds the store (it holds no run) and logs to it."""
    database = tmp_path / "mlflow.db"
    uri = f"sqlite:///{database}"
    proc = killed_at(statement, "import sys, mlflow; mlflow.MlflowClient(sys.argv[1])", uri, cwd=tmp_path)
    assert proc.returncode == -9 and database.exists(), proc.stderr[-3000:]
    proc = subprocess.run([sys.executable, "-c", SETUP, uri], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"the MLflow store {database} was left half-made" in proc.stderr
    from mlflow.store.db.utils import _get_latest_schema_revision

    assert head_revision(database) == _get_latest_schema_revision()


def test_a_store_with_damaged_pages_is_refused_before_compute(tmp_path: Path) -> None:
    """Its header is intact, so sqlite would open it and MLflow log into it until a page it
    needs turns out garbage; the job refuses it at once, naming the key."""
    from opi_runner.pipeline.tracking import setup_experiment

    database = tmp_path / "mlflow.db"
    setup_experiment(f"sqlite:///{database}", "", "x")
    size, page = database.stat().st_size, 4096
    with open(database, "r+b") as fh:  # garbage over a stretch of pages past the header page
        fh.seek(size // 2 // page * page)
        fh.write(b"\xa5" * 8 * page)
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "run.py"),
            f"tracking.uri=sqlite:///{database}",
            f"cache_dir={tmp_path / 'cache'}",
            f"hydra.run.dir={tmp_path / 'outputs'}",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "OPI_PROJECT_ROOT": str(ROOT)},
    )
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert proc.stderr.startswith(f"error: tracking.uri='sqlite:///{database}': the MLflow store is damaged")
    assert "Traceback" not in proc.stderr and not (tmp_path / "cache").exists()


def test_a_store_in_a_missing_directory_is_not_made(tmp_path: Path) -> None:
    """Preflight refuses it (tests/pipeline/test_bad_input.py); a caller without preflight is
    told too, instead of the directory appearing (it used to, as root: /nonexistent_dir/)."""
    with pytest.raises(sqlite_store.StoreError, match="the directory .*/nope does not exist"):
        sqlite_store.ensure(tmp_path / "nope" / "mlflow.db")
    assert list(tmp_path.iterdir()) == []
