"""Figure 5: grid searches over T_a and T_c; y = mean episode reward of planning in the quotient MDP.

    python -m opi_runner.pipeline.fig5 run --scale small      # the multiruns (resumable)
    python -m opi_runner.pipeline.fig5 report --scale small   # fig5.csv and fig5.png from MLflow only

``run`` launches Hydra multiruns per task (the T_a x T_c grid, or at ``small`` scale only the
two panels) into the MLflow experiment ``fig5-<scale>`` (finished jobs are skipped on a rerun;
one dataset per seed is collected and cached for all cells, and DRN fits are shared between
cells). ``report`` writes ``fig5.csv`` (every cell: mean and std over seeds) and ``fig5.png``:
the paper's two panels, reward against T_a (at the panels' T_c, or each task's best) and
against T_c (at the panels' T_a, or its best), mean and std over seeds.
"""

from __future__ import annotations

import csv
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from opi_runner.pipeline.cli import launch_multirun, report_parser
from opi_runner.pipeline.tracking import finished_runs

# Per scale: tasks, thresholds, seeds and the collector. With ``panels_at=(ta, tc)`` only the
# paper's two panels are run (T_a swept at that T_c, T_c swept at that T_a) instead of the
# full T_a x T_c grid. The paper's protocol (20 seeds, DQN experience) is a GPU job; `small`
# uses the mixed-exploration collector and the panels so that a CPU can run 2-puck stacking
# (a DRN fit at 56x56 costs ~3 CPU minutes, and cells with a low T_a split up to the block cap).
GRIDS = {
    "smoke": dict(tasks=["pucks_stack2"], ta=[0, 100], tc=[0.9], seeds=1, collect="mixed"),
    "small": dict(
        tasks=["pucks_stack2"],
        ta=[0, 50, 100, 200],
        tc=[0.5, 0.9, 0.99],
        seeds=3,
        collect="mixed",
        panels_at=(100, 0.9),
    ),
    "paper": dict(
        tasks=["pucks_stack3", "pucks_component3", "pucks_stairs3"],
        ta=[0, 25, 50, 100, 200],
        tc=[0.5, 0.9, 0.95, 0.99, 0.999],
        seeds=20,
        collect="dqn",
    ),
}


def sweeps(grid: dict) -> list[tuple[list, list]]:
    """The (T_a values, T_c values) of each multirun: the full grid, or the two panels."""
    if "panels_at" not in grid:
        return [(grid["ta"], grid["tc"])]
    at_ta, at_tc = grid["panels_at"]
    return [(grid["ta"], [at_tc]), ([at_ta], grid["tc"])]


def experiment_name(scale: str) -> str:
    return f"fig5-{scale}"


def run_grid(scale: str, extra: list[str]) -> int:
    """Resumable multiruns per task (the grid, or one per panel; a cell in both panels runs
    once); returns the number of multiruns that had failing jobs."""
    grid, failed = GRIDS[scale], 0
    for task in grid["tasks"]:
        for ta, tc in sweeps(grid):
            failed += not launch_multirun(
                [
                    f"env={task}",
                    f"collect={grid['collect']}",
                    "classifier=drn",
                    "thresholds=pucks",
                    f"scale={scale}",
                    "stages=[collect,partition,plan]",
                    "pictures=false",
                    "thresholds.ta=" + ",".join(map(str, ta)),
                    "thresholds.tc=" + ",".join(map(str, tc)),
                    f"seed=range({grid['seeds']})",
                    f"tracking.experiment={experiment_name(scale)}",
                    *extra,
                ]
            )
    return failed


def runs_from_mlflow(uri: str, experiment: str) -> list[dict]:
    """FINISHED planning runs: {"env", "ta", "tc", "reward"}."""
    found = finished_runs(uri, experiment, "run `fig5 run` first")
    return [
        {
            "env": r.data.params["env.name"],
            "ta": int(r.data.params["thresholds.ta"]),
            "tc": float(r.data.params["thresholds.tc"]),
            "reward": r.data.metrics["plan/mean_episode_reward"],
        }
        for r in found
        if "plan/mean_episode_reward" in r.data.metrics
    ]


def grid_table(runs: list[dict]) -> dict[tuple[str, int, float], tuple[float, float, int]]:
    """(env, ta, tc) -> (mean, std, seeds) of the planning reward."""
    cells: dict[tuple[str, int, float], list[float]] = defaultdict(list)
    for run in runs:
        cells[(run["env"], run["ta"], run["tc"])].append(run["reward"])
    return {k: (float(np.mean(v)), float(np.std(v)), len(v)) for k, v in sorted(cells.items())}


def write_outputs(
    table: dict[tuple[str, int, float], tuple[float, float, int]],
    out: Path,
    scale: str,
    panels_at: tuple[int, float] | None = None,
) -> None:
    """fig5.csv (every cell) and fig5.png: reward against T_a at one T_c, and against T_c at
    one T_a; those are ``panels_at`` when given, else each task's best cell."""
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "fig5.csv", "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["env", "ta", "tc", "mean_reward", "std", "seeds"])
        for (env, ta, tc), (mean, std, n) in table.items():
            writer.writerow([env, ta, tc, f"{mean:.4f}", f"{std:.4f}", n])

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for env in sorted({k[0] for k in table}):
        cells = {k[1:]: v for k, v in table.items() if k[0] == env}
        best_ta, best_tc = panels_at or max(cells, key=lambda k: cells[k][0])
        for axis, key, fixed, label in ((ax, 0, best_tc, "T_c"), (bx, 1, best_ta, "T_a")):
            xs = sorted({k[key] for k in cells if k[1 - key] == fixed})
            ys = [cells[(x, fixed) if key == 0 else (fixed, x)] for x in xs]
            axis.errorbar(
                xs,
                [y[0] for y in ys],
                yerr=[y[1] for y in ys],
                marker="o",
                capsize=3,
                label=f"{env.removeprefix('pucks_')} ({label}={fixed})",
            )
    ax.set(xlabel="block size threshold T_a", ylabel="mean episode reward of planning (max 10)", ylim=(-0.3, 10.5))
    bx.set(xlabel="confidence threshold T_c")
    for axis in (ax, bx):
        axis.legend(fontsize=8)
        axis.grid(alpha=0.3)
    fig.suptitle(f"Figure 5 grid ({scale}): mean and std over seeds", fontsize=10)
    fig.tight_layout()
    fig.savefig(out / "fig5.png", dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    args = report_parser(__doc__, GRIDS).parse_intermixed_args(argv)
    failed = 0
    if args.command == "run":
        failed = run_grid(args.scale, [*args.overrides, f"tracking.uri={args.tracking_uri}"])
    table = grid_table(runs_from_mlflow(args.tracking_uri, experiment_name(args.scale)))
    write_outputs(table, args.out, args.scale, GRIDS[args.scale].get("panels_at"))
    print(f"wrote {args.out}/fig5.csv and fig5.png ({len(table)} grid cells)")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
