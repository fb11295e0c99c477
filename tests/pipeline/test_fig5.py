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


def _planning_run(env: str, ta: int, tc: float, seed: int, status: str = "FINISHED") -> dict:
    params = {"env.name": env, "thresholds.ta": ta, "thresholds.tc": tc, "seed": seed}
    return {"params": params, "metrics": {"plan/mean_episode_reward": 1.0}, "status": status}


def test_the_sweep_templates_jobs_are_their_params_expanded_as_hydra_does() -> None:
    templates = fig5.sweep_templates("small", ROOT)
    assert [t.stem for t in templates] == ["fig5_small_ta", "fig5_small_tc"]  # what make reproduce-fig5 runs
    ta, tc = (fig5.sweep_jobs(t) for t in templates)
    assert len(ta) == 3 * 4 * 3 and len(tc) == 3 * 3 * 3  # tasks x thresholds x range(3) seeds
    assert ("pucks_stairs3", 400, 0.9, 2) in ta and ("pucks_component3", 100, 0.99, 0) in tc
    assert len(set(ta) | set(tc)) == 54  # the cross (100, 0.9) is in both
    assert fig5.sweep_values("range(1, 7, 2)") == ["1", "3", "5"] and fig5.sweep_values(0.9) == ["0.9"]
    # A template that sweeps no env runs its defaults' env.
    (smoke,) = fig5.sweep_templates("smoke", ROOT)
    assert fig5.sweep_jobs(smoke) == [("pucks_stack2", 0, 0.9, 0), ("pucks_stack2", 100, 0.9, 0)]


def test_the_jobs_left_to_run_are_the_grid_without_a_finished_run_per_task_and_seed(tmp_path) -> None:
    runs = [
        _planning_run("pucks_stack3", 100, 0.9, 0),
        _planning_run("pucks_stack3", 0, 0.9, 1, status="FAILED"),  # failed: still to run
        _planning_run("pucks_stack2", 100, 0.9, 0),  # not in the small grid: no effect
    ]
    uri = make_store(tmp_path, "fig5-small", runs)
    out = tmp_path / "out"
    argv = ["--scale", "small", "--tracking-uri", uri, "--out", str(out)]
    assert fig5.main([*argv, "--todo"]) == 0
    assert not out.exists()  # a query: no outputs, no archive
    assert fig5.main(argv) == 0
    md = (out / "fig5.md").read_text()
    assert "| pucks_stack3 | 100 | 0.9 | 1.0 | 0.0 | 1 |" in md
    assert "Still to run: 53 of the 54 jobs of fig5_small_ta, fig5_small_tc" in md
    assert "| pucks_stack3 | 0 | (0, 0.9), (100, 0.5), (100, 0.99), (200, 0.9), (400, 0.9) |" in md
    assert "| pucks_stack3 | 1 | (0, 0.9), (100, 0.5), (100, 0.9)," in md
    # per task and seed, then thresholds (a job's dataset is its task and seed's)
    grid = [("pucks_stack3", 0, 0.9, 1), ("pucks_stack3", 400, 0.9, 0), ("pucks_component3", 0, 0.9, 0)]
    assert fig5.jobs_to_run([], grid) == [grid[2], grid[1], grid[0]]


def test_the_todo_printout_is_one_line_of_overrides_per_job(tmp_path, capsys) -> None:
    uri = make_store(tmp_path, "fig5-smoke", [_planning_run("pucks_stack2", 0, 0.9, 0)])
    assert fig5.main(["--scale", "smoke", "--tracking-uri", uri, "--out", str(tmp_path / "out"), "--todo"]) == 0
    assert capsys.readouterr().out == "env=pucks_stack2 seed=0 thresholds.ta=100 thresholds.tc=0.9\n"
    with pytest.raises(SystemExit):  # another experiment's grid is not the scale's templates
        fig5.main(["--scale", "smoke", "--tracking-uri", uri, "--experiment", "fig5-smoke", "--todo"])


def test_a_todo_line_composes_into_the_job_it_names() -> None:
    from hydra import compose, initialize_config_dir

    (line,) = fig5.todo_overrides([("pucks_stairs3", 100, 0.99, 2)])
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=["+sweep=fig5_small_tc", *line.split()])
    assert (cfg.env.name, cfg.thresholds.ta, cfg.thresholds.tc, cfg.seed, cfg.scale.name) == (
        "pucks_stairs3",
        100,
        0.99,
        2,
        "small",
    )
