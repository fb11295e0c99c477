"""Table 1 report: shape, '-' for never, bold by Welch's t-test, the paper's numbers beside ours."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from opi_runner.pipeline import table1
from opi_runner.pipeline.table1 import Cell, beats, collect_cells, write_tables


def test_beats_uses_welch_and_never_reached_baselines() -> None:
    fast, slow = Cell([1000, 1100, 900, 1050, 950]), Cell([5000, 5200, 4800, 5100, 4900])
    assert beats(fast, slow) and not beats(slow, fast)
    assert beats(fast, Cell([math.nan] * 5))  # the baseline never reached the target
    assert not beats(Cell([math.nan] * 5), slow)
    noisy = Cell([1000, 9000, 2000, 8000, 5000])
    assert not beats(noisy, Cell([5000, 5100, 4900, 5050, 4950]))  # P >= 0.1
    assert not beats(Cell([1000, 1100, 900, 1050, math.nan]), slow)  # options failed one trial
    assert beats(fast, Cell([5000, 5200, 4800, math.nan, math.nan]))  # a censored baseline


def test_report_shape_and_marks(tmp_path) -> None:
    rng = np.random.default_rng(0)
    runs = []
    for pair in table1.PAIRS:
        for trial in range(5):
            runs.append({"pair": pair, "method": "options", "steps_to_80pct": 1000 + rng.normal(0, 50)})
            runs.append(
                {
                    "pair": pair,
                    "method": "baseline",
                    "steps_to_80pct": math.nan if pair == "stack3_to_two_stacks" else 5000 + rng.normal(0, 50),
                }
            )
            runs.append({"pair": pair, "method": "share_weights", "steps_to_80pct": 1000 + rng.normal(0, 50)})
    rows = write_tables(collect_cells(runs), tmp_path, "smoke")
    assert len(rows) == 10 and all(len(r) == 2 + 3 + 3 for r in rows)
    by_pair = {r[0]: r for r in rows}
    assert by_pair["3 stack -> 2 and 2 stacks"][3] == "- (0/5)"  # baseline never reached
    assert by_pair["3 stack -> 2 and 2 stacks"][6] == "-"  # and the paper's "-" too
    assert by_pair["2 stack -> 3 stack"][5] == "2558 +- 910"
    md = (tmp_path / "table1.md").read_text()
    assert md.count("**") == 0  # options never beat share_weights here: no bold
    assert len(list(csv.reader(open(tmp_path / "table1.csv")))) == 11
    assert (tmp_path / "table1.tex").read_text().count(r"\\") == 11


def test_report_bolds_a_significant_row(tmp_path) -> None:
    runs = [
        {"pair": "stack2_to_stack3", "method": m, "steps_to_80pct": v}
        for m, base in (("options", 1000), ("baseline", 5000), ("share_weights", 6000))
        for v in (base, base + 100, base - 100, base + 50)
    ]
    write_tables(collect_cells(runs), tmp_path, "smoke")
    md = (tmp_path / "table1.md").read_text()
    assert "| 2 stack -> 3 stack | 4 | **1012 +- 85** |" in md  # mean 1012.5, sample std 85.4
    assert "| 3 stack -> stairs 3 | 0 | not run | not run | not run |" in md  # pairs without runs stay


def test_cell_text_counts_the_trials_that_reached_the_target() -> None:
    assert Cell([1000.0, 1200.0]).text() == "1100 +- 141"
    assert Cell([1000.0, math.nan, 1200.0]).text() == "1100 +- 141 (2/3)"
    assert Cell([math.nan, math.nan]).text() == "- (0/2)"
    assert Cell([]).text() == "not run"


@pytest.mark.slow
@pytest.mark.timeout(1500)  # the suite's longest test: 4 sources and 30 transfer jobs (~4 min alone)
def test_table1_run_and_report_every_pair_at_smoke(tmp_path) -> None:
    """`table1 run` of all 10 pairs x 3 methods through the multirun machinery, then `report`
    from the MLflow store alone. Shapes, not values: smoke budgets learn nothing."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    overrides = [
        f"cache_dir={tmp_path / 'cache'}",
        f"tracking.artifact_root={tmp_path / 'mlruns'}",
        f"hydra.sweep.dir={tmp_path / 'multirun'}",
    ]
    args = ["--scale", "smoke", "--tracking-uri", uri, "--out", str(tmp_path / "results")]
    assert table1.main(["run", *args, *overrides]) == 0
    rows = list(csv.DictReader(open(tmp_path / "results" / "table1.csv")))
    assert [r["pair"] for r in rows] == [title for _, _, title in table1.PAIRS.values()]
    assert all(r["trials"] == "1" for r in rows)
    assert not any("not run" in v for r in rows for v in r.values())
    import mlflow

    client = mlflow.MlflowClient(uri)
    exp = client.get_experiment_by_name("table1-smoke")
    kids = [r for r in client.search_runs([exp.experiment_id], max_results=1000) if "mlflow.parentRunId" in r.data.tags]
    assert all(k.info.status == "FINISHED" for k in kids)
    cells = sorted((k.data.params["transfer.name"], k.data.params["transfer.method"]) for k in kids)
    assert cells == sorted((pair, method) for pair in table1.PAIRS for method in table1.METHODS)
    for kid in kids:
        assert "transfer/steps_to_80pct" in kid.data.metrics and kid.data.metrics["transfer/episodes"] > 0
        # The whole smoke budget, unless the trial stopped at the target (stop_at_target).
        assert kid.data.metrics["transfer/num_timesteps"] == 300 or kid.data.metrics["transfer/reached"] == 1
    assert len({k.data.tags["opi.cache.transfer"] for k in kids}) == len(kids)
    # One source (collection, OPI) per source task and seed, shared by every pair and method using it.
    sources = {k.data.params["env.name"]: set() for k in kids}
    for kid in kids:
        sources[kid.data.params["env.name"]].add(kid.data.tags["opi.cache.partition"])
    assert sorted(sources) == sorted({source for source, _, _ in table1.PAIRS.values()})
    assert all(len(keys) == 1 for keys in sources.values())
    stack2 = [k for k in kids if k.data.params["transfer.name"] == "stack2_to_stack3"]
    options = next(k for k in stack2 if k.data.params["transfer.method"] == "options")
    assert options.data.metrics["transfer/option_episode_share"] > 0
    # The report step alone rebuilds the same tables from the store.
    before = (tmp_path / "results" / "table1.md").read_text()
    (tmp_path / "results" / "table1.md").unlink()
    assert table1.main(["report", *args]) == 0
    assert (tmp_path / "results" / "table1.md").read_text() == before
