"""Figure 5 report: which cells each panel plots, the grid's values, and what it reads from MLflow."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
import yaml
from fake_store import make_store

from opi_runner.reports import fig5

ROOT = Path(__file__).resolve().parents[2]


def _cells(rewards: dict[tuple[int, float], float]) -> fig5.Cells:
    return {k: (v, 0.0, 1) for k, v in rewards.items()}


def test_two_panel_grid_plots_the_cross_not_the_best_cell() -> None:
    # fig5_small_ta + fig5_small_tc: T_a swept at T_c = 0.9, T_c swept at T_a = 100. The best
    # cell (0, 0.9) is not where the panels cross; the panels must stay at (100, 0.9).
    rewards = {(0, 0.9): 9.0, (50, 0.9): 5.0, (100, 0.9): 4.0, (200, 0.9): 3.0, (100, 0.5): 8.0, (100, 0.99): 2.0}
    panels = fig5.panel_cells(_cells(rewards))
    assert panels["ta"] == (0.9, [(0, 0.9), (50, 0.9), (100, 0.9), (200, 0.9)])
    assert panels["tc"] == (100, [(100, 0.5), (100, 0.9), (100, 0.99)])


def test_full_grid_plots_through_the_best_cell() -> None:
    rewards = {(ta, tc): float(ta == 50) * 5 + tc for ta in (0, 50, 100) for tc in (0.5, 0.9)}  # best (50, 0.9)
    panels = fig5.panel_cells(_cells(rewards))
    assert panels["ta"] == (0.9, [(0, 0.9), (50, 0.9), (100, 0.9)])
    assert panels["tc"] == (50, [(50, 0.5), (50, 0.9)])


def test_the_small_templates_are_two_panels_crossing_at_one_cell() -> None:
    grids = []
    for name in ("fig5_small_ta", "fig5_small_tc"):
        params = yaml.safe_load((ROOT / "multirun_templates" / "sweep" / f"{name}.yaml").read_text())["hydra"]
        params = params["sweeper"]["params"]
        grids.append(
            {
                (int(ta), float(tc))
                for ta in str(params["thresholds.ta"]).split(",")
                for tc in str(params["thresholds.tc"]).split(",")
            }
        )
    cells = _cells({k: 1.0 for k in grids[0] | grids[1]})
    panels = fig5.panel_cells(cells)
    assert set(panels["ta"][1]) == grids[0] and set(panels["tc"][1]) == grids[1]


def test_report_reads_finished_planning_runs_from_mlflow(tmp_path) -> None:
    def run(env, ta, tc, reward, status="FINISHED", seed=0):
        params = {"env.name": env, "thresholds.ta": ta, "thresholds.tc": tc, "seed": seed}
        return {"params": params, "metrics": {"plan/mean_episode_reward": reward}, "status": status}

    runs = [
        run("pucks_stack2", 0, 0.9, 4.0, seed=0),
        run("pucks_stack2", 0, 0.9, 2.0, seed=1),
        run("pucks_stack2", 0, 0.9, 6.0, seed=1),  # seed 1 rerun later (another commit's config): it counts
        run("pucks_stack2", 100, 0.9, 10.0),
        run("pucks_stack2", 100, 0.9, 0.0, status="FAILED"),  # not counted
        run("pucks_stack3", 100, 0.9, 7.5),
        {"params": {"env.name": "pucks_stack2"}, "metrics": {}},  # the sweep's parent run: no metric
    ]
    uri = make_store(tmp_path, "fig5-smoke", runs)
    assert fig5.main(["--scale", "smoke", "--tracking-uri", uri, "--out", str(tmp_path / "out")]) == 0
    rows = [tuple(r.values()) for r in csv.DictReader(open(tmp_path / "out" / "fig5.csv"))]
    assert rows == [
        ("pucks_stack2", "0", "0.9", "5.0000", "1.0000", "2"),
        ("pucks_stack2", "100", "0.9", "10.0000", "0.0000", "1"),
        ("pucks_stack3", "100", "0.9", "7.5000", "0.0000", "1"),
    ]
    assert (tmp_path / "out" / "fig5.png").stat().st_size > 10_000
    with pytest.raises(SystemExit, match="no MLflow experiment 'fig5-paper'"):
        fig5.main(["--scale", "paper", "--tracking-uri", uri, "--out", str(tmp_path / "out")])


@pytest.mark.slow
def test_fig5_smoke_multirun_then_report(runner, tmp_path) -> None:
    """`make reproduce-fig5 SCALE=smoke`: the template's multirun, then the report from MLflow."""
    runner("-m", "+sweep=fig5_smoke", "tracking.experiment=fig5-smoke")
    out = tmp_path / "results"
    assert fig5.main(["--scale", "smoke", "--tracking-uri", runner.uri, "--out", str(out)]) == 0
    rows = list(csv.DictReader(open(out / "fig5.csv")))
    assert [(r["env"], r["ta"], r["tc"], r["seeds"]) for r in rows] == [
        ("pucks_stack2", "0", "0.9", "1"),
        ("pucks_stack2", "100", "0.9", "1"),
    ]
    rewards = {
        int(k.data.params["thresholds.ta"]): k.data.metrics["plan/mean_episode_reward"]
        for k in runner.runs("fig5-smoke")
        if "plan/mean_episode_reward" in k.data.metrics
    }
    assert [float(r["mean_reward"]) for r in rows] == [round(rewards[0], 4), round(rewards[100], 4)]
