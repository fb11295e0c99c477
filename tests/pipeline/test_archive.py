"""The committed run archive: a report outlives its MLflow store, and sessions' runs add up."""

from __future__ import annotations

import csv
import math
import shutil
from pathlib import Path

import pytest
from fake_store import make_store

from opi_runner.reports import fig5, table1
from opi_runner.reports.store import Run, read_archive, write_archive


def _trial(method: str, steps: float, seed: int, pair: str = "stack2_to_stack3", start_time: int = 1000) -> dict:
    return {
        "params": {"transfer.name": pair, "transfer.method": method, "seed": seed},
        "metrics": {"transfer/num_timesteps": 5000.0, "transfer/steps_to_80pct": steps},
        "history": {"transfer/success": [(100, 0.0), (250, 1.0)]},
        "tags": {"git.commit": "c0ffee", "opi.seed": str(seed), "mlflow.user": "someone"},
        "start_time": start_time,
    }


def _table(out: Path) -> dict[str, dict[str, str]]:
    return {r["pair"]: r for r in csv.DictReader(open(out / "table1.csv"))}


def _report(uri: str, out: Path, *extra: str) -> None:
    assert table1.main(["--scale", "small", "--tracking-uri", uri, "--out", str(out), *extra]) == 0


def test_the_report_rebuilds_from_its_archive_once_the_store_is_gone(tmp_path) -> None:
    uri = make_store(
        tmp_path, "table1-small", [_trial("options", 1000, 0), _trial("options", math.nan, 1, start_time=1001)]
    )
    out = tmp_path / "results"
    _report(uri, out)
    archive = out / "runs" / "table1-small.jsonl"
    kept = read_archive(archive)
    assert len(kept) == 2 and kept[0].history == {"transfer/success": [(100, 0.0), (250, 1.0)]}
    assert kept[0].tags == {"git.commit": "c0ffee", "opi.seed": "0"}  # the project's tags: which commit ran it
    before = (out / "table1.csv").read_text()
    Path(uri.removeprefix("sqlite:///")).unlink()  # a fresh checkout: no store, the committed archive
    (out / "table1.csv").unlink()
    _report(uri, out)
    assert (out / "table1.csv").read_text() == before
    assert _table(out)["2 stack -> 3 stack"]["Options (ours)"] == "1000 +- 0 (1/2)"  # the NaN trial survives


def test_a_later_sessions_runs_add_to_the_archive_and_its_reruns_replace_them(tmp_path) -> None:
    out = tmp_path / "results"
    first = tmp_path / "first"
    first.mkdir()
    _report(make_store(first, "table1-small", [_trial("options", 1000, 0), _trial("options", 3000, 1)]), out)
    second = tmp_path / "second"
    second.mkdir()
    later = [
        _trial("options", 2000, 1, start_time=5000),  # seed 1 rerun: the latest run counts
        _trial("baseline", 4000, 0, start_time=5001),
        _trial("share_weights", 6000, 0, pair="component3_to_stack3", start_time=5002),
    ]
    uri = make_store(second, "table1-small", later)
    _report(uri, out)
    rows = _table(out)
    assert rows["2 stack -> 3 stack"]["Options (ours)"] == "1500 +- 707"  # seeds 0 (1000) and 1 (2000)
    assert rows["2 stack -> 3 stack"]["Baseline (ours)"] == "4000 +- 0 (1/1)"  # one trial in a row of two
    assert rows["component 3 -> 3 stack"]["Share weights (ours)"] == "6000 +- 0"
    assert len(read_archive(out / "runs" / "table1-small.jsonl")) == 5  # every run is kept
    # The same store reported twice: each of its runs once.
    _report(uri, out)
    assert len(read_archive(out / "runs" / "table1-small.jsonl")) == 5


def test_no_archive_reads_and_writes_only_the_store(tmp_path) -> None:
    out = tmp_path / "results"
    write_archive(out / "runs" / "table1-small.jsonl", [Run({"transfer.name": "x"}, {}, {}, 1, "old")])
    _report(make_store(tmp_path, "table1-small", [_trial("options", 1000, 0)]), out, "--no-archive")
    assert [r.run_id for r in read_archive(out / "runs" / "table1-small.jsonl")] == ["old"]
    assert _table(out)["2 stack -> 3 stack"]["trials"] == "1"


def test_an_archive_round_trips_runs_with_nan_metrics_and_histories(tmp_path) -> None:
    runs = [
        Run({"seed": "0"}, {"transfer/steps_to_80pct": math.nan, "a": 1.5}, {"s": [(1, 0.0), (2, 1.0)]}, 7, "r1"),
        Run({"seed": "1"}, {}, {}, 3, "r0"),
    ]
    write_archive(tmp_path / "a.jsonl", runs)
    back = read_archive(tmp_path / "a.jsonl")
    assert [r.run_id for r in back] == ["r0", "r1"]  # oldest first
    assert math.isnan(back[1].metrics["transfer/steps_to_80pct"])
    assert back[1].history == {"s": [(1, 0.0), (2, 1.0)]} and back[1].params == {"seed": "0"}


@pytest.mark.parametrize(
    "line,problem",
    [("not json", "JSONDecodeError"), ('{"run_id": "x"}', "KeyError"), ("[1, 2]", "TypeError")],
)
def test_a_corrupt_archive_names_its_file_and_line(tmp_path, line: str, problem: str) -> None:
    archive = tmp_path / "results" / "runs" / "fig5-small.jsonl"
    write_archive(archive, [Run({"env.name": "pucks_stack2"}, {}, {}, 1, "ok")])
    archive.write_text(archive.read_text() + line + "\n")
    with pytest.raises(SystemExit, match=rf"fig5-small.jsonl:2 is not a run record \({problem}"):
        fig5.main(["--scale", "small", "--tracking-uri", "sqlite:///nowhere.db", "--out", str(tmp_path / "results")])


def test_without_store_or_archive_the_report_says_to_run_the_sweep(tmp_path) -> None:
    with pytest.raises(SystemExit, match="no MLflow store"):
        _report(f"sqlite:///{tmp_path / 'missing.db'}", tmp_path / "results")


def test_the_runs_table_gives_each_commits_stretches_of_work(tmp_path) -> None:
    hour = 3_600_000

    def run(commit: str, start: float, end: float, seconds: float) -> dict:
        spec = _trial("options", 1000, int(start * 4), start_time=int(start * hour))  # a seed each
        spec.update(end_time=int(end * hour), tags={"git.commit": commit + "0" * 33, "opi.cpu": "X (avx512f)"})
        spec["metrics"]["job/seconds"] = seconds
        return spec

    runs = [
        run("aaaaaaa", 100.0, 100.5, 1800),
        run("aaaaaaa", 100.25, 101.0, 2700),  # overlaps: two jobs at a time
        run("bbbbbbb", 101.0, 101.5, 1800),
        run("bbbbbbb", 102.25, 102.5, 900),  # 45 minutes idle (between sessions): a new stretch
        run("aaaaaaa", 103.0, 103.5, 1800),  # 2 h after aaaaaaa's last end: a new stretch
    ]
    out = tmp_path / "results"
    _report(make_store(tmp_path, "table1-small", runs), out)
    spans = list(csv.reader(open(out / "table1_runs.csv")))
    assert spans == [
        table1.RUNS_HEADER,
        ["aaaaaaa", "X (avx512f)", "1970-01-05 04:00", "1970-01-05 05:00", "1.00", "2", "1.25"],
        ["bbbbbbb", "X (avx512f)", "1970-01-05 05:00", "1970-01-05 05:30", "0.50", "1", "0.50"],
        ["bbbbbbb", "X (avx512f)", "1970-01-05 06:15", "1970-01-05 06:30", "0.25", "1", "0.25"],
        ["aaaaaaa", "X (avx512f)", "1970-01-05 07:00", "1970-01-05 07:30", "0.50", "1", "0.50"],
        ["total", "", "", "", "2.25", "5", "2.50"],
    ]
    md = (out / "table1.md").read_text()
    assert "| aaaaaaa | X (avx512f) | 1970-01-05 04:00 | 1970-01-05 05:00 | 1.00 | 2 | 1.25 |" in md


def test_the_cpu_tag_names_the_model_and_the_flags_that_change_torchs_kernels() -> None:
    from opi_runner.pipeline.tracking import cpu_tag

    info = "processor\t: 0\nmodel name\t: Some CPU\nflags\t\t: fpu avx2 avx512f amx_tile\n\nprocessor\t: 1\n"
    assert cpu_tag(info, {}) == {"opi.cpu": "Some CPU (avx512f, amx_tile)"}
    bf16 = "model name : Zen\nflags : avx2 avx512_bf16 avx512f\n"
    assert cpu_tag(bf16, {}) == {"opi.cpu": "Zen (avx512f, avx512_bf16)"}
    assert cpu_tag("model name : Other\nflags : fpu avx2\n", {}) == {
        "opi.cpu": "Other (no avx512f/avx512_bf16/amx_tile)"
    }
    assert cpu_tag()["opi.cpu"] != "unknown"  # this machine's /proc/cpuinfo


def test_the_cpu_tag_names_the_kernel_caps_set_in_the_environment() -> None:
    """A run with torch's kernels capped says so: capped at AVX2, a CPU with AVX-512 computes
    what one without it does, so the tag must not read as an AVX-512 run."""
    from opi_runner.pipeline.tracking import cpu_tag

    info = "model name : Some CPU\nflags : fpu avx2 avx512f\n"
    capped = {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2", "PATH": "/bin"}
    assert cpu_tag(info, capped) == {
        "opi.cpu": "Some CPU (avx512f), kernels capped by ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2"
    }
    assert cpu_tag(info, {"ONEDNN_MAX_CPU_ISA": "AVX2"})["opi.cpu"].endswith("capped by ONEDNN_MAX_CPU_ISA=AVX2")
    assert cpu_tag(info, {"ATEN_CPU_CAPABILITY": ""}) == {"opi.cpu": "Some CPU (avx512f)"}


COMMITTED = {
    "table1-small": (
        "table1.md",
        "table1.csv",
        "table1_significance.csv",
        "table1_sources.csv",
        "table1_quotients.csv",
        "table1_runs.csv",
    ),
    "fig5-small": ("fig5.csv", "fig5.md"),
}


@pytest.mark.parametrize("experiment", sorted(COMMITTED))
def test_the_committed_tables_are_what_their_archive_gives(tmp_path, experiment: str) -> None:
    """Every number of the committed table comes from the committed runs: the report, on the
    archive alone (no store: a fresh clone), writes the committed files byte for byte."""
    results = Path(__file__).resolve().parents[2] / "results" / experiment
    out = tmp_path / experiment
    (out / "runs").mkdir(parents=True)
    shutil.copy(results / "runs" / f"{experiment}.jsonl", out / "runs")
    report, scale = experiment.rsplit("-", 1)
    main = {"table1": table1.main, "fig5": fig5.main}[report]
    assert main(["--scale", scale, "--tracking-uri", f"sqlite:///{tmp_path / 'no-store.db'}", "--out", str(out)]) == 0
    for name in COMMITTED[experiment]:
        assert (out / name).read_text() == (results / name).read_text(), name
