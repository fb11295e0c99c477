"""Figure 5 driver: the grid runs through the multirun machinery; the report has one row per cell."""

from __future__ import annotations

import csv

import pytest

from opi_runner.pipeline import fig5


def test_grid_table_and_outputs(tmp_path) -> None:
    runs = [
        {"env": e, "ta": ta, "tc": tc, "reward": r + s}
        for e, r in (("pucks_stack3", 9.0), ("pucks_stairs3", 4.0))
        for ta in (0, 50)
        for tc in (0.9, 0.99)
        for s in (0.0, 1.0)
    ]
    table = fig5.grid_table(runs)
    assert len(table) == 8 and table[("pucks_stack3", 0, 0.9)] == (9.5, 0.5, 2)
    fig5.write_outputs(table, tmp_path, "smoke")
    rows = list(csv.DictReader(open(tmp_path / "fig5.csv")))
    assert len(rows) == 8 and {r["seeds"] for r in rows} == {"2"}
    assert (tmp_path / "fig5.png").stat().st_size > 10_000


def test_small_scale_runs_the_two_panels_and_paper_scale_the_grid() -> None:
    small = fig5.GRIDS["small"]
    assert fig5.sweeps(small) == [(small["ta"], [0.9]), ([100], small["tc"])]
    paper = fig5.GRIDS["paper"]
    assert fig5.sweeps(paper) == [(paper["ta"], paper["tc"])]


def test_panels_at_fixed_thresholds(tmp_path) -> None:
    runs = [
        {"env": "pucks_stack2", "ta": ta, "tc": tc, "reward": 10.0 - ta / 100}
        for ta, tc in ((0, 0.9), (50, 0.9), (100, 0.9), (100, 0.5), (100, 0.99))
    ]
    fig5.write_outputs(fig5.grid_table(runs), tmp_path, "small", panels_at=(100, 0.9))
    assert len(list(csv.DictReader(open(tmp_path / "fig5.csv")))) == 5
    assert (tmp_path / "fig5.png").exists()


@pytest.mark.slow
def test_fig5_run_and_report_at_smoke(tmp_path) -> None:
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    overrides = [
        f"cache_dir={tmp_path / 'cache'}",
        f"tracking.artifact_root={tmp_path / 'mlruns'}",
        f"hydra.sweep.dir={tmp_path / 'multirun'}",
    ]
    args = ["--scale", "smoke", "--tracking-uri", uri, "--out", str(tmp_path / "results")]
    assert fig5.main(["run", *args, *overrides]) == 0
    grid = fig5.GRIDS["smoke"]
    rows = list(csv.DictReader(open(tmp_path / "results" / "fig5.csv")))
    assert len(rows) == len(grid["tasks"]) * len(grid["ta"]) * len(grid["tc"])
    assert all(0.0 <= float(r["mean_reward"]) <= 10.0 for r in rows)
    assert fig5.main(["report", *args]) == 0
