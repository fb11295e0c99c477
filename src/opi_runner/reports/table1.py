"""Table 1: time steps to 80% success, options vs the two DQN baselines, on the 10 transfer pairs.

    make reproduce-table1 SCALE=small     # run.py -m +sweep=table1_small, then this report
    python -m opi_runner.reports.table1 --scale small

Reads the MLflow experiment ``table1-<scale>`` and the runs committed in its archive
(``<out>/runs/table1-<scale>.jsonl``, ``out`` by default ``results/table1-<scale>/``, :func:`~opi_runner.reports.store.report_runs`) and
writes ``table1.md``, ``table1.csv`` and ``table1.tex``: mean +- std of the trials that reached the target ("(k/n)" when only k of n did, or n is below the row's trials),
"-" where none did, bold where Welch's t-test (scipy) gives P < 0.1 against both baselines, a
dagger where the log-rank test over all trials does with options sooner, and the paper's numbers
beside ours. Beside the table: ``table1_significance.csv`` (also in
``table1.md``), options against each baseline by Welch's test and by a log-rank test that counts
the trials that missed the target (:func:`significance_rows`), ``table1_sources.csv`` (also in ``table1.md``),
the source tasks' DQNs and partitions (:func:`source_rows`), ``table1_quotients.csv`` (also in
``table1.md``), the options trials by whether their source's partition converged
(:func:`quotient_rows`), ``table1_runs.csv`` (also in ``table1.md``), the
commits and hours the trials ran (:func:`run_spans`), and the learning curves of every pair,
``table1_curves/<pair>.png`` and the overview ``table1_curves.png`` (:func:`pair_curves`).
"""

from __future__ import annotations

import csv
import math
import sys
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from opi_runner.reports import stats
from opi_runner.reports.markdown import md_section, md_table
from opi_runner.reports.store import Run, latest_per, parsed_archive, parsed_runs, report_parser, write_report
from opi_runner.transfer.config import TransferConfig

if TYPE_CHECKING:
    from scipy.stats import CensoredData

METHODS = ("options", "baseline", "share_weights")
METHOD_TITLES = {"options": "Options", "baseline": "Baseline", "share_weights": "Share weights"}
# The paper's rows in its order: pair config name -> (title, (mean, std) per method, None for
# "-", never reached; SPEC 6). Which pairs run is multirun_templates/sweep/table1_<scale>.yaml's.
PAPER: dict[str, tuple[str, tuple[tuple[float, float] | None, ...]]] = {
    "stack2_to_stack3": ("2 stack -> 3 stack", ((2558, 910), (5335, 1540), (10174, 5855))),
    "stack3_to_two_stacks": ("3 stack -> 2 and 2 stacks", ((2382, 432), None, (3512, 518))),
    "stack2_to_stairs3": ("2 stack -> stairs 3", ((2444, 487), (4061, 1382), (4958, 3514))),
    "stack3_to_stairs3": ("3 stack -> stairs 3", ((1952, 606), (4061, 1382), (5303, 3609))),
    "stack2_to_component3": ("2 stack -> component 3", ((2781, 605), (3394, 999), (6641, 5582))),
    "stairs3_to_stack3": ("stairs 3 -> 3 stack", ((3947, 873), (5335, 1540), (6563, 4299))),
    "stairs3_to_two_stacks": ("stairs 3 -> 2 and 2 stacks", ((5552, 3778), None, (5008, 1998))),
    "stairs3_to_component3": ("stairs 3 -> component 3", ((3996, 2693), (3394, 999), (4856, 3600))),
    "component3_to_stack3": ("component 3 -> 3 stack", ((3729, 742), (5335, 1540), (8540, 4908))),
    "component3_to_stairs3": ("component 3 -> stairs 3", ((3310, 627), (4061, 1382), (2918, 328))),
}
#: Each pair's source and target task (``conf/transfer/<pair>.yaml``'s ``source`` and ``target``).
SOURCES = {pair: "pucks_" + pair.split("_to_", 1)[0] for pair in PAPER}
TARGETS = {pair: "pucks_" + pair.split("_to_", 1)[1] for pair in PAPER}
#: Trials per cell at each scale: multirun_templates/sweep/table1_<scale>.yaml runs seeds range(n).
TRIALS = {"smoke": 1, "small": 5, "paper": 10}
P_THRESHOLD = 0.1
# The per-episode success series of every transfer run (1.0/0.0 at the env step the episode ended).
HISTORY = ("transfer/success",)
METHOD_COLOURS = {"options": "tab:blue", "baseline": "tab:orange", "share_weights": "tab:green"}
GRID_POINTS = 201


def mean_std(values: Sequence[float], digits: int = 0) -> str:
    """The text "mean +- std" of ``values`` (sample std, 0 for a single value)."""
    v = np.asarray(values, dtype=float)
    return f"{v.mean():.{digits}f} +- {v.std(ddof=1) if len(v) > 1 else 0.0:.{digits}f}"


@dataclass
class Cell:
    """The trials of one (pair, method): steps to 80% per trial, NaN for never.

    :ivar steps: env steps until the target was met, NaN where a trial never met it.
    :ivar steps_run: env steps each trial ran (its budget where it missed the target), the
        censoring time of a miss; empty where the runs do not say (no log-rank test then).
    """

    steps: list[float]
    steps_run: list[float] = field(default_factory=list)

    @property
    def reached(self) -> np.ndarray:
        values = np.asarray(self.steps, dtype=float)
        return values[np.isfinite(values)]

    def text(self, row_trials: int = 0) -> str:
        """The cell: mean +- std of the trials that reached the target, "-" when none did;
        "(k/n)" is added when only k of the n trials did, or when the cell has fewer trials than
        its row's ``row_trials`` (a row still being run), "not run" when there are no trials."""
        r, n = self.reached, len(self.steps)
        if not n:
            return "not run"
        text = mean_std(r) if len(r) else "-"
        return text if len(r) == n >= row_trials else f"{text} ({len(r)}/{n})"

    @property
    def runs_known(self) -> bool:
        """The cell has trials and says how many steps each ran (what censoring needs)."""
        return bool(self.steps) and len(self.steps_run) == len(self.steps)

    def censored(self) -> "CensoredData | None":
        """The trials as :class:`scipy.stats.CensoredData`: a miss is right-censored at the
        steps it ran. ``None`` unless :attr:`runs_known`."""
        from scipy.stats import CensoredData

        if not self.runs_known:
            return None
        steps, ran = np.asarray(self.steps, dtype=float), np.asarray(self.steps_run, dtype=float)
        missed = ~np.isfinite(steps)
        return CensoredData(uncensored=steps[~missed], right=ran[missed])

    def median_text(self) -> str:
        """Kaplan-Meier median of the steps to the target, the misses censored: "> N" when
        fewer than half the trials reached it within the N steps they ran ("n/a": no trials
        or no steps run)."""
        from scipy.stats import ecdf

        data = self.censored()
        if data is None:
            return "n/a"
        if not len(self.reached):
            return f"> {max(self.steps_run):.0f}"
        survival = ecdf(data).sf
        below = np.flatnonzero(survival.probabilities <= 0.5)
        return f"{survival.quantiles[below[0]]:.0f}" if len(below) else f"> {max(self.steps_run):.0f}"


def welch_p(a: Cell, b: Cell) -> float | None:
    """Two-sided Welch's t-test P over the trials that reached the target (the paper's test),
    ``None`` with fewer than two such trials in either cell (:func:`~opi_runner.reports.stats.welch_p`)."""
    return stats.welch_p(a.reached, b.reached)


def logrank_result(a: Cell, b: Cell) -> Any:
    """Log-rank test (:func:`scipy.stats.logrank`) of the steps to the target over all trials,
    each miss censored at the steps it ran: unlike Welch's over the trials that reached it, a
    miss counts (as slower than every step it ran). A positive statistic: ``a`` reached the
    target sooner than ``b``. ``None`` when either cell lacks trials or their steps run, or
    when no trial of either reached the target."""
    from scipy.stats import logrank

    x, y = a.censored(), b.censored()
    if x is None or y is None or not (len(a.reached) or len(b.reached)):
        return None
    return logrank(x, y)


def logrank_p(a: Cell, b: Cell) -> float | None:
    """Two-sided P of :func:`logrank_result`, ``None`` where it has no test."""
    result = logrank_result(a, b)
    return None if result is None else float(result.pvalue)


def faster_by_logrank(options: Cell, other: Cell) -> bool:
    """Options significantly sooner at the target than ``other`` by the log-rank test over all
    trials: P < 0.1 and a positive statistic (options reached it more often than expected)."""
    result = logrank_result(options, other)
    return result is not None and result.statistic > 0 and result.pvalue < P_THRESHOLD


def beats(options: Cell, baseline: Cell) -> bool:
    """Options significantly faster than a baseline: Welch's t-test P < 0.1 with a lower mean,
    or the baseline never reached the target while options did (the paper bolds those).

    Conservative where budgets censor trials: options must have reached the target in every
    trial, and a baseline's trials that never did are left out (which can only make it look
    faster); :func:`logrank_p` is the test that counts them."""
    a, b = options.reached, baseline.reached
    if not len(a) or len(a) < len(options.steps) or not baseline.steps:
        return False  # options missed a trial, or the baseline did not run: nothing to compare
    if not len(b):
        return True
    if a.mean() >= b.mean():
        return False
    p = welch_p(options, baseline)  # None with fewer than two reached trials in either
    return p is not None and p < P_THRESHOLD


def trial_key(run: Run) -> tuple[str | None, ...]:
    """What names one trial of the table: its method, seed and pair, or for a baseline its target
    task instead of its pair. The latest run of a trial counts (:func:`~opi_runner.reports.store.latest_per`)."""
    method = run.params.get("transfer.method")
    return (method, _target(run) if method == "baseline" else run.params.get("transfer.name"), run.params.get("seed"))


def _target(run: Run) -> str | None:
    return run.params.get("transfer.target") or TARGETS.get(run.params.get("transfer.name", ""))


def trial_pairs(run: Run) -> list[str]:
    """The rows a transfer run counts in: its pair's; a baseline's, every pair into its target.

    A baseline never reads its source (one cache entry per target and seed,
    ``test_the_pairs_of_one_target_share_its_baseline_trials``), and the paper's table repeats one
    baseline per target: a target's baseline trials, run under any of its pairs, are each of its
    pairs' baseline."""
    if run.params.get("transfer.method") == "baseline":
        target = _target(run)
        return [pair for pair, into in TARGETS.items() if into == target]
    name = run.params.get("transfer.name")
    return [name] if name in PAPER else []


def collect_cells(runs: Iterable[dict]) -> dict[str, dict[str, Cell]]:
    """Group finished runs by pair and method. Each run: {"pair", "method", "steps_to_80pct"} and
    optionally "steps_run" (the env steps it ran; a cell gets them only when all its runs say)."""
    cells: dict[str, dict[str, Cell]] = defaultdict(lambda: {m: Cell([]) for m in METHODS})
    for run in runs:
        if run["pair"] in PAPER and run["method"] in METHODS:
            cell = cells[run["pair"]][run["method"]]
            cell.steps.append(float(run["steps_to_80pct"]))
            if "steps_run" in run:
                cell.steps_run.append(float(run["steps_run"]))
    return cells


def trials_to_run(runs: Iterable[Run], trials: int) -> list[tuple[int, str, str]]:
    """The ``(seed, pair, method)`` trials of a table of ``trials`` seeds that have no finished run
    among ``runs``, in the order that shares sources: per source task and seed, the options and
    share-weights trials that read it (the first one run builds it: DQN collection and OPI), then
    per target the baselines, each named by the first pair into its target (they read no source,
    and one counts in every pair into its target: :func:`trial_pairs`)."""
    done = {trial_key(r) for r in runs if "transfer/num_timesteps" in r.metrics}
    todo = []
    for source in dict.fromkeys(SOURCES.values()):
        for seed in range(trials):
            todo += [
                (seed, pair, method)
                for pair in PAPER
                if SOURCES[pair] == source
                for method in ("options", "share_weights")
                if (method, pair, str(seed)) not in done
            ]
    for target in dict.fromkeys(TARGETS.values()):
        first_pair = next(pair for pair in PAPER if TARGETS[pair] == target)
        todo += [
            (seed, first_pair, "baseline") for seed in range(trials) if ("baseline", target, str(seed)) not in done
        ]
    return todo


def todo_overrides(todo: Sequence[tuple[int, str, str]]) -> list[str]:
    """One line of ``run.py`` overrides per trial of :func:`trials_to_run`."""
    return [f"seed={seed} +table1_pair={pair} transfer.method={method}" for seed, pair, method in todo]


def transfer_trials(runs: Iterable[Run]) -> list[dict]:
    """The finished transfer runs, as :func:`collect_cells` wants them (NaN: never reached), one
    per row they count in (:func:`trial_pairs`)."""
    return [
        {
            "pair": pair,
            "method": r.params.get("transfer.method"),
            "steps_to_80pct": r.metrics.get("transfer/steps_to_80pct", math.nan),
            "steps_run": r.metrics["transfer/num_timesteps"],
        }
        for r in runs
        if "transfer/num_timesteps" in r.metrics
        for pair in trial_pairs(r)
    ]


@dataclass(frozen=True)
class Trial:
    """One transfer run's episodes, for the learning curves.

    :ivar ends: ``(E,)`` env step at which each episode ended, ascending.
    :ivar successes: ``(E,)`` 1.0 where the episode ended at the goal, else 0.0.
    :ivar window: episodes per window of the success rate (``transfer.window``).
    :ivar rate: the success rate Table 1 waits for (``transfer.rate``).
    :ivar steps: env steps the trial ran (``transfer/num_timesteps``).
    :ivar stopped: it ended at the target (``transfer.stop_at_target``), before its budget.
    """

    pair: str
    method: str
    seed: str
    ends: np.ndarray
    successes: np.ndarray
    window: int
    rate: float
    steps: int
    stopped: bool


def curve_trials(runs: Iterable[Run]) -> list[Trial]:
    """The finished transfer runs of Table 1's pairs with their ``transfer/success`` history
    (a run without episodes has none: an empty trial), one per row it counts in
    (:func:`trial_pairs`). Window and rate are the runs' own
    params (the :class:`~opi_runner.transfer.config.TransferConfig` defaults for runs that
    predate them)."""
    trials = []
    for r in runs:
        method = r.params.get("transfer.method")
        if "transfer/num_timesteps" not in r.metrics or method not in METHODS:
            continue
        points = r.history.get("transfer/success", [])
        reached = math.isfinite(r.metrics.get("transfer/steps_to_80pct", math.nan))
        trials.extend(
            Trial(
                pair=pair,
                method=method,
                seed=r.params.get("seed", "?"),
                ends=np.array([s for s, _ in points], dtype=np.int64),
                successes=np.array([v for _, v in points], dtype=float),
                window=int(r.params.get("transfer.window", TransferConfig.window)),
                rate=float(r.params.get("transfer.rate", TransferConfig.rate)),
                steps=int(r.metrics["transfer/num_timesteps"]),
                stopped=reached and r.params.get("transfer.stop_at_target") == "True",
            )
            for pair in trial_pairs(r)
        )
    return trials


def window_rate(ends: np.ndarray, successes: np.ndarray, window: int, grid: np.ndarray) -> np.ndarray:
    """Success rate over the last ``window`` episodes that had ended by each env step of ``grid``.

    A step function of env steps: it changes where an episode ends. Before ``window`` episodes
    have ended it is the rate of the episodes so far (so it can pass 80% before Table 1's
    metric, which needs a full window, counts it); NaN before the first episode ended. After
    the trial's last episode it holds its last value: a trial that stopped at the target stays
    at the rate it stopped at, instead of leaving the mean to the trials still running.
    """
    done = np.searchsorted(ends, grid, side="right")  # episodes ended by each grid step
    total = np.concatenate([[0.0], np.cumsum(successes, dtype=float)])
    first = np.maximum(done - window, 0)
    count = done - first
    rate = np.full(len(grid), np.nan)
    rate[count > 0] = (total[done] - total[first])[count > 0] / count[count > 0]
    return rate


def step_grid(trials: Sequence[Trial], points: int = GRID_POINTS) -> np.ndarray:
    """One pair's common grid: ``points`` env steps from 0 to the longest trial's end."""
    end = max((max(t.steps, int(t.ends[-1]) if len(t.ends) else 0) for t in trials), default=0)
    return np.unique(np.linspace(0, end, points).round().astype(np.int64))


@dataclass(frozen=True)
class Curve:
    """One (pair, method): mean and std (ddof 0) over trials of :func:`window_rate` on the
    pair's grid, over the trials with a value there (NaN where none has)."""

    mean: np.ndarray
    std: np.ndarray
    trials: int
    stopped: int


@dataclass(frozen=True)
class PairCurves:
    """The curves of one pair, on its common grid, with its metric's window and rate."""

    grid: np.ndarray
    window: int
    rate: float
    curves: dict[str, Curve]


def mean_curve(trials: Sequence[Trial], grid: np.ndarray) -> Curve:
    """Mean and std over ``trials`` (at least one) of their window success rate on ``grid``."""
    rates = np.array([window_rate(t.ends, t.successes, t.window, grid) for t in trials])
    has = np.isfinite(rates)
    n = has.sum(axis=0)
    values = np.where(has, rates, 0.0)
    mean = np.divide(values.sum(axis=0), n, out=np.full(len(grid), np.nan), where=n > 0)
    spread = np.where(has, (rates - mean) ** 2, 0.0).sum(axis=0)
    std = np.sqrt(np.divide(spread, n, out=np.full(len(grid), np.nan), where=n > 0))
    return Curve(mean, std, len(trials), sum(t.stopped for t in trials))


def pair_curves(trials: Iterable[Trial]) -> dict[str, PairCurves]:
    """The learning curves of every pair that ran, one per method, on a grid shared by them.

    :raises SystemExit: a pair's trials use different windows or rates (mixed protocols).
    """
    by_pair: dict[str, list[Trial]] = defaultdict(list)
    for t in trials:
        by_pair[t.pair].append(t)
    result = {}
    for pair in (p for p in PAPER if p in by_pair):
        group = by_pair[pair]
        settings = {(t.window, t.rate) for t in group}
        if len(settings) != 1:
            raise SystemExit(
                f"error: the runs of {pair} differ in transfer.window/transfer.rate {sorted(settings)}; "
                "use one experiment per protocol"
            )
        grid = step_grid(group)
        methods = [m for m in METHODS if any(t.method == m for t in group)]
        curves = {m: mean_curve([t for t in group if t.method == m], grid) for m in methods}
        window, rate = settings.pop()
        result[pair] = PairCurves(grid, window, rate, curves)
    return result


def _draw_pair(axis, pair: str, curves: PairCurves | None, legend: dict | None = None) -> None:
    """One pair's panel: a mean curve with a +-1 std band per method (options on top), the
    target rate dashed; ``legend``: the legend's keywords (default: upper left, inside)."""
    axis.set_title(PAPER[pair][0], fontsize=9)
    axis.set(ylim=(-0.03, 1.03))
    axis.grid(alpha=0.3)
    if curves is None:
        axis.text(0.5, 0.5, "not run", ha="center", va="center", transform=axis.transAxes)
        return
    for order, (method, curve) in enumerate(curves.curves.items()):
        colour = METHOD_COLOURS[method]
        note = f", {curve.stopped} stopped" if curve.stopped else ""
        label = f"{METHOD_TITLES[method]} (n={curve.trials}{note})"
        axis.plot(curves.grid, curve.mean, color=colour, lw=1.5, label=label, zorder=3 - order)
        low, high = np.clip(curve.mean - curve.std, 0, 1), np.clip(curve.mean + curve.std, 0, 1)
        axis.fill_between(curves.grid, low, high, color=colour, alpha=0.2, lw=0)
    axis.axhline(curves.rate, color="k", ls="--", lw=1, label=f"{curves.rate:.0%} target")
    axis.set_xlim(0, max(int(curves.grid[-1]), 1))
    axis.legend(**(legend or {"fontsize": 7, "loc": "upper left"}))


def _curves_note(curves: dict[str, PairCurves]) -> str:
    windows = sorted({c.window for c in curves.values()})
    if not windows:
        return "no transfer runs"
    return (
        f"success rate over the last {'/'.join(map(str, windows))} episodes (all so far before that many ended); "
        "mean and +-1 std over trials; a trial that stopped at the target holds its last value to the end"
    )


def write_curves(curves: dict[str, PairCurves], out: Path, scale: str) -> list[Path]:
    """``table1_curves/<pair>.png`` for every pair that ran and the 2x5 overview
    ``table1_curves.png`` (every pair; "not run" panels for the rest); returns the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    note = _curves_note(curves)
    paths = []
    (out / "table1_curves").mkdir(parents=True, exist_ok=True)
    for pair, pc in curves.items():
        fig, axis = plt.subplots(figsize=(7, 4.5))
        _draw_pair(axis, pair, pc, {"fontsize": 8, "loc": "upper left", "bbox_to_anchor": (1.01, 1)})
        axis.set(xlabel="env steps on the target task", ylabel="success rate")
        fig.suptitle(f"Table 1 ({scale}): {note}", fontsize=7, wrap=True)
        fig.tight_layout()
        paths.append(out / "table1_curves" / f"{pair}.png")
        fig.savefig(paths[-1], dpi=120)
        plt.close(fig)
    fig, axes = plt.subplots(2, 5, figsize=(22, 8), sharey=True)
    for axis, pair in zip(axes.flat, PAPER):
        _draw_pair(axis, pair, curves.get(pair))
    for axis in axes[1]:
        axis.set_xlabel("env steps on the target task")
    for axis in axes[:, 0]:
        axis.set_ylabel("success rate")
    fig.suptitle(f"Table 1 learning curves ({scale}): {note}", fontsize=10)
    fig.tight_layout()
    paths.append(out / "table1_curves.png")
    fig.savefig(paths[-1], dpi=100)
    plt.close(fig)
    return paths


SOURCE_HEADER = [
    "source",
    "seeds",
    "greedy success rate",
    "collection steps",
    "rewarded transitions",
    "blocks",
    "converged",
    "ARI",
    "planning reward",
]

#: The source quotient's quality beside the source DQN's: (metric, decimals) of the columns
#: after "rewarded transitions", as logged by the partition and plan stages.
SOURCE_PARTITION_METRICS = (("partition/num_blocks", 1), ("partition/ari", 2), ("plan/mean_episode_reward", 1))


def _seeds_mean_std(seeds: Sequence[Run], metric: str, digits: int) -> str:
    """The text "mean +- std" of ``metric`` over the seeds' runs, "(k/n)" when only k of the n
    logged it, "n/a" when none did."""
    values = [r.metrics[metric] for r in seeds if metric in r.metrics]
    if not values:
        return "n/a"
    return mean_std(values, digits) + (f" ({len(values)}/{len(seeds)})" if len(values) < len(seeds) else "")


def source_rows(runs: Iterable[Run]) -> list[list[str]]:
    """One row per source task (``env.name``) of the finished transfer runs: its seeds, the
    source DQN's greedy success rate on its own task after collection
    (``collect/greedy_success_rate``), the mean of ``collect.steps`` and of
    ``collect/rewarded_transitions``, then the source's OPI partition: its blocks, on how many
    seeds OPI converged (the others stopped at the block cap), its ARI against the ground truth
    and the planning reward of its quotient MDP. Means are "mean +- std" over the seeds, "(k/n)"
    when only k of the n seeds logged the metric, "n/a" where none did. Every (source, seed)
    counts once (its pairs and methods share one cached collection and partition), with each
    value from the latest of its runs that logged it: a share-weights run logs the source's
    collection, not its partition. Baseline runs read nothing of the source (and log none of it)."""
    by_source: dict[str, dict[str, Run]] = defaultdict(dict)
    for r in sorted(runs, key=lambda r: r.start_time):
        if "transfer/num_timesteps" not in r.metrics or "env.name" not in r.params:
            continue
        if r.params.get("transfer.method") == "baseline":
            continue
        seeds, seed = by_source[r.params["env.name"]], r.params.get("seed", "?")
        earlier = seeds.get(seed)
        seeds[seed] = r if earlier is None else Run({**earlier.params, **r.params}, {**earlier.metrics, **r.metrics})
    rows = []
    for source in sorted(by_source):
        seeds = list(by_source[source].values())
        steps = [float(r.params["collect.steps"]) for r in seeds if "collect.steps" in r.params]
        rewarded = [
            r.metrics["collect/rewarded_transitions"] for r in seeds if "collect/rewarded_transitions" in r.metrics
        ]
        converged = [r.metrics["partition/converged"] for r in seeds if "partition/converged" in r.metrics]
        blocks, ari, reward = (_seeds_mean_std(seeds, m, d) for m, d in SOURCE_PARTITION_METRICS)
        rows.append(
            [
                source,
                str(len(seeds)),
                _seeds_mean_std(seeds, "collect/greedy_success_rate", 2),
                f"{np.mean(steps):.0f}" if steps else "n/a",
                f"{np.mean(rewarded):.0f}" if rewarded else "n/a",
                blocks,
                f"{int(sum(converged))}/{len(converged)}" if converged else "n/a",
                ari,
                reward,
            ]
        )
    return rows


QUOTIENT_HEADER = ["source", "options trials", "converged quotients", "capped quotients", "Fisher P"]


def quotient_rows(runs: Iterable[Run]) -> list[list[str]]:
    """Per source task, its finished options trials split by the OPI partition they were built
    from: converged (``partition/converged``) or stopped at the block cap. Each group as "reached
    / trials" (reached: 80% at the target), then the two-sided P of Fisher's exact test
    (:func:`scipy.stats.fisher_exact`) of reaching it against the partition's convergence, "n/a"
    where a group is empty. Within a source task every seed runs the same pairs, so once its rows
    are complete the two groups share one mix of targets; across source tasks they do not, and
    the table pools nothing. Runs that logged no partition (share-weights, baselines) are left out."""
    from scipy.stats import fisher_exact

    # per source: rows converged / capped, columns reached / missed
    counts: dict[str, np.ndarray] = defaultdict(lambda: np.zeros((2, 2), dtype=int))
    for r in runs:
        if r.params.get("transfer.method") != "options" or "transfer/num_timesteps" not in r.metrics:
            continue
        if "partition/converged" not in r.metrics:
            continue
        capped = 0 if r.metrics["partition/converged"] else 1
        missed = 0 if math.isfinite(r.metrics.get("transfer/steps_to_80pct", math.nan)) else 1
        counts[r.params.get("env.name", "?")][capped, missed] += 1
    rows = []
    for source in sorted(counts):
        table = counts[source]
        p = float(fisher_exact(table).pvalue) if table[0].sum() and table[1].sum() else None
        groups = [f"{table[g, 0]}/{table[g].sum()}" for g in (0, 1)]
        rows.append([source, str(table.sum()), *groups, _p_text(p)])
    return rows


RUNS_HEADER = ["commit", "cpu", "from (UTC)", "to (UTC)", "wall hours", "trials", "job hours"]


def run_spans(runs: Iterable[Run], gap_hours: float = 0.5) -> list[list[str]]:
    """Where the table's trials come from: one row per commit (``git.commit``) and stretch of
    work on it, with the CPUs that ran it (``opi.cpu``: a trial is reproducible on its kind): the
    commit, the first start and last end, the wall hours between them, the trials and the hours
    their jobs ran (``job/seconds``: a trial re-logged from the stage cache takes seconds). Oldest
    first, then (for several stretches) their total: the table's wall time.

    A stretch is runs each started within ``gap_hours`` of the end of the one before: one job
    follows another within seconds (a job waiting for a source another builds has started), so a
    longer gap is the machine idle between sessions, which is no wall time of the table.
    Stretches of different commits may overlap (two sweeps at once); the total adds them up."""
    import time

    def stamp(ms: int) -> str:
        return time.strftime("%Y-%m-%d %H:%M", time.gmtime(ms / 1000))

    trials = sorted((r for r in runs if "transfer/num_timesteps" in r.metrics), key=lambda r: r.start_time)
    stretches: list[list[Run]] = []
    last: dict[str, list[Run]] = {}
    for r in trials:
        commit = r.tags.get("git.commit", "unknown")[:7]
        current = last.get(commit)
        if current is None or r.start_time - max(x.end_time for x in current) > gap_hours * 3.6e6:
            current = last[commit] = []
            stretches.append(current)
        current.append(r)
    rows, wall, job_total = [], 0.0, 0.0
    for group in stretches:
        start, end = group[0].start_time, max(r.end_time for r in group)
        job = sum(r.metrics.get("job/seconds", 0.0) for r in group) / 3600
        commit = group[0].tags.get("git.commit", "unknown")[:7]
        cpu = " / ".join(sorted({r.tags.get("opi.cpu", "unknown") for r in group}))
        hours = f"{(end - start) / 3.6e6:.2f}"
        rows.append([commit, cpu, stamp(start), stamp(end), hours, str(len(group)), f"{job:.2f}"])
        wall, job_total = wall + (end - start) / 3.6e6, job_total + job
    if len(rows) > 1:
        rows.append(["total", "", "", "", f"{wall:.2f}", str(len(trials)), f"{job_total:.2f}"])
    return rows


#: The tests beside the table: medians over all trials (misses censored) and both tests' P.
SIGNIFICANCE_HEADER = [
    "pair",
    "median: options",
    "median: baseline",
    "median: share weights",
    "Welch P vs baseline",
    "log-rank P vs baseline",
    "Welch P vs share weights",
    "log-rank P vs share weights",
]


def _p_text(p: float | None) -> str:
    return "n/a" if p is None else ("< 0.01" if p < 0.005 else f"{p:.2f}")


def _logrank_text(a: Cell, b: Cell) -> str:
    """:func:`logrank_p` as the table shows it; "none reached" where both arms ran trials that
    say how long they ran but none reached the target, so the test has no event to count."""
    if a.runs_known and b.runs_known and not (len(a.reached) or len(b.reached)):
        return "none reached"
    return _p_text(logrank_p(a, b))


def significance_rows(cells: dict[str, dict[str, Cell]]) -> list[list[str]]:
    """Per pair whose options ran (the paper's order): each method's Kaplan-Meier median steps
    (:meth:`Cell.median_text`), then options against each baseline by Welch's t-test over the
    trials that reached the target (:func:`welch_p`, the bold rule's) and by the log-rank test
    over all trials (:func:`logrank_p`)."""
    rows = []
    for pair, (title, _) in PAPER.items():
        cell = cells.get(pair)
        if cell is None or not cell["options"].steps:
            continue
        tests = []
        for other in ("baseline", "share_weights"):
            tests += [_p_text(welch_p(cell["options"], cell[other])), _logrank_text(cell["options"], cell[other])]
        rows.append([title, *(cell[m].median_text() for m in METHODS), *tests])
    return rows


def _paper_text(value: tuple[float, float] | None) -> str:
    return "-" if value is None else f"{value[0]:.0f} +- {value[1]:.0f}"


def write_tables(
    cells: dict[str, dict[str, Cell]],
    out: Path,
    scale: str,
    sources: list[list[str]] | None = None,
    metric: str = ">= 80% of a 50-episode window",
    spans: list[list[str]] | None = None,
    todo: tuple[int, list[tuple[int, str, str]]] | None = None,
    quotients: list[list[str]] | None = None,
) -> list[list[str]]:
    """Write table1.md/.csv/.tex (rows in the paper's order) and return the csv rows; with
    ``sources`` (:func:`source_rows`) also table1_sources.csv and its table in table1.md, with
    ``quotients`` (:func:`quotient_rows`) table1_quotients.csv and its table in table1.md, with
    ``spans`` (:func:`run_spans`) table1_runs.csv and its table in table1.md, with ``todo``
    (the trials per cell and :func:`trials_to_run`'s list) what is left to run in table1.md.
    ``metric`` says in the caption what the steps count to (:func:`metric_text`)."""
    out.mkdir(parents=True, exist_ok=True)
    header = (
        ["pair", "trials"]
        + [f"{METHOD_TITLES[m]} (ours)" for m in METHODS]
        + [f"{METHOD_TITLES[m]} (paper)" for m in METHODS]
    )
    rows, md, tex = [], [], []
    for pair, (title, paper_cells) in PAPER.items():
        cell = cells.get(pair, {m: Cell([]) for m in METHODS})
        trials = max(len(cell[m].steps) for m in METHODS)
        bold = beats(cell["options"], cell["baseline"]) and beats(cell["options"], cell["share_weights"])
        dagger = faster_by_logrank(cell["options"], cell["baseline"]) and faster_by_logrank(
            cell["options"], cell["share_weights"]
        )
        ours = [cell[m].text(trials) for m in METHODS]
        paper = [_paper_text(v) for v in paper_cells]
        rows.append([title, str(trials), *ours, *paper])
        md_ours = [(f"**{ours[0]}**" if bold else ours[0]) + (" †" if dagger else ""), *ours[1:]]
        md.append(f"| {title} | {trials} | " + " | ".join(md_ours) + " | " + " | ".join(paper) + " |")
        tex_ours = [o.replace("+-", r"$\pm$") for o in ours]
        if bold:
            tex_ours[0] = r"\textbf{" + tex_ours[0] + "}"
        if dagger:
            tex_ours[0] += r"$^\dagger$"
        tex_title = title.replace("->", r"$\to$")
        tex_paper = [p.replace("+-", r"$\pm$") for p in paper]
        tex.append(f"{tex_title} & {trials} & " + " & ".join(tex_ours + tex_paper) + r" \\")
    with open(out / "table1.csv", "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(header)
        writer.writerows(rows)
    significance = significance_rows(cells)
    (out / "table1.md").write_text(
        f"Table 1 (scale={scale}): time steps until the goal was reached in {metric}; "
        "mean +- std over the trials that reached it, (k/n) when only k of the cell's n trials did "
        "or n is below the row's trials; '-' never; "
        "bold: Welch's t-test P < 0.1 against both baselines (the paper's rule); †: options sooner "
        "at the target than both baselines by the log-rank test over all trials, misses censored, P < 0.1.\n\n"
        + md_table(header, md)
        + _significance_md(significance)
        + ("" if sources is None else _sources_md(sources))
        + ("" if quotients is None else _quotients_md(quotients))
        + ("" if spans is None else _spans_md(spans))
        + ("" if todo is None else _todo_md(*todo))
    )
    for name, head, body in (
        ("table1_significance.csv", SIGNIFICANCE_HEADER, significance),
        ("table1_sources.csv", SOURCE_HEADER, sources),
        ("table1_quotients.csv", QUOTIENT_HEADER, quotients),
        ("table1_runs.csv", RUNS_HEADER, spans),
    ):
        if body is not None:
            with open(out / name, "w", newline="") as fh:
                writer = csv.writer(fh)
                writer.writerow(head)
                writer.writerows(body)
    (out / "table1.tex").write_text(
        "\\begin{tabular}{l|c|ccc|ccc}\n\\hline\n"
        "Task & trials & Options & Baseline & Share weights & Options (paper) & Baseline (paper) & Share weights (paper) \\\\\n"
        "\\hline\n" + "\n".join(tex) + "\n\\hline\n\\end{tabular}\n"
    )
    return rows


def _significance_md(rows: list[list[str]]) -> str:
    if not rows:
        return ""
    return md_section(
        "Options against each baseline, per pair whose options ran. Median: the Kaplan-Meier median of the "
        "steps to the target over all trials, a trial that missed it censored at the steps it ran "
        '("> N": fewer than half reached it). Welch P: the bold rule\'s t-test over the trials that '
        "reached the target (n/a with fewer than two in either arm). Log-rank P: all trials, the "
        "misses censored; it counts a miss as slower than every step it ran ('none reached' where no trial "
        "of either arm reached the target, so it has no event to count; n/a where an arm has not run). "
        "Both two-sided.",
        SIGNIFICANCE_HEADER,
        rows,
    )


def _sources_md(sources: list[list[str]]) -> str:
    return md_section(
        "Source tasks: the source DQN's greedy success rate on its own task after collection "
        "(mean +- std over seeds), collection steps and rewarded transitions in its dataset (means), "
        "then its OPI partition: blocks, seeds on which OPI converged (the others stopped at the "
        "block cap), ARI against the ground truth, and the planning reward of its quotient MDP.",
        SOURCE_HEADER,
        sources,
    )


def _quotients_md(quotients: list[list[str]]) -> str:
    return md_section(
        "Options trials by their source's OPI partition: per source task, the trials built from a "
        "partition that converged and from one that stopped at the block cap, each as reached the "
        "target / trials, and Fisher's exact P (two-sided) of the two rates.",
        QUOTIENT_HEADER,
        quotients,
    )


def _spans_md(spans: list[list[str]]) -> str:
    return md_section(
        "Runs behind the table: per commit and stretch of work, the first trial's start and the "
        "last one's end, the trials finished, and the hours their jobs ran (n jobs at a time: up to "
        "n times the wall hours).",
        RUNS_HEADER,
        spans,
    )


def _todo_md(trials: int, todo: Sequence[tuple[int, str, str]]) -> str:
    if not todo:
        return f"\nNothing left to run: every cell has its {trials} trials.\n"
    groups: dict[tuple[str, int], list[str]] = defaultdict(list)
    for seed, pair, method in todo:
        reads = "no source (baselines)" if method == "baseline" else SOURCES[pair]
        groups[reads, seed].append(f"{pair} {method}")
    return md_section(
        f"Still to run for {trials} trials per cell: {len(todo)} trials, per source task and seed "
        "(the first trial run builds the source: DQN collection and OPI; a baseline reads none, and one "
        f"counts in every pair into its target). `python -m opi_runner.reports.table1 --todo` prints "
        "them as run.py overrides, one trial per line.",
        ["reads", "seed", "trials"],
        [[reads, str(seed), ", ".join(names)] for (reads, seed), names in groups.items()],
    )


def metric_text(curves: dict[str, PairCurves]) -> str:
    """The caption's metric from the runs' own settings (the paper's when no run says)."""
    settings = sorted({(c.rate, c.window) for c in curves.values()}) or [(TransferConfig.rate, TransferConfig.window)]
    return " / ".join(f">= {rate:.0%} of a {window}-episode window" for rate, window in settings)


def main(argv: list[str] | None = None) -> int:
    parser = report_parser(__doc__)
    parser.add_argument(
        "--trials", type=int, default=None, help="trials per cell the table is to have (default: the scale's sweep's)"
    )
    parser.add_argument(
        "--todo",
        action="store_true",
        help="print the trials still to run as run.py overrides, one per line, and write nothing",
    )
    args = parser.parse_args(argv)
    trials = TRIALS[args.scale] if args.trials is None else args.trials
    if trials < 1:
        parser.error(f"--trials must be >= 1, got {trials}")
    experiment = args.experiment or f"table1-{args.scale}"
    archive = parsed_archive(args, experiment)
    # --todo is a query, not a report: no histories to draw, and the archive is left as it is.
    history = () if args.todo else HISTORY
    stored = parsed_runs(args, experiment, history)
    runs = latest_per(stored, trial_key)
    if args.todo:
        print("\n".join(todo_overrides(trials_to_run(runs, trials))))
        return 0
    curves = pair_curves(curve_trials(runs))
    cells = collect_cells(transfer_trials(runs))
    written: dict[str, list] = {}

    def write(out: Path) -> None:
        todo = (trials, trials_to_run(runs, trials))
        spans = run_spans(runs)
        written["rows"] = write_tables(
            cells, out, args.scale, source_rows(runs), metric_text(curves), spans, todo, quotient_rows(runs)
        )
        written["pictures"] = write_curves(curves, out, args.scale)

    write_report(args, experiment, stored, write)
    rows, pictures = written["rows"], written["pictures"]
    print((args.out / "table1.md").read_text())
    print(
        f"wrote {args.out}/table1.md, table1.csv, table1.tex ({len(rows)} rows), table1_significance.csv, "
        "table1_sources.csv, table1_quotients.csv, table1_runs.csv, "
        f"table1_curves.png and {len(pictures) - 1} pair figures in table1_curves/"
        + ("" if archive is None else f"; the runs behind them: {archive}")
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
