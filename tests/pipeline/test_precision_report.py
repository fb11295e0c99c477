"""The precision report: float32 against bfloat16 DQN collections, read from MLflow."""

from __future__ import annotations

import csv

import numpy as np
import pytest
from fake_store import make_store

from opi_runner.reports import precision
from opi_runner.reports.stats import welch_difference, welch_p
from opi_runner.reports.store import env_kwargs
from opi_runner.reports.store import finished_runs as store_runs


def _collection(env: str, dtype: str | None, seed: int, greedy: float, successes: list[bool], **extra) -> dict:
    params = {"env.name": env, "seed": seed, "collect.dqn.exploration_steps": 200}
    params.update({"collect.dqn.precision": dtype} if dtype else {})
    # One episode every 10 steps; reward 10 at the goal.
    history = {precision.EPISODES: [(10 * (i + 1), 10.0 * hit) for i, hit in enumerate(successes)]}
    metrics = {"collect/greedy_success_rate": greedy, "collect/rewarded_transitions": sum(successes), "job/seconds": 30}
    return {"params": params, "metrics": {**metrics, **extra}, "history": history}


def test_the_report_pairs_the_precisions_per_task(tmp_path) -> None:
    # Epsilon reaches its floor at step 200, after episode 20: of the 100 episodes after it, late
    # succeeds from episode 61 (80% of 50 in a row by episode 100, step 1000), early from 21 (step 700).
    late, early = [False] * 60 + [True] * 60, [False] * 20 + [True] * 100
    runs = [
        _collection("pucks_stack2", None, 0, 0.9, late),  # before the setting: float32
        _collection("pucks_stack2", "float32", 1, 1.0, late),
        _collection("pucks_stack2", "bfloat16", 0, 0.8, early),
        _collection("pucks_stack2", "bfloat16", 1, 0.6, early),
        _collection("pucks_stack2", "bfloat16", 1, 0.7, early),  # seed 1 again, later: it counts
        _collection("pucks_stack3", "bfloat16", 0, 0.2, [False] * 80),  # never reaches 80%
        {"params": {"env.name": "pucks_stack2"}, "metrics": {}},  # the sweep's parent run
    ]
    uri = make_store(tmp_path, "precision-smoke", runs)
    out = tmp_path / "out"
    assert precision.main(["--scale", "smoke", "--tracking-uri", uri, "--out", str(out)]) == 0
    rows = list(csv.DictReader(open(out / "precision.csv")))
    got = [
        (r["env"], r["precision"], r["seeds"], r["greedy_success"], r["floor_success"], r["steps_to_80"]) for r in rows
    ]
    assert got == [
        ("pucks_stack2", "float32", "2", "0.950 +- 0.071", "0.600 +- 0.000", "1000 +- 0 (2 of 2)"),
        ("pucks_stack2", "bfloat16", "2", "0.750 +- 0.071", "1.000 +- 0.000", "700 +- 0 (2 of 2)"),
        ("pucks_stack3", "bfloat16", "1", "0.200", "0.000", "- (0 of 1)"),
    ]
    assert rows[1]["p_floor"] == "0.00"
    assert rows[0]["p_greedy"] == "" and rows[2]["p_greedy"] == ""  # float32 itself; no float32 for stack 3
    assert float(rows[1]["p_greedy"]) == pytest.approx(0.1, abs=0.05)
    # bfloat16 minus float32, with Welch's interval: constant floor rates pin it; greedy rates do not.
    assert rows[1]["diff_floor"] == "+0.400 [+0.400, +0.400]"
    difference, low, high = welch_difference([0.9, 1.0], [0.8, 0.7])
    assert rows[1]["diff_greedy"] == f"{difference:+.3f} [{low:+.3f}, {high:+.3f}]"
    assert difference == pytest.approx(-0.2) and low < difference < high < 0.3
    assert rows[0]["diff_greedy"] == "" and rows[2]["diff_floor"] == ""
    assert rows[1]["p_rewarded"] == "0.00"  # 60 rewarded in every float32 run, 100 in every bfloat16 one
    assert "| pucks_stack3 | bfloat16 | 0 | 0.20 | 0 | 0.000 | - | 30 |" in (out / "precision.md").read_text()
    assert (out / "precision.png").stat().st_size > 10_000


def test_welch_needs_two_seeds_a_side() -> None:
    assert welch_p([1.0], [1.0, 2.0]) is None
    assert welch_p([1.0, 1.0], [1.0, 1.0]) == 1.0
    assert welch_p([1.0, 1.0], [2.0, 2.0]) == 0.0
    assert welch_p([0.0, 0.1, 0.05], [0.9, 1.0, 0.95]) < 0.01
    assert welch_difference([1.0], [1.0, 2.0]) is None
    assert welch_difference([1.0, 1.0], [3.0, 3.0]) == (2.0, 2.0, 2.0)


def test_the_difference_interval_is_welchs() -> None:
    from scipy.stats import t

    # Equal variances (5/3) and sizes: standard error sqrt(2 * 5/3 / 4), Welch's df = 6.
    difference, low, high = welch_difference([0.0, 1.0, 2.0, 3.0], [2.0, 3.0, 4.0, 5.0])
    half = t.ppf(0.975, 6) * np.sqrt(2 * (5 / 3) / 4)
    assert (difference, low, high) == pytest.approx((2.0, 2.0 - half, 2.0 + half))
    # Wider at 99%, and the P value is below 0.05 exactly when the 95% interval leaves out 0.
    _, low99, high99 = welch_difference([0.0, 1.0, 2.0, 3.0], [2.0, 3.0, 4.0, 5.0], confidence=0.99)
    assert low99 < low and high99 > high
    assert (welch_p([0.0, 1.0, 2.0, 3.0], [2.0, 3.0, 4.0, 5.0]) < 0.05) == (low > 0)


def test_the_curve_is_the_last_windows_success_rate() -> None:
    episodes = [(10 * (i + 1), i % 2 == 0) for i in range(100)]  # every other episode succeeds
    curve = precision.success_curve(episodes, np.array([0, 490, 500, 1000]))
    assert np.isnan(curve[:2]).all()  # fewer than 50 episodes ended
    np.testing.assert_allclose(curve[2:], [0.5, 0.5])


@pytest.mark.slow
def test_precision_smoke_multirun_then_report(runner, tmp_path, monkeypatch) -> None:
    """`make reproduce-precision SCALE=smoke`: both precisions' collections, then the report."""
    runner("-m", "+sweep=precision_smoke", "tracking.experiment=precision-smoke")
    out = tmp_path / "results"
    assert precision.main(["--scale", "smoke", "--tracking-uri", runner.uri, "--out", str(out)]) == 0
    rows = list(csv.DictReader(open(out / "precision.csv")))
    assert [(r["env"], r["precision"], r["seeds"]) for r in rows] == [
        ("pucks_stack2", "float32", "1"),
        ("pucks_stack2", "bfloat16", "1"),
    ]
    greedy = {
        k.data.params["collect.dqn.precision"]: k.data.metrics["collect/greedy_success_rate"]
        for k in runner.runs("precision-smoke")
        if "collect/greedy_success_rate" in k.data.metrics
    }
    assert [float(r["greedy_success"]) for r in rows] == [round(greedy["float32"], 3), round(greedy["bfloat16"], 3)]

    # scripts/reevaluate_dqn.py finds both saved DQNs in the run's cache and evaluates each in both precisions.
    script = _script("reevaluate_dqn")
    table = tmp_path / "reevaluated.md"
    args = ["--experiment", "precision-smoke", "--tracking-uri", runner.uri, "--caches", str(runner.tmp / "cache")]
    assert script.main([*args, "--episodes", "3", "--out", str(table)]) == 0
    text = table.read_text()
    assert "| pucks_stack2 | float32 | 1 | " in text and "| pucks_stack2 | bfloat16 | 1 | " in text
    run = next(r for r in store_runs(runner.uri, "precision-smoke") if "collect/greedy_success_rate" in r.metrics)
    model = script.find_model(run, tmp_path / "elsewhere", [runner.tmp / "cache"])
    assert model == runner.tmp / "cache" / run.tags["opi.cache.collect"] / "dqn.zip"
    env = env_kwargs(run)
    once = script.reevaluate(model, run.params["env.id"], env, 3, seed=0)
    assert set(once) == {"float32", "bfloat16"} and once == script.reevaluate(
        model, run.params["env.id"], env, 3, seed=0
    )
    # Without the cache folder, and with a checkout that has no cache of its own, there is nothing to evaluate.
    monkeypatch.setenv("OPI_PROJECT_ROOT", str(tmp_path / "elsewhere"))
    with pytest.raises(SystemExit, match="no DQN collection run of 'precision-smoke' with a saved model"):
        script.main([*args[:4], "--episodes", "3"])


def _script(name: str):
    """``scripts/<name>.py`` loaded by path (scripts are no package)."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(name, Path(__file__).resolve().parents[2] / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
