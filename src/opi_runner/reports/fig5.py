"""Figure 5: grid searches over T_a and T_c; y = mean episode reward of planning in the quotient MDP.

    make reproduce-fig5 SCALE=small       # run.py -m +sweep=fig5_small_ta and fig5_small_tc, then this
    python -m opi_runner.reports.fig5 --scale small

Reads the MLflow experiment ``fig5-<scale>`` and writes ``fig5.csv`` (every cell: mean and std
over seeds), ``fig5.md`` (the same as a table, then the jobs of the scale's sweep templates still
to run) and ``fig5.png``: the paper's two panels per task, reward against T_a at one T_c and
against T_c at one T_a (:func:`panel_cells` says which cells each panel plots). ``--todo`` prints
the jobs still to run as run.py overrides and writes nothing.
"""

from __future__ import annotations

import csv
import itertools
import sys
from collections import defaultdict
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from opi_runner.project import project_root
from opi_runner.reports.markdown import md_section
from opi_runner.reports.plan import sweep_values
from opi_runner.reports.store import Run, latest_per, parsed_runs, report_parser, write_report

Cells = dict[tuple[int, float], tuple[float, float, int]]  # (ta, tc) -> (mean, std, seeds)
Job = tuple[str, int, float, int]  # (env, ta, tc, seed): one run of the grid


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


def run_job(run: Run) -> Job:
    """The grid job a run is: its (env, T_a, T_c, seed)."""
    p = run.params
    return p["env.name"], int(p["thresholds.ta"]), float(p["thresholds.tc"]), int(p["seed"])


def sweep_templates(scale: str, root: Path) -> list[Path]:
    """The scale's Figure 5 sweep templates, as ``make reproduce-fig5 SCALE=<scale>`` runs them:
    ``multirun_templates/sweep/fig5_<scale>*.yaml``."""
    return sorted((root / "multirun_templates" / "sweep").glob(f"fig5_{scale}*.yaml"))


def sweep_jobs(template: Path) -> list[Job]:
    """The jobs a Figure 5 sweep template runs: its sweeper params expanded (:func:`sweep_values`),
    the env from its defaults list where it sweeps none."""
    import yaml

    doc = yaml.safe_load(template.read_text())
    params = dict(doc["hydra"]["sweeper"]["params"])
    if "env" not in params:
        (params["env"],) = [d["override /env"] for d in doc["defaults"] if isinstance(d, dict) and "override /env" in d]
    values = [sweep_values(params[key]) for key in ("env", "thresholds.ta", "thresholds.tc", "seed")]
    return [(env, int(ta), float(tc), int(seed)) for env, ta, tc, seed in itertools.product(*values)]


def jobs_to_run(runs: Iterable[Run], grid: Iterable[Job]) -> list[Job]:
    """The jobs of ``grid`` without a finished planning run among ``runs``, once each, per task
    and seed (the order that shares a dataset: the first job of a (task, seed) collects it), then
    by T_a and T_c."""
    done = {run_job(r) for r in runs if "plan/mean_episode_reward" in r.metrics}
    return sorted(set(grid) - done, key=lambda job: (job[0], job[3], job[1], job[2]))


def todo_overrides(todo: Sequence[Job]) -> list[str]:
    """One line of ``run.py`` overrides per job of :func:`jobs_to_run` (the ``+sweep=`` template
    and the experiment are the caller's: ``make reproduce-fig5 OVERRIDES="<line>"`` adds both)."""
    return [f"env={env} seed={seed} thresholds.ta={ta} thresholds.tc={tc}" for env, ta, tc, seed in todo]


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


def write_outputs(
    table: dict[tuple[str, int, float], tuple[float, float, int]],
    out: Path,
    scale: str,
    todo: tuple[list[str], int, list[Job]] | None = None,
) -> None:
    """fig5.csv (every cell), fig5.md (the cells as a table; with ``todo``, the names of the
    sweep templates, their number of jobs and :func:`jobs_to_run`'s list, what is left) and
    fig5.png (the two panels of every task)."""
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "fig5.csv", "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["env", "ta", "tc", "mean_reward", "std", "seeds"])
        for (env, ta, tc), (mean, std, n) in table.items():
            writer.writerow([env, ta, tc, f"{mean:.4f}", f"{std:.4f}", n])
    cells = [
        [env, str(ta), str(tc), f"{mean:.1f}", f"{std:.1f}", str(n)] for (env, ta, tc), (mean, std, n) in table.items()
    ]
    grid_md = md_section(
        f"Figure 5 (scale={scale}): the planning reward of the quotient MDP (mean episode reward of "
        "planning in it, of 10), mean and std over the seeds run, per task and thresholds.",
        ["task", "T_a", "T_c", "planning reward", "std", "seeds"],
        cells,
    )
    (out / "fig5.md").write_text(grid_md.lstrip("\n") + ("" if todo is None else _todo_md(*todo)))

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


def _todo_md(templates: list[str], jobs: int, todo: Sequence[Job]) -> str:
    names = ", ".join(templates)
    if not todo:
        return f"\nNothing left to run: every one of the {jobs} jobs of {names} finished.\n"
    groups: dict[tuple[str, int], list[str]] = defaultdict(list)
    for env, ta, tc, seed in todo:
        groups[env, seed].append(f"({ta}, {tc})")
    return md_section(
        f"Still to run: {len(todo)} of the {jobs} jobs of {names}, per task and seed (the first job run "
        "collects its dataset; a cell that is a Table 1 source from the same snapshot is a stage cache hit). "
        "`python -m opi_runner.reports.fig5 --todo` prints them as run.py overrides, one job per line.",
        ["task", "seed", "cells (T_a, T_c)"],
        [[env, str(seed), ", ".join(cells)] for (env, seed), cells in groups.items()],
    )


def main(argv: list[str] | None = None) -> int:
    parser = report_parser(__doc__)
    parser.add_argument(
        "--todo",
        action="store_true",
        help="print the jobs of the scale's sweep templates still to run as run.py overrides, one per "
        "line, and write nothing",
    )
    args = parser.parse_args(argv)
    experiment = args.experiment or f"fig5-{args.scale}"
    # What is left is the scale's own grid: a report of another experiment (--experiment) has none.
    templates = sweep_templates(args.scale, project_root()) if args.experiment is None else []
    grid = [job for template in templates for job in sweep_jobs(template)]
    stored = parsed_runs(args, experiment)
    runs = latest_per(stored, CELL_PARAMS)
    if args.todo:
        if not templates:
            parser.error(f"--todo needs the scale's own experiment: no sweep templates for {experiment!r}")
        print("\n".join(todo_overrides(jobs_to_run(runs, grid))))
        return 0
    table = grid_table(planning_runs(runs))
    todo = ([t.stem for t in templates], len(set(grid)), jobs_to_run(runs, grid)) if templates else None
    write_report(args, experiment, stored, lambda out: write_outputs(table, out, args.scale, todo))
    print(f"wrote {args.out}/fig5.csv, fig5.md and fig5.png ({len(table)} grid cells)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
