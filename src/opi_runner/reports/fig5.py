"""Figure 5: grid searches over T_a and T_c; y = mean episode reward of planning in the quotient MDP.

    make reproduce-fig5 SCALE=small       # run.py -m +sweep=fig5_small_ta and fig5_small_tc, then this
    python -m opi_runner.reports.fig5 --scale small

Reads the MLflow experiment ``fig5-<scale>`` and writes ``fig5.csv`` (every cell: mean and std
over seeds) and ``fig5.png``: the paper's two panels per task, reward against T_a at one T_c and
against T_c at one T_a (:func:`panel_cells` says which cells each panel plots).
"""

from __future__ import annotations

import csv
import sys
from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from opi_runner.reports.store import Run, latest_per, parsed_archive, report_parser, report_runs

Cells = dict[tuple[int, float], tuple[float, float, int]]  # (ta, tc) -> (mean, std, seeds)


#: The params that name one run of the grid (a task, a cell, a seed): its latest run counts.
CELL_PARAMS = ("env.name", "thresholds.ta", "thresholds.tc", "seed")


def planning_runs(runs: Iterable[Run]) -> list[dict]:
    """Finished planning runs: {"env", "ta", "tc", "reward"}."""
    return [
        {
            "env": r.params["env.name"],
            "ta": int(r.params["thresholds.ta"]),
            "tc": float(r.params["thresholds.tc"]),
            "reward": r.metrics["plan/mean_episode_reward"],
        }
        for r in runs
        if "plan/mean_episode_reward" in r.metrics
    ]


def grid_table(runs: Iterable[dict]) -> dict[tuple[str, int, float], tuple[float, float, int]]:
    """(env, ta, tc) -> (mean, std, seeds) of the planning reward."""
    cells: dict[tuple[str, int, float], list[float]] = defaultdict(list)
    for run in runs:
        cells[(run["env"], run["ta"], run["tc"])].append(run["reward"])
    return {k: (float(np.mean(v)), float(np.std(v)), len(v)) for k, v in sorted(cells.items())}


def panel_cells(cells: Cells) -> dict[str, tuple[float, list[tuple[int, float]]]]:
    """Which cells each panel plots: ``{"ta": (tc, cells), "tc": (ta, cells)}``, the T_a panel at
    one T_c and the T_c panel at one T_a.

    The fixed thresholds are a cross: a cell whose T_a column and T_c row hold every cell run
    (the two-panel grids of ``fig5_small_*``), the best such cell (the first of equals) when several are; in a full
    T_a x T_c grid, where no cell is one, the best cell.
    """
    crosses = [c for c in cells if all(k[0] == c[0] or k[1] == c[1] for k in cells)]
    at_ta, at_tc = max(crosses or list(cells), key=lambda k: cells[k][0])
    return {
        "ta": (at_tc, sorted(k for k in cells if k[1] == at_tc)),
        "tc": (at_ta, sorted(k for k in cells if k[0] == at_ta)),
    }


def write_outputs(table: dict[tuple[str, int, float], tuple[float, float, int]], out: Path, scale: str) -> None:
    """fig5.csv (every cell) and fig5.png (the two panels of every task)."""
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "fig5.csv", "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["env", "ta", "tc", "mean_reward", "std", "seeds"])
        for (env, ta, tc), (mean, std, n) in table.items():
            writer.writerow([env, ta, tc, f"{mean:.4f}", f"{std:.4f}", n])

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for env in sorted({k[0] for k in table}):
        cells = {k[1:]: v for k, v in table.items() if k[0] == env}
        panels = panel_cells(cells)
        for axis, (name, other, x) in zip(axes, (("ta", "T_c", 0), ("tc", "T_a", 1))):
            fixed, keys = panels[name]
            axis.errorbar(
                [k[x] for k in keys],
                [cells[k][0] for k in keys],
                yerr=[cells[k][1] for k in keys],
                marker="o",
                capsize=3,
                label=f"{env.removeprefix('pucks_')} ({other}={fixed})",
            )
    axes[0].set(xlabel="block size threshold T_a", ylabel="mean episode reward of planning (max 10)", ylim=(-0.3, 10.5))
    axes[1].set(xlabel="confidence threshold T_c")
    for axis in axes:
        axis.legend(fontsize=8)
        axis.grid(alpha=0.3)
    fig.suptitle(f"Figure 5 grid ({scale}): mean and std over seeds", fontsize=10)
    fig.tight_layout()
    fig.savefig(out / "fig5.png", dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    args = report_parser(__doc__).parse_args(argv)
    experiment = args.experiment or f"fig5-{args.scale}"
    runs = report_runs(args.tracking_uri, experiment, (), parsed_archive(args, experiment))
    table = grid_table(planning_runs(latest_per(runs, CELL_PARAMS)))
    write_outputs(table, args.out, args.scale)
    print(f"wrote {args.out}/fig5.csv and fig5.png ({len(table)} grid cells)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
