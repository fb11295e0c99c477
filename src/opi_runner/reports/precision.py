"""Does a bfloat16 DQN learn what a float32 one does? ``collect.dqn.precision`` side by side.

The DQN collection jobs of ``multirun_templates/sweep/precision_<scale>.yaml`` (each task x both
precisions x seeds, ``make reproduce-precision``) train the same DQN from the same seed in
float32 and in mixed precision (:class:`~opi_runner.dqn.config.DQNConfig`). Per task and
precision: the greedy success rate after training (``collect/greedy_success_rate``), the
rewarded transitions of the dataset OPI gets, and, over the training episodes that ended once
epsilon was at its floor (after ``collect.dqn.exploration_steps``: before that, exploration
decides, and at ``scale=small`` its state-changing actions succeed by themselves), their success
rate and the step at which 50 of them in a row first reached 80% (Table 1's metric); the job's
wall time; Welch's t-test between the precisions where both have two seeds or more, and for the
two success rates the difference to float32 with its 95% confidence interval (how large a
difference the seeds still allow when the test finds none).

Writes ``precision.md``, ``precision.csv`` and ``precision.png`` (training success over a
50-episode window, mean and range over seeds, one curve per precision, a panel per task, the
end of the exploration schedule dashed) under ``--out``.

    python -m opi_runner.reports.precision --scale small
"""

from __future__ import annotations

import csv
import statistics
import sys
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from opi_runner.dqn.config import PRECISIONS
from opi_runner.reports.markdown import md_table
from opi_runner.reports.stats import difference_text, welch_p
from opi_runner.reports.store import Run, latest_per, parsed_runs, report_parser, write_report
from opi_runner.transfer.metrics import steps_to_success_rate

PRECISION = "collect.dqn.precision"
#: A run is one (task, precision, seed); the latest run of each counts.
POINT = ("env.name", PRECISION, "seed")
EPISODES = "collect/episode_reward"
WINDOW, RATE = 50, 0.8


@dataclass(frozen=True)
class Trial:
    """One collection job: what it learned and how long it took."""

    env: str
    precision: str
    seed: int
    greedy_success: float
    rewarded: float
    #: success rate of the training episodes that ended after the exploration schedule
    floor_success: float
    #: step at which 80% of 50 such episodes in a row first succeeded (None: never)
    steps_to_80: int | None
    seconds: float
    #: env steps of the exploration schedule (epsilon at its floor after them)
    annealed: int
    #: (end step, succeeded) of every training episode
    episodes: tuple[tuple[int, bool], ...]


def trials(runs: Iterable[Run]) -> list[Trial]:
    """The finished collection jobs among ``runs`` (the sweep's parent run and jobs of other
    stages have no greedy success rate), the latest per task, precision and seed."""
    found = []
    for run in latest_per([r for r in runs if "collect/greedy_success_rate" in r.metrics], POINT):
        # Pucks world rewards only the goal: an episode succeeded when it earned a reward.
        episodes = tuple((step, value > 0) for step, value in run.history.get(EPISODES, []))
        annealed = int(run.params.get("collect.dqn.exploration_steps", 0))
        at_floor = [(step, hit) for step, hit in episodes if step > annealed]
        found.append(
            Trial(
                env=run.params["env.name"],
                # Runs before the setting existed were float32.
                precision=run.params.get(PRECISION, "float32"),
                seed=int(run.params["seed"]),
                greedy_success=run.metrics["collect/greedy_success_rate"],
                rewarded=run.metrics.get("collect/rewarded_transitions", float("nan")),
                floor_success=float(np.mean([h for _, h in at_floor])) if at_floor else float("nan"),
                steps_to_80=steps_to_success_rate([s for s, _ in at_floor], [h for _, h in at_floor], WINDOW, RATE),
                seconds=run.metrics.get("job/seconds", float("nan")),
                annealed=annealed,
                episodes=episodes,
            )
        )
    return sorted(found, key=lambda t: (t.env, PRECISIONS.index(t.precision), t.seed))


def _mean_sd(values: Sequence[float], digits: int) -> str:
    if not values:
        return "-"
    if len(values) == 1:
        return f"{values[0]:.{digits}f}"
    return f"{statistics.fmean(values):.{digits}f} +- {statistics.stdev(values):.{digits}f}"


def _p_text(reference: Sequence[Trial], group: Sequence[Trial], field: str) -> str:
    """Welch's P of ``field`` between two precisions' seeds ("n/a": under two seeds a side)."""
    p = welch_p([getattr(t, field) for t in reference], [getattr(t, field) for t in group])
    return "n/a" if p is None else f"{p:.2f}"


def _difference_text(reference: Sequence[Trial], group: Sequence[Trial], field: str) -> str:
    """``field``'s mean in ``group`` minus float32's, with its 95% Welch interval."""
    return difference_text([getattr(t, field) for t in reference], [getattr(t, field) for t in group])


def rows(found: Sequence[Trial]) -> list[dict[str, str]]:
    """One row per task and precision: seeds, the means +- sd, Welch p against float32."""
    table = []
    for env in sorted({t.env for t in found}):
        by_precision = {p: [t for t in found if t.env == env and t.precision == p] for p in PRECISIONS}
        for precision, group in by_precision.items():
            if not group:
                continue
            reference = by_precision["float32"]
            reached = [t.steps_to_80 for t in group if t.steps_to_80 is not None]
            compare = precision != "float32" and reference
            table.append(
                {
                    "env": env,
                    "precision": precision,
                    "seeds": str(len(group)),
                    "greedy_success": _mean_sd([t.greedy_success for t in group], 3),
                    "p_greedy": _p_text(reference, group, "greedy_success") if compare else "",
                    "diff_greedy": _difference_text(reference, group, "greedy_success") if compare else "",
                    "rewarded_transitions": _mean_sd([t.rewarded for t in group], 0),
                    "p_rewarded": _p_text(reference, group, "rewarded") if compare else "",
                    "floor_success": _mean_sd([t.floor_success for t in group], 3),
                    "p_floor": _p_text(reference, group, "floor_success") if compare else "",
                    "diff_floor": _difference_text(reference, group, "floor_success") if compare else "",
                    "steps_to_80": f"{_mean_sd(reached, 0)} ({len(reached)} of {len(group)})",
                    "median_seconds": f"{statistics.median(t.seconds for t in group):.0f}",
                }
            )
    return table


HEADER = {
    "env": "task",
    "precision": "precision",
    "seeds": "seeds",
    "greedy_success": "greedy success",
    "p_greedy": "p (Welch)",
    "diff_greedy": "vs float32 [95% CI]",
    "rewarded_transitions": "rewarded transitions",
    "p_rewarded": "p (Welch)",
    "floor_success": "training success at the epsilon floor",
    "p_floor": "p (Welch)",
    "diff_floor": "vs float32 [95% CI]",
    "steps_to_80": "steps to 80% at the floor (reached)",
    "median_seconds": "median job s",
}


def success_curve(episodes: Sequence[tuple[int, bool]], grid: np.ndarray) -> np.ndarray:
    """Success rate of the last ``WINDOW`` training episodes ended by each step of ``grid``
    (NaN before the first full window)."""
    ends = np.array([s for s, _ in episodes], dtype=np.int64)
    hits = np.array([h for _, h in episodes], dtype=np.float64)
    rates = np.convolve(hits, np.ones(WINDOW) / WINDOW, mode="valid") if len(hits) >= WINDOW else np.array([])
    done = np.searchsorted(ends, grid, side="right")  # episodes ended by each grid step
    curve = np.full(len(grid), np.nan)
    full = done >= WINDOW
    curve[full] = rates[done[full] - WINDOW]
    return curve


def write_outputs(found: Sequence[Trial], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    table = rows(found)
    with open(out / "precision.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(HEADER))
        writer.writeheader()
        writer.writerows(table)
    lines = ["| " + " | ".join(row[k] for k in HEADER) + " |" for row in table]
    per_seed = [
        f"| {t.env} | {t.precision} | {t.seed} | {t.greedy_success:.2f} | {t.rewarded:.0f} | {t.floor_success:.3f} | "
        f"{t.steps_to_80 if t.steps_to_80 is not None else '-'} | {t.seconds:.0f} |"
        for t in found
    ]
    (out / "precision.md").write_text(
        "DQN collection, float32 against mixed precision (bfloat16), same seeds "
        "(`python -m opi_runner.reports.precision`).\n\n"
        + md_table(list(HEADER.values()), lines)
        + "\nPer seed:\n\n"
        + md_table(
            [
                "task",
                "precision",
                "seed",
                "greedy success",
                "rewarded",
                "success at the floor",
                "steps to 80%",
                "job s",
            ],
            per_seed,
        )
    )
    envs = sorted({t.env for t in found})
    fig, axes = plt.subplots(1, len(envs), figsize=(5 * len(envs), 3.6), squeeze=False)
    for ax, env in zip(axes[0], envs):
        group = [t for t in found if t.env == env]
        last = max((t.episodes[-1][0] for t in group if t.episodes), default=1)
        grid = np.linspace(0, last, 200).astype(np.int64)
        for precision in PRECISIONS:
            curves = [success_curve(t.episodes, grid) for t in group if t.precision == precision and t.episodes]
            if not curves:
                continue
            stacked = np.vstack(curves)
            with warnings.catch_warnings():  # steps before any seed's first full window
                warnings.simplefilter("ignore", RuntimeWarning)
                ax.plot(grid, np.nanmean(stacked, axis=0), label=f"{precision} ({len(curves)} seeds)")
                low, high = np.nanmin(stacked, axis=0), np.nanmax(stacked, axis=0)
            ax.fill_between(grid, low, high, alpha=0.2)
        ax.axhline(RATE, color="grey", linestyle=":", linewidth=1)
        for annealed in {t.annealed for t in group if t.annealed}:
            ax.axvline(annealed, color="grey", linestyle="--", linewidth=1)
        ax.set(title=env, xlabel="training step", ylabel=f"success, last {WINDOW} episodes", ylim=(-0.02, 1.02))
        ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "precision.png", dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = report_parser(__doc__)
    args = parser.parse_args(argv)
    experiment = args.experiment or f"precision-{args.scale}"
    stored = parsed_runs(args, experiment, (EPISODES,))
    found = trials(stored)
    if not found:
        raise SystemExit(f"error: no finished DQN collection job in {experiment!r}")
    write_report(args, experiment, stored, lambda out: write_outputs(found, out))
    print(f"wrote {args.out}/precision.csv, precision.md and precision.png ({len(found)} jobs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
