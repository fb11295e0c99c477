"""Table 1 report: shape, '-' for never, bold by Welch's t-test, the paper's numbers beside ours."""

from __future__ import annotations

import csv
import math
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import yaml
from fake_store import make_store

from opi_runner.reports import table1
from opi_runner.reports.store import finished_runs
from opi_runner.reports.table1 import Cell, beats, collect_cells, logrank_p, welch_p, write_tables

ROOT = Path(__file__).resolve().parents[2]


def test_beats_uses_welch_and_never_reached_baselines() -> None:
    fast, slow = Cell([1000, 1100, 900, 1050, 950]), Cell([5000, 5200, 4800, 5100, 4900])
    assert beats(fast, slow) and not beats(slow, fast)
    assert beats(fast, Cell([math.nan] * 5))  # the baseline never reached the target
    assert not beats(Cell([math.nan] * 5), slow)
    noisy = Cell([1000, 9000, 2000, 8000, 5000])
    assert not beats(noisy, Cell([5000, 5100, 4900, 5050, 4950]))  # P >= 0.1
    assert not beats(Cell([1000, 1100, 900, 1050, math.nan]), slow)  # options failed one trial
    assert beats(fast, Cell([5000, 5200, 4800, math.nan, math.nan]))  # a censored baseline
    assert not beats(fast, Cell([]))  # a baseline that did not run is not beaten


def test_the_log_rank_test_counts_the_trials_that_missed_the_target() -> None:
    """Welch's test over the trials that reached the target cannot see three baseline misses;
    the log-rank test counts each as slower than the steps it ran, so the budget matters."""
    options = Cell([8000, 10000, 12000, 9000, 15000], [8000, 10000, 12000, 9000, 15000])
    baseline = Cell([14000, 19000, math.nan, math.nan, math.nan], [14000, 19000, 20000, 20000, 20000])
    assert welch_p(options, baseline) > 0.1
    assert logrank_p(options, baseline) < 0.05
    # The same misses after only 9 000 steps say less: they might have reached it at 9 001.
    cut_short = Cell(baseline.steps, [14000, 19000, 9000, 9000, 9000])
    assert logrank_p(options, cut_short) > logrank_p(options, baseline)
    assert logrank_p(options, Cell(baseline.steps)) is None  # runs that do not say how long they ran
    never = Cell([math.nan] * 2, [20000, 20000])
    assert logrank_p(never, never) is None and welch_p(options, never) is None


def test_a_dagger_marks_options_sooner_than_both_baselines_by_the_log_rank_test(tmp_path) -> None:
    """Options that always reach the target against baselines that mostly miss it: not bold
    (Welch over the few baseline trials that reached it is not significant), but the log-rank
    test over all trials is, in options' favour; the reverse gets no dagger."""
    fast = [8000, 10000, 12000, 9000, 15000]
    slow = [14000, 19000, math.nan, math.nan, math.nan]
    ran = [14000, 19000, 20000, 20000, 20000]

    def runs(pair, options, others):
        return [
            {"pair": pair, "method": method, "steps_to_80pct": steps, "steps_run": budget}
            for method, values, budgets in (("options", *options), ("baseline", *others), ("share_weights", *others))
            for steps, budget in zip(values, budgets)
        ]

    cells = collect_cells(
        runs("stack2_to_stack3", (fast, fast), (slow, ran)) + runs("stack2_to_stairs3", (slow, ran), (fast, fast))
    )
    assert not beats(cells["stack2_to_stack3"]["options"], cells["stack2_to_stack3"]["baseline"])
    write_tables(cells, tmp_path, "smoke")
    md = (tmp_path / "table1.md").read_text()
    assert "| 2 stack -> 3 stack | 5 | 10800 +- 2775 † |" in md
    assert "| 2 stack -> stairs 3 | 5 | 16500 +- 3536 (2/5) |" in md  # slower: P < 0.1, no dagger
    assert r"10800 $\pm$ 2775$^\dagger$" in (tmp_path / "table1.tex").read_text()


def test_the_median_counts_the_misses_as_censored() -> None:
    assert Cell([3000, 1000, 2000, math.nan, math.nan], [3000, 1000, 2000, 20000, 20000]).median_text() == "3000"
    assert (
        Cell([1000, 2000, math.nan, math.nan, math.nan], [1000, 2000, 20000, 20000, 20000]).median_text() == "> 20000"
    )
    assert Cell([math.nan], [20000]).median_text() == "> 20000"
    assert Cell([1000, 2000]).median_text() == "n/a"  # no steps run: cannot censor


def test_report_shape_and_marks(tmp_path) -> None:
    rng = np.random.default_rng(0)
    runs = []
    for pair in table1.PAPER:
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
    # A cell with fewer trials than its row says how many it has, even when all of them reached it.
    assert Cell([1000.0, 1200.0]).text(row_trials=5) == "1100 +- 141 (2/2)"
    assert Cell([1000.0, 1200.0]).text(row_trials=2) == "1100 +- 141"


def _trial(method, steps, status="FINISHED", pair="stack2_to_stack3", seed=0):
    metrics = {"transfer/num_timesteps": 5000.0, "transfer/steps_to_80pct": steps}
    params = {"transfer.name": pair, "transfer.method": method, "seed": seed}
    return {"params": params, "metrics": metrics, "status": status}


def test_report_reads_finished_transfer_runs_from_mlflow(tmp_path) -> None:
    runs = [
        _trial("options", 1000, seed=0),
        _trial("options", 1200, seed=1),
        _trial("baseline", math.nan, seed=0),  # never reached the target
        _trial("baseline", 3000, seed=1),
        _trial("share_weights", 9999, status="FAILED"),  # not counted
        _trial("share_weights", 4000, pair="stairs3_to_stack3"),
        {"params": {"transfer.name": "stack2_to_stack3"}, "metrics": {}},  # the sweep's parent
    ]
    uri = make_store(tmp_path, "table1-small", runs)
    assert table1.main(["--scale", "small", "--tracking-uri", uri, "--out", str(tmp_path / "out")]) == 0
    rows = {r["pair"]: r for r in csv.DictReader(open(tmp_path / "out" / "table1.csv"))}
    first = rows["2 stack -> 3 stack"]
    assert (first["trials"], first["Options (ours)"], first["Baseline (ours)"], first["Share weights (ours)"]) == (
        "2",
        "1100 +- 141",
        "3000 +- 0 (1/2)",
        "not run",
    )
    # one trial in a row of two (the 3-stack baselines count in it too): it says so
    assert rows["stairs 3 -> 3 stack"]["Share weights (ours)"] == "4000 +- 0 (1/1)"


def test_report_writes_the_significance_of_each_pair_whose_options_ran(tmp_path) -> None:
    runs = [_trial("options", 1000 + 100 * seed, seed=seed) for seed in range(3)]
    runs += [_trial("baseline", math.nan, seed=seed) for seed in range(3)]  # 5000 steps each, missed
    runs += [_trial("baseline", 2000, pair="stack2_to_stairs3", seed=3)]  # a baseline only: no row of its own
    uri = make_store(tmp_path, "table1-small", runs)
    assert table1.main(["--scale", "small", "--tracking-uri", uri, "--out", str(tmp_path / "out")]) == 0
    rows = {r["pair"]: r for r in csv.DictReader(open(tmp_path / "out" / "table1_significance.csv"))}
    assert list(rows) == ["2 stack -> 3 stack"]
    first = rows["2 stack -> 3 stack"]
    # The baseline never reached the target in the 5 000 steps its trials ran.
    assert (first["median: options"], first["median: baseline"], first["median: share weights"]) == (
        "1100",
        "> 5000",
        "n/a",
    )
    assert first["Welch P vs baseline"] == "n/a"  # no baseline trial reached it: nothing for Welch
    assert float(first["log-rank P vs baseline"].replace("< ", "")) < 0.1  # the misses count
    assert first["Welch P vs share weights"] == first["log-rank P vs share weights"] == "n/a"
    assert "| 2 stack -> 3 stack | 1100 | > 5000 | n/a | n/a |" in (tmp_path / "out" / "table1.md").read_text()


def test_a_pair_where_no_trial_reached_the_target_says_so_instead_of_n_a(tmp_path) -> None:
    """Both arms ran and missed in every trial: the log-rank test has no event, which is a result
    ("none reached"), not a missing arm ("n/a", as for share weights that did not run)."""
    runs = [_trial(m, math.nan, pair="stack3_to_two_stacks", seed=s) for m in ("options", "baseline") for s in range(2)]
    uri = make_store(tmp_path, "table1-small", runs)
    assert table1.main(["--scale", "small", "--tracking-uri", uri, "--out", str(tmp_path / "out")]) == 0
    row = next(csv.DictReader(open(tmp_path / "out" / "table1_significance.csv")))
    assert row["pair"] == "3 stack -> 2 and 2 stacks"
    assert (row["median: options"], row["median: baseline"]) == ("> 5000", "> 5000")
    assert (row["Welch P vs baseline"], row["log-rank P vs baseline"]) == ("n/a", "none reached")
    assert row["log-rank P vs share weights"] == "n/a"  # share weights did not run


def test_a_trial_rerun_from_a_later_commit_counts_once_as_its_latest_run(tmp_path) -> None:
    """A sweep from a commit whose config differs reruns finished trials as new runs (stage
    cache hits); the report must not count a (pair, method, seed) twice."""
    runs = [
        _trial("options", 1000, seed=0),
        _trial("options", 3000, seed=1),
        _trial("options", 1400, seed=0),  # seed 0 again, later: this one counts
    ]
    uri = make_store(tmp_path, "table1-small", runs)
    assert table1.main(["--scale", "small", "--tracking-uri", uri, "--out", str(tmp_path / "out")]) == 0
    first = {r["pair"]: r for r in csv.DictReader(open(tmp_path / "out" / "table1.csv"))}["2 stack -> 3 stack"]
    assert (first["trials"], first["Options (ours)"]) == ("2", "2200 +- 1131")


def _yaml(path: Path) -> dict:
    return yaml.safe_load(path.read_text())


@pytest.mark.parametrize("scale,trials", [("smoke", 1), ("small", 5), ("paper", 10)])
def test_each_scales_template_runs_every_pair_method_and_trial(scale: str, trials: int) -> None:
    assert table1.TRIALS[scale] == trials  # what the report counts as left to run
    template = _yaml(ROOT / "multirun_templates" / "sweep" / f"table1_{scale}.yaml")
    params = template["hydra"]["sweeper"]["params"]
    assert params["+table1_pair"].split(",") == list(table1.PAPER)
    assert tuple(params["transfer.method"].split(",")) == table1.METHODS
    assert params["seed"] == f"range({trials})"
    assert f"override /scale: {scale}" in (ROOT / "multirun_templates" / "sweep" / f"table1_{scale}.yaml").read_text()


@pytest.mark.parametrize("pair", list(table1.PAPER))
def test_each_pair_runs_on_its_source_task(pair: str) -> None:
    overrides = _yaml(ROOT / "multirun_templates" / "table1_pair" / f"{pair}.yaml")["defaults"]
    transfer = _yaml(ROOT / "conf" / "transfer" / f"{pair}.yaml")
    assert overrides == [{"override /env": transfer["source"]}, {"override /transfer": pair}]
    assert (table1.SOURCES[pair], table1.TARGETS[pair]) == (transfer["source"], transfer["target"])


def test_the_trials_left_to_run_are_the_grids_without_a_finished_run_grouped_by_source(tmp_path) -> None:
    """Options and share weights per (source, seed), so that one lane's first trial builds the
    source the next ones read; a baseline once per target and seed, whichever pair ran it; a failed
    run leaves its trial to run. ``--todo`` prints them as run.py overrides and writes nothing."""
    runs = [
        _trial("options", 1000, pair="stack2_to_stack3", seed=0),
        _trial("share_weights", 2000, pair="stack2_to_stack3", seed=1, status="FAILED"),
        _trial("baseline", 4000, pair="component3_to_stack3", seed=0),  # stack 3's baseline, seed 0
        _trial("baseline", math.nan, pair="stack3_to_two_stacks", seed=1),  # a miss is finished
    ]
    uri = make_store(tmp_path, "table1-small", runs)
    out = tmp_path / "out"
    argv = ["--scale", "small", "--tracking-uri", uri, "--out", str(out), "--trials", "2"]
    todo = table1.trials_to_run(finished_runs(uri, "table1-small", ()), 2)
    # 10 pairs x 2 methods x 2 seeds + 4 targets x 2 seeds, less the 3 finished trials
    assert len(todo) == 40 + 8 - 3 and len(set(todo)) == len(todo)
    assert todo[:4] == [
        (0, "stack2_to_stack3", "share_weights"),
        (0, "stack2_to_stairs3", "options"),
        (0, "stack2_to_stairs3", "share_weights"),
        (0, "stack2_to_component3", "options"),
    ]
    assert (1, "stack2_to_stack3", "share_weights") in todo
    baselines = [t for t in todo if t[2] == "baseline"]
    assert baselines == [
        (1, "stack2_to_stack3", "baseline"),
        (0, "stack3_to_two_stacks", "baseline"),
        (0, "stack2_to_stairs3", "baseline"),
        (1, "stack2_to_stairs3", "baseline"),
        (0, "stack2_to_component3", "baseline"),
        (1, "stack2_to_component3", "baseline"),
    ]
    sources = [table1.SOURCES[pair] for _, pair, method in todo if method != "baseline"]
    assert sources == sorted(sources, key=list(dict.fromkeys(table1.SOURCES.values())).index)

    assert table1.main([*argv, "--todo"]) == 0
    assert not out.exists()  # a query: neither the tables nor the archive are written
    assert table1.main(argv) == 0
    md = (out / "table1.md").read_text()
    assert "Still to run for 2 trials per cell: 45 trials" in md
    assert "| pucks_stack2 | 0 | stack2_to_stack3 share_weights, stack2_to_stairs3 options," in md
    assert "| no source (baselines) | 1 | stack2_to_stack3 baseline, stack2_to_stairs3 baseline," in md


def test_the_todo_lines_are_overrides_that_compose_into_the_trial() -> None:
    from hydra import compose, initialize_config_dir

    (line,) = table1.todo_overrides([(3, "stairs3_to_two_stacks", "share_weights")])
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=[*line.split(), "+sweep=table1_small"])
    assert (cfg.seed, cfg.transfer.name, cfg.transfer.method, cfg.env.name) == (
        3,
        "stairs3_to_two_stacks",
        "share_weights",
        "pucks_stairs3",
    )


def test_a_targets_baseline_trials_count_in_every_pair_into_it_once_per_seed(tmp_path) -> None:
    """The paper repeats one baseline per target: a baseline run under one pair fills the
    baseline cell of every pair into its target; a seed run under two pairs counts once (its
    latest run); options and share-weights stay in their own pair's row."""
    into_stack3 = {"transfer.target": "pucks_stack3"}
    runs = [
        _trial("baseline", 4000, pair="component3_to_stack3", seed=0),
        _trial("baseline", 6000, pair="component3_to_stack3", seed=1),
        _trial("baseline", 5000, pair="stack2_to_stack3", seed=1),  # seed 1 again, later: it counts
        _trial("options", 1000, pair="component3_to_stack3", seed=0),
        _trial("baseline", 9000, pair="stack2_to_stairs3", seed=0),  # another target
    ]
    for run in runs[:4]:
        run["params"].update(into_stack3)
    uri = make_store(tmp_path, "table1-small", runs)
    assert table1.main(["--scale", "small", "--tracking-uri", uri, "--out", str(tmp_path / "out")]) == 0
    rows = {r["pair"]: r for r in csv.DictReader(open(tmp_path / "out" / "table1.csv"))}
    for title in ("2 stack -> 3 stack", "stairs 3 -> 3 stack", "component 3 -> 3 stack"):
        assert rows[title]["Baseline (ours)"] == "4500 +- 707"  # seeds 0 (4000) and 1 (5000)
    assert rows["component 3 -> 3 stack"]["Options (ours)"] == "1000 +- 0 (1/1)"  # of a row of two trials
    assert rows["2 stack -> 3 stack"]["Options (ours)"] == "not run"
    for title in ("2 stack -> stairs 3", "3 stack -> stairs 3", "component 3 -> stairs 3"):
        assert rows[title]["Baseline (ours)"] == "9000 +- 0"  # no transfer.target param: from the pair's name
    assert rows["2 stack -> component 3"]["Baseline (ours)"] == "not run"
    curves = {p.name for p in (tmp_path / "out" / "table1_curves").iterdir()}
    assert {"stack2_to_stack3.png", "stairs3_to_stack3.png", "stack3_to_stairs3.png"} <= curves


@pytest.mark.slow
@pytest.mark.timeout(1500)
def test_table1_smoke_multirun_then_report(runner, tmp_path) -> None:
    """`make reproduce-table1 SCALE=smoke` on two pairs of one source (the command line narrows
    the template's pairs): 2 pairs x 3 methods through the multirun machinery, one source per
    seed shared by all six, then the report from the MLflow store alone. Shapes, not values:
    smoke budgets learn nothing."""
    pairs = ["stack2_to_stack3", "stack2_to_stairs3"]
    runner("-m", "+sweep=table1_smoke", f"+table1_pair={','.join(pairs)}", "tracking.experiment=table1-smoke")
    out = tmp_path / "results"
    assert table1.main(["--scale", "smoke", "--tracking-uri", runner.uri, "--out", str(out)]) == 0
    rows = {r["pair"]: r for r in csv.DictReader(open(out / "table1.csv"))}
    shared = {p for p in table1.PAPER if table1.TARGETS[p] in {table1.TARGETS[q] for q in pairs}}
    for pair, (title, _) in table1.PAPER.items():
        ran = not any(v == "not run" for k, v in rows[title].items() if k.endswith("(ours)"))
        # The pairs into the same targets show the baseline trials too (table1.trial_pairs).
        assert ran == (pair in pairs) and rows[title]["trials"] == ("1" if pair in shared else "0")
    sources = {r["source"]: r for r in csv.DictReader(open(out / "table1_sources.csv"))}
    assert list(sources) == ["pucks_stack2"] and sources["pucks_stack2"]["seeds"] == "1"
    assert sources["pucks_stack2"]["greedy success rate"] != "n/a"  # the source collection logs it
    assert sorted(p.name for p in (out / "table1_curves").iterdir()) == sorted(f"{p}.png" for p in shared)
    kids = [k for k in runner.runs("table1-smoke") if "mlflow.parentRunId" in k.data.tags]
    assert all(k.info.status == "FINISHED" for k in kids)
    cells = sorted((k.data.params["transfer.name"], k.data.params["transfer.method"]) for k in kids)
    assert cells == sorted((pair, method) for pair in pairs for method in table1.METHODS)
    for kid in kids:
        assert "transfer/steps_to_80pct" in kid.data.metrics and kid.data.metrics["transfer/episodes"] > 0
        # The whole smoke budget, unless the trial stopped at the target (stop_at_target).
        assert kid.data.metrics["transfer/num_timesteps"] == 300 or kid.data.metrics["transfer/reached"] == 1
    assert len({k.data.tags["opi.cache.transfer"] for k in kids}) == len(kids)
    # Each method runs the source stages it reads (pipeline.stages.TRANSFER_READS): options the
    # partition (one source, shared), share-weights the collection, a baseline nothing.
    by_method = defaultdict(list)
    for kid in kids:
        by_method[kid.data.params["transfer.method"]].append(kid)
    assert len({k.data.tags["opi.cache.partition"] for k in by_method["options"]}) == 1
    assert all("opi.cache.collect" in k.data.tags for k in by_method["share_weights"])
    assert not any("opi.cache.partition" in k.data.tags for k in by_method["share_weights"])
    assert not any(
        t.startswith("opi.cache.") and t != "opi.cache.transfer" for k in by_method["baseline"] for t in k.data.tags
    )
    assert not any("collect/rewarded_transitions" in k.data.metrics for k in by_method["baseline"])
    options = [k for k in kids if k.data.params["transfer.method"] == "options"]
    assert all(k.data.metrics["transfer/option_episode_share"] > 0 for k in options)


def test_window_rate_is_a_step_function_of_env_steps_that_holds_its_last_value() -> None:
    ends, hits = np.array([10, 20, 30, 40]), np.array([0.0, 1.0, 1.0, 1.0])
    grid = np.array([0, 9, 10, 19, 20, 30, 39, 40, 1000])
    rate = table1.window_rate(ends, hits, 2, grid)
    assert np.isnan(rate[:2]).all()  # no episode has ended yet
    # the last 2 episodes ended by each step; held after the last episode (step 40)
    np.testing.assert_allclose(rate[2:], [0.0, 0.0, 0.5, 1.0, 1.0, 1.0, 1.0])
    # A window longer than the episodes so far: the rate of all of them.
    np.testing.assert_allclose(table1.window_rate(ends, hits, 50, np.array([10, 20, 30, 40])), [0, 1 / 2, 2 / 3, 3 / 4])


def _transfer_run(pair, method, seed, hits, steps, stopped=False, window=2, source="pucks_stack2", collect=None):
    """A finished transfer run whose episodes end every 10 steps with the given successes."""
    params = {
        "transfer.name": pair,
        "transfer.method": method,
        "seed": seed,
        "transfer.window": window,
        "transfer.rate": 0.8,
        "transfer.stop_at_target": stopped,
        "env.name": source,
    }
    metrics = {"transfer/num_timesteps": steps, "transfer/steps_to_80pct": 10 * len(hits) if stopped else math.nan}
    params.update((collect or {}).get("params", {}))
    metrics.update((collect or {}).get("metrics", {}))
    history = {"transfer/success": [(10 * (i + 1), h) for i, h in enumerate(hits)]} if hits else {}
    return {"params": params, "metrics": metrics, "history": history}


def test_mean_curve_holds_stopped_trials_to_the_grid_end(tmp_path) -> None:
    runs = [
        # stops at step 40 with the last 2 episodes won, then holds 1.0
        _transfer_run("stack2_to_stack3", "options", 0, [0, 0, 1, 1], 40, stopped=True),
        # runs its whole budget (400 steps), winning every other episode
        _transfer_run("stack2_to_stack3", "options", 1, [0, 1] * 20, 400),
        _transfer_run("stack2_to_stack3", "baseline", 0, [0] * 40, 400),
        _transfer_run("stack2_to_stack3", "baseline", 1, [], 400),  # no episode ended: no history
        _transfer_run("stairs3_to_stack3", "options", 0, [1], 15),
    ]
    uri = make_store(tmp_path, "table1-smoke", runs)
    trials = table1.curve_trials(finished_runs(uri, "table1-smoke", table1.HISTORY))
    # The 3-stack baselines are every 3-stack pair's (table1.trial_pairs), options their pair's.
    baselines = [
        (pair, "baseline", seed, ends, False)
        for pair in table1.PAPER
        if pair.endswith("_to_stack3")
        for seed, ends in (("0", 40), ("1", 0))
    ]
    assert sorted((t.pair, t.method, t.seed, len(t.ends), t.stopped) for t in trials) == sorted(
        [
            *baselines,
            ("stack2_to_stack3", "options", "0", 4, True),
            ("stack2_to_stack3", "options", "1", 40, False),
            ("stairs3_to_stack3", "options", "0", 1, False),
        ]
    )
    curves = table1.pair_curves(trials)
    assert list(curves) == ["stack2_to_stack3", "stairs3_to_stack3", "component3_to_stack3"]  # the paper's order
    pc = curves["stack2_to_stack3"]
    assert (pc.window, pc.rate) == (2, 0.8)
    # One grid for the pair: 0 to the longest trial's end, GRID_POINTS steps.
    assert pc.grid[0] == 0 and pc.grid[-1] == 400 and len(pc.grid) == table1.GRID_POINTS
    options = pc.curves["options"]
    assert (options.trials, options.stopped) == (2, 1)
    at = {int(s): i for i, s in enumerate(pc.grid)}
    # Step 40: trial 0 has 1.0 (its last value, then held), trial 1 0.5 (episodes 3 and 4).
    for step in (40, 200, 400):
        assert options.mean[at[step]] == pytest.approx(0.75) and options.std[at[step]] == pytest.approx(0.25)
    assert options.mean[at[20]] == pytest.approx(0.25)  # (0 + 0.5) / 2
    assert np.isnan(options.mean[at[0]])  # no episode has ended in either trial
    baseline = pc.curves["baseline"]
    assert (
        baseline.trials == 2 and baseline.mean[at[400]] == 0.0 and baseline.std[at[400]] == 0.0
    )  # one trial has no value
    assert list(pc.curves) == ["options", "baseline"]  # share_weights did not run
    assert curves["stairs3_to_stack3"].grid[-1] == 400  # its baseline trials ran 400 steps

    from matplotlib.figure import Figure

    axis = Figure().subplots()
    table1._draw_pair(axis, "stack2_to_stack3", pc)
    lines = {line.get_label().split(" (")[0]: line for line in axis.lines}
    np.testing.assert_array_equal(lines["Options"].get_xdata(), pc.grid)
    np.testing.assert_array_equal(lines["Options"].get_ydata(), options.mean)
    assert lines["Options"].get_label() == "Options (n=2, 1 stopped)"
    assert list(lines["80% target"].get_ydata()) == [0.8, 0.8] and lines["80% target"].get_linestyle() == "--"


def test_curves_refuse_a_pair_with_mixed_windows(tmp_path) -> None:
    uri = make_store(
        tmp_path,
        "table1-smoke",
        [
            _transfer_run("stack2_to_stack3", "options", 0, [1], 10),
            _transfer_run("stack2_to_stack3", "baseline", 0, [1], 10, window=50),
        ],
    )
    trials = table1.curve_trials(finished_runs(uri, "table1-smoke", table1.HISTORY))
    with pytest.raises(SystemExit, match="stack2_to_stack3 differ in transfer.window"):
        table1.pair_curves(trials)


def test_report_writes_source_rates_and_learning_curves(tmp_path) -> None:
    def collected(greedy, rewarded, steps=500, blocks=None, converged=None, ari=None, reward=None):
        metrics = {"collect/rewarded_transitions": rewarded}
        if greedy is not None:
            metrics["collect/greedy_success_rate"] = greedy
        if blocks is not None:  # the source's partition and plan metrics
            metrics.update(
                {
                    "partition/num_blocks": blocks,
                    "partition/converged": converged,
                    "partition/ari": ari,
                    "plan/mean_episode_reward": reward,
                }
            )
        return {"params": {"collect.steps": steps}, "metrics": metrics}

    runs = [
        # pucks_stack2 seed 0: two pairs and two methods share one collection: it counts once
        _transfer_run(
            "stack2_to_stack3", "options", 0, [1, 1], 20, True, collect=collected(0.8, 30, 500, 4, 1, 1.0, 9)
        ),
        _transfer_run("stack2_to_stack3", "baseline", 0, [0, 1], 20, collect=collected(0.8, 30, 500, 4, 1, 1.0, 9)),
        _transfer_run("stack2_to_stairs3", "options", 0, [0, 1], 20, collect=collected(0.8, 30, 500, 4, 1, 1.0, 9)),
        _transfer_run(
            "stack2_to_stack3", "options", 1, [1, 1], 20, True, collect=collected(0.4, 10, 500, 10, 0, 0.5, 3)
        ),
        _transfer_run("stack2_to_stack3", "options", 2, [1, 1], 20, True, collect=collected(None, 20)),
        # an older run: no greedy rate, no collection params or metrics
        _transfer_run("stack3_to_stairs3", "share_weights", 0, [0], 10, source="pucks_stack3"),
        # a baseline reads nothing of its source: it counts for no source
        _transfer_run("stairs3_to_stack3", "baseline", 3, [0], 10, source="pucks_stairs3"),
    ]
    uri = make_store(tmp_path, "table1-smoke", runs)
    out = tmp_path / "out"
    assert table1.main(["--scale", "smoke", "--tracking-uri", uri, "--out", str(out)]) == 0
    sources = list(csv.reader(open(out / "table1_sources.csv")))
    assert sources == [
        table1.SOURCE_HEADER,
        # seed 0 converged at 4 blocks, seed 1 hit the cap, seed 2 logged no partition
        [
            "pucks_stack2",
            "3",
            "0.60 +- 0.28 (2/3)",
            "500",
            "20",
            "7.0 +- 4.2 (2/3)",
            "1/2",
            "0.75 +- 0.35 (2/3)",
            "6.0 +- 4.2 (2/3)",
        ],
        ["pucks_stack3", "1", "n/a", "n/a", "n/a", "n/a", "n/a", "n/a", "n/a"],
    ]
    md = (out / "table1.md").read_text()
    assert "| pucks_stack2 | 3 | 0.60 +- 0.28 (2/3) | 500 | 20 | 7.0 +- 4.2 (2/3) | 1/2 |" in md
    # Not bold: share_weights did not run, so nothing says options beat it.
    assert "| 2 stack -> 3 stack | 3 | 20 +- 0 | - (0/2) | not run |" in md  # baselines: seeds 0 and 3
    pictures = sorted(p.relative_to(out).as_posix() for p in out.rglob("*.png"))
    # A baseline's curve is every pair's into its target (table1.trial_pairs).
    assert pictures == [
        "table1_curves.png",
        "table1_curves/component3_to_stack3.png",
        "table1_curves/stack2_to_stack3.png",
        "table1_curves/stack2_to_stairs3.png",
        "table1_curves/stack3_to_stairs3.png",
        "table1_curves/stairs3_to_stack3.png",
    ]


def test_the_caption_names_the_runs_own_window_and_rate(tmp_path) -> None:
    from opi_runner.reports.table1 import PairCurves, metric_text

    grid = np.arange(3.0)
    assert metric_text({}) == ">= 80% of a 50-episode window"  # the paper's, when no run says
    curves = {"stack2_to_stack3": PairCurves(grid, 5, 0.2, {})}
    assert metric_text(curves) == ">= 20% of a 5-episode window"
    write_tables(collect_cells([]), tmp_path, "smoke", metric=metric_text(curves))
    assert "reached in >= 20% of a 5-episode window;" in (tmp_path / "table1.md").read_text()


def _table1_job(pair: str, method: str, *extra: str):
    """The composed config of one Table 1 job at scale=small (the sweep's template and pair)."""
    from hydra import compose, initialize_config_dir

    from opi_runner.pipeline.checks import load_config

    overrides = [f"+table1_pair={pair}", "+sweep=table1_small", f"transfer.method={method}", *extra]
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return load_config(compose(config_name="config", overrides=overrides))


def _transfer_key(pair: str, method: str, *extra: str) -> str:
    from opi_runner.pipeline.stages import transfer_key

    cfg = _table1_job(pair, method, *extra)
    # The source's stage keys stand in for its cache entries: every source has its own.
    return transfer_key(cfg, f"collect-{cfg.env.name}", f"partition-{cfg.env.name}")


def _stage_keys(method: str, *extra: str) -> tuple[str, str, str]:
    """(collect, partition, transfer) keys of a stack3_to_stairs3 job, computed as the pipeline does."""
    from opi_runner.pipeline.stages import collect_key, transfer_key
    from opi_runner.pipeline.stages.partition import partition_key

    cfg = _table1_job("stack3_to_stairs3", method, *extra)
    collected = collect_key(cfg)
    partitioned = partition_key(cfg, collected)
    return collected, partitioned, transfer_key(cfg, collected, partitioned)


def test_the_pairs_of_one_target_share_its_baseline_trials() -> None:
    """A baseline never reads the source: the three pairs into 3 stack share one cache entry
    per seed (the paper's table repeats one baseline per target), the other methods do not."""
    into_stack3 = ["stack2_to_stack3", "stairs3_to_stack3", "component3_to_stack3"]
    assert len({_transfer_key(pair, "baseline") for pair in into_stack3}) == 1
    assert _transfer_key("stack2_to_stack3", "baseline") != _transfer_key("stack2_to_stairs3", "baseline")
    assert _transfer_key("stack2_to_stack3", "baseline") != _transfer_key("stack2_to_stack3", "baseline", "seed=1")
    for method in ("options", "share_weights"):
        assert len({_transfer_key(pair, method) for pair in into_stack3}) == 3


def test_cache_keys_are_pinned_and_precision_gets_its_own() -> None:
    """The keys of a float32 source and trial, pinned where they last changed on purpose (pucks
    datasets keep their layouts; T_a counts certain keys; options plan per state and block;
    collection-only DQN settings left out of the trials' keys): an edit that moves them by
    accident fails here. ``collect.dqn.precision=bfloat16`` gets keys of its own."""
    assert _stage_keys("options") == (
        "collect-82883cc215d96167",
        "partition-92c17654f8526875",
        "transfer-2c30645345adf378",
    )
    assert _transfer_key("stack2_to_stack3", "baseline") == "transfer-c699c9ff7840d400"
    mixed = _stage_keys("options", "collect.dqn.precision=bfloat16")
    assert all(new != old for new, old in zip(mixed, _stage_keys("options")))
    assert (
        _transfer_key("stack2_to_stack3", "baseline", "collect.dqn.precision=bfloat16") != "transfer-c699c9ff7840d400"
    )


def test_collection_only_dqn_settings_do_not_reach_the_trials() -> None:
    """A target's DQN explores uniformly and is never evaluated greedily: how a source was
    collected changes its dataset (and so its options' and share-weights' trials through the
    collect key), never a baseline."""
    other = ("collect.dqn.explore_succeed_prob=1.0", "collect.dqn.eval_episodes=7")
    assert _transfer_key("stack2_to_stack3", "baseline", *other) == _transfer_key("stack2_to_stack3", "baseline")
    collected, _, options = _stage_keys("options")
    collected_other, _, options_other = _stage_keys("options", *other)
    assert collected != collected_other and options != options_other


def test_the_drn_budget_of_an_env_reaches_only_the_partition_key() -> None:
    """``env.drn_steps`` is the DRN's budget, not the env's: a dataset, and a transfer trial from
    a given partition, keep their cache keys when it changes; the partition does not."""
    from opi_runner.pipeline.stages import transfer_key

    longer = ("env.drn_steps.small=2000", "transfer.target_env.drn_steps.small=2000")
    (collected, partitioned, _), (collected_longer, partitioned_longer, _) = (
        _stage_keys("options"),
        _stage_keys("options", *longer),
    )
    assert collected == collected_longer and partitioned != partitioned_longer
    fixed = "partition-fixed"
    cfg, cfg_longer = _table1_job("stack3_to_stairs3", "options"), _table1_job("stack3_to_stairs3", "options", *longer)
    assert transfer_key(cfg, collected, fixed) == transfer_key(cfg_longer, collected_longer, fixed)


def test_share_weights_trials_do_not_depend_on_the_sources_partition() -> None:
    """Share-weights starts from the source's DQN: other OPI thresholds (another partition)
    leave its cache key alone, and change the options trial's."""

    def key(method: str, *extra: str) -> str:
        return _stage_keys(method, *extra)[2]

    assert key("share_weights") == key("share_weights", "thresholds.ta=200", "thresholds.tc=0.5")
    assert key("options") != key("options", "thresholds.ta=200")
    assert key("share_weights") != key("share_weights", "seed=1")


@pytest.mark.parametrize(
    "method,extra,run,need",
    [
        ("options", (), {"collect", "partition", "plan", "transfer"}, {"collect", "partition", "plan"}),
        ("share_weights", (), {"collect", "transfer"}, {"collect"}),
        ("baseline", (), {"transfer"}, set()),
        # A source-only job (no transfer stage) runs what it lists, whatever the method.
        ("baseline", ("stages=[collect,partition]",), {"collect", "partition"}, {"collect", "partition"}),
        # Options read the partition, so the dataset too: both must then come from the cache.
        ("options", ("stages=[transfer]",), {"transfer"}, {"collect", "partition", "plan"}),
    ],
)
def test_a_transfer_job_runs_the_source_stages_its_method_reads(method, extra, run, need) -> None:
    from opi_runner.pipeline.stages import stage_plan

    assert stage_plan(_table1_job("stack2_to_stack3", method, *extra)) == (run, need)


def test_report_splits_options_trials_by_whether_their_source_partition_converged(tmp_path) -> None:
    """table1_quotients.csv: per source task, the options trials built from a converged
    partition and from a capped one (reached / trials), and Fisher's exact P of the two; runs
    without a partition (share-weights, baselines) count nowhere."""

    def partition(converged):
        return {"metrics": {"partition/converged": converged, "partition/num_blocks": 3 if converged else 10}}

    hit, miss = [1, 1], [0, 0]  # two episodes, 80% of a 2-episode window met or not
    runs = [
        _transfer_run("stack2_to_stack3", "options", 0, hit, 20, True, collect=partition(1.0)),
        _transfer_run("stack2_to_stairs3", "options", 0, hit, 20, True, collect=partition(1.0)),
        _transfer_run("stack2_to_stack3", "options", 1, hit, 20, True, collect=partition(1.0)),
        _transfer_run("stack2_to_stairs3", "options", 1, miss, 20, collect=partition(1.0)),
        _transfer_run("stack2_to_stack3", "options", 2, miss, 20, collect=partition(0.0)),
        _transfer_run("stack2_to_stairs3", "options", 2, miss, 20, collect=partition(0.0)),
        _transfer_run("stack2_to_stairs3", "share_weights", 2, hit, 20, True),
        _transfer_run("stairs3_to_stack3", "options", 0, hit, 20, True, source="pucks_stairs3", collect=partition(0.0)),
        _transfer_run("stairs3_to_stack3", "baseline", 1, hit, 20, True, source="pucks_stairs3"),
    ]
    uri = make_store(tmp_path, "table1-smoke", runs)
    out = tmp_path / "out"
    assert table1.main(["--scale", "smoke", "--tracking-uri", uri, "--out", str(out)]) == 0
    rows = list(csv.reader(open(out / "table1_quotients.csv")))
    # stack 2: converged 3 of 4 reached, capped 0 of 2; Fisher's P of [[3, 1], [0, 2]] is 0.4
    assert rows == [
        table1.QUOTIENT_HEADER,
        ["pucks_stack2", "6", "3/4", "0/2", "0.40"],
        ["pucks_stairs3", "1", "0/0", "1/1", "n/a"],
    ]
    assert "| pucks_stack2 | 6 | 3/4 | 0/2 | 0.40 |" in (out / "table1.md").read_text()
