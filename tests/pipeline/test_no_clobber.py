"""Nothing a user runs overwrites committed results of another run: each scale's results have a
folder of their own, a report refuses to replace committed results made from other runs, and a
``make reproduce-*`` without SCALE says what it would run before anything starts."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest
from fake_store import make_store

from opi_runner.project import ROOT_ENV
from opi_runner.reports import fig5, plan, table1
from opi_runner.reports.store import read_archive, results_dir

ROOT = Path(__file__).resolve().parents[2]


def _cell(ta: int, reward: float, seed: int = 0, start_time: int = 1000) -> dict:
    params = {"env.name": "pucks_stack2", "thresholds.ta": ta, "thresholds.tc": 0.9, "seed": seed}
    return {"params": params, "metrics": {"plan/mean_episode_reward": reward}, "start_time": start_time}


def _rewards(folder: Path) -> dict[str, str]:
    return {r["ta"]: r["mean_reward"] for r in csv.DictReader(open(folder / "fig5.csv"))}


def test_each_scale_writes_a_folder_of_its_own(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(ROOT_ENV, str(tmp_path))
    for scale, reward in (("small", 7.0), ("smoke", 1.0)):
        where = tmp_path / scale
        where.mkdir()
        uri = make_store(where, f"fig5-{scale}", [_cell(100, reward)])
        assert fig5.main(["--scale", scale, "--tracking-uri", uri]) == 0
    small, smoke = results_dir("fig5-small"), results_dir("fig5-smoke")
    assert small == tmp_path / "results" / "fig5-small" and smoke == tmp_path / "results" / "fig5-smoke"
    assert _rewards(small) == {"100": "7.0000"} and _rewards(smoke) == {
        "100": "1.0000"
    }  # the smoke run left small alone
    assert [r.params["seed"] for r in read_archive(small / "runs" / "fig5-small.jsonl")] == ["0"]


def _ignored(path: str) -> bool:
    return subprocess.run(["git", "check-ignore", "-q", path], cwd=ROOT, check=False).returncode == 0


def test_smoke_results_are_never_committed() -> None:
    assert _ignored("results/table1-smoke/table1.md") and _ignored("results/fig5-smoke/runs/fig5-smoke.jsonl")
    assert not _ignored("results/table1-small/table1.md")


def _git(cwd: Path, *args: str) -> None:
    subprocess.run(
        ["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], cwd=cwd, check=True, capture_output=True
    )


def _committed_table(tmp_path: Path) -> tuple[Path, str]:
    """A repository with the committed Table 1 of one trial; returns its folder and table1.csv."""
    repo = tmp_path / "repo"
    out = repo / "results" / "table1-small"
    out.mkdir(parents=True)
    _git(repo, "init", "-q")
    first = tmp_path / "first"
    first.mkdir()
    trial = {
        "params": {"transfer.name": "stack2_to_stack3", "transfer.method": "options", "seed": 0},
        "metrics": {"transfer/num_timesteps": 5000.0, "transfer/steps_to_80pct": 1000.0},
        "start_time": 1000,
    }
    uri = make_store(first, "table1-small", [trial])
    assert table1.main(["--scale", "small", "--tracking-uri", uri, "--out", str(out)]) == 0
    _git(repo, "add", ".")
    _git(repo, "commit", "-qm", "results")
    # The same runs again (its store and archive agree): the same files, nothing refused.
    assert table1.main(["--scale", "small", "--tracking-uri", uri, "--out", str(out)]) == 0
    return out, (out / "table1.csv").read_text()


def _later_store(tmp_path: Path) -> str:
    later = tmp_path / "later"
    later.mkdir()
    rerun = {
        "params": {"transfer.name": "stack2_to_stack3", "transfer.method": "options", "seed": 0},
        "metrics": {"transfer/num_timesteps": 5000.0, "transfer/steps_to_80pct": 3000.0},
        "start_time": 9000,
    }
    return make_store(later, "table1-small", [rerun])


def test_a_report_refuses_to_replace_committed_results_made_from_other_runs(tmp_path: Path) -> None:
    out, committed = _committed_table(tmp_path)
    archive = out / "runs" / "table1-small.jsonl"
    kept = archive.read_text()
    uri = _later_store(tmp_path)  # a rerun of the same trial: the latest run would replace it
    with pytest.raises(
        SystemExit,
        match=r"would replace committed results in .*table1-small with other ones \(table1.csv, table1.md",
    ):
        table1.main(["--scale", "small", "--tracking-uri", uri, "--out", str(out)])
    assert (out / "table1.csv").read_text() == committed and archive.read_text() == kept  # nothing written
    assert [p.name for p in out.parent.iterdir()] == ["table1-small"]  # nor left behind
    # The store's runs alone (--no-archive) are other results too.
    with pytest.raises(SystemExit, match="--force \\(FORCE=1 for make\\)"):
        table1.main(["--scale", "small", "--tracking-uri", uri, "--out", str(out), "--no-archive"])
    # A query writes nothing and is never refused.
    assert table1.main(["--scale", "small", "--tracking-uri", uri, "--out", str(out), "--todo"]) == 0
    # On purpose: --force replaces them, and the archive keeps both runs.
    assert table1.main(["--scale", "small", "--tracking-uri", uri, "--out", str(out), "--force"]) == 0
    assert "3000 +- 0" in (out / "table1.csv").read_text()
    assert len(read_archive(archive)) == 2


def test_a_faithful_rerun_leaves_the_committed_files_as_they_are(tmp_path: Path, capsys) -> None:
    """New runs with the committed numbers (a deterministic study run again on a fresh clone):
    the report goes through, and neither its results, its pictures nor the committed archive change."""
    repo = tmp_path / "repo"
    out = repo / "results" / "fig5-small"
    out.mkdir(parents=True)
    _git(repo, "init", "-q")
    for where in ("first", "again"):
        (tmp_path / where).mkdir()
        uri = make_store(tmp_path / where, "fig5-small", [_cell(100, 7.0)])  # a new run id each time
        assert fig5.main(["--scale", "small", "--tracking-uri", uri, "--out", str(out)]) == 0
        if where == "first":
            picture = (out / "fig5.png").read_bytes()
            (out / "fig5.png").write_bytes(picture + b"another caption")  # a picture from other code or times
            _git(repo, "add", ".")
            _git(repo, "commit", "-qm", "results")
    assert "left as committed: fig5.png, " in capsys.readouterr().out
    status = subprocess.run(["git", "status", "--porcelain"], cwd=repo, capture_output=True, text=True, check=True)
    assert status.stdout == ""
    assert len(read_archive(out / "runs" / "fig5-small.jsonl")) == 1


def test_an_uncommitted_folder_takes_any_runs(tmp_path: Path) -> None:
    """Results not in git (a scratch --out, a scale no one committed) are the user's to replace."""
    out = tmp_path / "scratch"
    for where in ("a", "b"):
        (tmp_path / where).mkdir()
        uri = make_store(
            tmp_path / where, "fig5-small", [_cell(100, 5.0 if where == "a" else 9.0, start_time=ord(where))]
        )
        assert fig5.main(["--scale", "small", "--tracking-uri", uri, "--out", str(out)]) == 0
    assert _rewards(out) == {"100": "9.0000"}


def _template(root: Path, name: str, params: str) -> None:
    sweep = root / "multirun_templates" / "sweep"
    sweep.mkdir(parents=True, exist_ok=True)
    (sweep / f"{name}.yaml").write_text(f"hydra:\n  sweeper:\n    params:\n{params}")


def test_the_plan_counts_the_grid_and_the_committed_hours(tmp_path: Path) -> None:
    from opi_runner.reports.store import Run, write_archive

    _template(tmp_path, "grid_small_a", "      env: a,b\n      thresholds.ta: 0,100\n      thresholds.tc: 0.9\n")
    _template(tmp_path, "grid_small_b", "      env: a,b\n      thresholds.ta: 100\n      thresholds.tc: 0.5,0.9\n")

    def job(overrides: str, seconds: float, start: int) -> Run:
        return Run({}, {"job/seconds": seconds}, start_time=start, tags={"opi.overrides": overrides})

    write_archive(
        tmp_path / "results" / "grid-small" / "runs" / "grid-small.jsonl",
        [
            job("+sweep=grid_small_a env=a thresholds.ta=0", 3600, 1),  # tc from the template: 0.9
            job("+sweep=grid_small_a env=a thresholds.ta=100", 9000, 2),
            job("+sweep=grid_small_b env=a thresholds.tc=0.5", 1800, 3),  # ta from the template: 100
            job("+sweep=grid_small_a env=a thresholds.ta=100", 1800, 4),  # the latest run of a job counts
            Run({}, {}, start_time=5, tags={"opi.overrides": "env=a,b"}),  # a sweep's parent: no job
        ],
    )
    text = plan.plan_text("grid", "small", "reproduce-grid", tmp_path)
    # a: 4 jobs, b: 4, of which (a|b, 100, 0.9) are both's: 6 jobs; 3 of them ran, 2 hours in all.
    assert "make reproduce-grid SCALE=small: 6 jobs" in text
    assert "estimated 2.0 CPU hours: the job/seconds of the committed runs of 3 of these jobs" in text
    assert "3 jobs have no committed run" in text
    assert "make reproduce-grid SCALE=smoke" in text and "results/grid-small/" in text
    _template(tmp_path / "fresh", "grid_small_a", "      env: a\n")
    assert "no committed runs at this scale" in plan.plan_text("grid", "small", "reproduce-grid", tmp_path / "fresh")


def test_asking_without_a_terminal_stops_and_reads_nothing() -> None:
    """No terminal: it says how to start and exits 2 at once (a read of stdin would hang here)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "opi_runner.reports.plan", "table1", "--scale", "small", "--ask"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    out, _ = proc.communicate(timeout=60)  # stdin stays open and empty
    assert proc.returncode == 2, out
    assert "make reproduce-table1 SCALE=small: 150 jobs" in out
    assert "not started" in out and "make reproduce-table1 SCALE=smoke" in out and "YES=1" in out


def _make_n(*args: str) -> str:
    env = {k: v for k, v in os.environ.items() if k not in ("SCALE", "YES", "MAKEFLAGS", "MFLAGS")}
    return subprocess.run(
        ["make", "-n", "reproduce-table1", *args], cwd=ROOT, env=env, capture_output=True, text=True, check=True
    ).stdout


@pytest.mark.parametrize(("args", "asks"), [((), True), (("SCALE=small",), False), (("YES=1",), False)])
def test_reproduce_asks_only_when_no_scale_was_named(args: tuple[str, ...], asks: bool) -> None:
    (line,) = [line for line in _make_n(*args).splitlines() if "opi_runner.reports.plan table1" in line]
    assert "--scale small" in line and ("--ask" in line) == asks


def test_reproduce_without_scale_starts_nothing_without_a_terminal(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("SCALE", "YES", "MAKEFLAGS", "MFLAGS")}
    # Should the question ever be skipped, the sweep fails at its first compose instead of running.
    command = ["make", "-s", "reproduce-table1", f"TRACKING_URI=sqlite:///{tmp_path}/mlflow.db", "OVERRIDES=no_such=1"]
    proc = subprocess.run(
        command, cwd=ROOT, env=env, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode != 0
    assert "150 jobs" in proc.stdout and "not started" in proc.stdout
    assert not (tmp_path / "mlflow.db").exists()
