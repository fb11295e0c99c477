"""Figure 3: online abstraction in blocks world against Wolfe et al. (2006).

    make reproduce-fig3 SCALE=paper      # run.py -m +experiment=fig3 +sweep=fig3_paper, then this
    python -m opi_runner.reports.fig3 --scale paper

Reads the MLflow experiment ``fig3-<scale>`` (one run per seed: ``stages=[online]``) and writes
``fig3.csv`` (reward per time step over time: mean and std over runs of each bin's
``online/reward_per_step``), ``fig3_blocks.csv`` (blocks found at each rebuild against the exact
minimal number) and ``fig3.png``.
"""

from __future__ import annotations

import csv
import sys
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from opi_runner.reports.store import Run, finished_runs, report_parser

# The reference code's horizontal line: "the highest mean reward per time step reached by
# Wolfe et al." (SPEC 6; the constant is not explained there).
WOLFE_REWARD_PER_STEP = 22.368
HISTORY = ("online/reward_per_step", "online/num_blocks")


@dataclass(frozen=True)
class OnlineRun:
    """One logged online run: its seed (the run number), task, curve and rebuilds."""

    run: int
    goal_position: int
    goal_height: int
    bin_steps: list[int]
    reward_per_step: list[float]
    rebuild_steps: list[int]
    num_blocks: list[int]
    minimal_blocks: int
    optimal_reward_per_step: float
    seconds: float = 0.0


def online_runs(runs: Iterable[Run]) -> list[OnlineRun]:
    """The online runs in run (seed) order; of two runs of one seed the later one counts."""
    by_seed: dict[int, OnlineRun] = {}
    for r in runs:
        if "online/reward_per_step" not in r.history:
            continue
        curve, blocks = r.history["online/reward_per_step"], r.history.get("online/num_blocks", [])
        seed = int(r.params["seed"])
        by_seed[seed] = OnlineRun(
            run=seed,
            goal_position=int(r.params["env.goal_position"]),
            goal_height=int(r.params["env.goal_height"]),
            bin_steps=[s for s, _ in curve],
            reward_per_step=[v for _, v in curve],
            rebuild_steps=[s for s, _ in blocks],
            num_blocks=[int(v) for _, v in blocks],
            minimal_blocks=int(r.metrics["online/minimal_blocks"]),
            optimal_reward_per_step=r.metrics["online/optimal_reward_per_step"],
            seconds=r.metrics.get("job/seconds", 0.0),
        )
    return [by_seed[s] for s in sorted(by_seed)]


def curve(runs: list[OnlineRun]) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """(bin end steps, mean, std over runs of the reward per step, mean optimal reward per step).

    :raises SystemExit: no runs, or runs with different bins (mixed protocols in one experiment).
    """
    if not runs:
        raise SystemExit("error: no finished online runs with online/reward_per_step in this experiment")
    if len({tuple(r.bin_steps) for r in runs}) != 1:
        raise SystemExit("error: the runs' online/reward_per_step bins differ; use one experiment per protocol")
    bins = np.array([r.reward_per_step for r in runs])  # (runs, bins)
    optimal = float(np.mean([r.optimal_reward_per_step for r in runs]))
    return np.array(runs[0].bin_steps), bins.mean(axis=0), bins.std(axis=0), optimal


def write_outputs(runs: list[OnlineRun], out: Path, scale: str) -> None:
    """fig3.csv (the curve), fig3_blocks.csv (blocks per rebuild) and fig3.png."""
    steps, mean, std, optimal = curve(runs)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "fig3.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["step", "mean_reward_per_step", "std", "optimal_reward_per_step", "wolfe_reward_per_step"])
        for s, m, d in zip(steps, mean, std):
            w.writerow([int(s), f"{m:.4f}", f"{d:.4f}", f"{optimal:.4f}", WOLFE_REWARD_PER_STEP])
    with open(out / "fig3_blocks.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["run", "goal_position", "goal_height", "rebuild_step", "num_blocks", "minimal_blocks"])
        for r in runs:
            for step, blocks in zip(r.rebuild_steps, r.num_blocks):
                w.writerow([r.run, r.goal_position, r.goal_height, step, blocks, r.minimal_blocks])

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    width = int(steps[0])
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4))
    ax.plot(steps, mean, label="OPI, decision tree (ours)")
    ax.fill_between(steps, mean - std, mean + std, alpha=0.2)
    ax.axhline(WOLFE_REWARD_PER_STEP, color="k", ls="--", label=f"Wolfe et al. 2006 ({WOLFE_REWARD_PER_STEP})")
    ax.axhline(optimal, color="g", ls=":", label=f"optimal (exact model, {optimal:.1f})")
    ax.set(
        xlabel="time step",
        ylabel=f"reward per time step (bins of {width})",
        title=f"Blocks world, {len(runs)} runs ({scale})",
    )
    ax.legend(loc="lower right", fontsize=8)
    found = np.array([r.num_blocks[-1] if r.num_blocks else 0 for r in runs])
    minimal = np.array([r.minimal_blocks for r in runs])
    bx.scatter(minimal + np.random.default_rng(0).uniform(-0.2, 0.2, len(runs)), found, s=12)
    lim = [0, max(found.max(), minimal.max()) + 5]
    bx.plot(lim, lim, "k:", lw=1)
    bx.set(xlabel="exact minimal blocks", ylabel="blocks found (last rebuild)", title="Blocks found vs minimal")
    seconds = sum(r.seconds for r in runs)
    fig.suptitle(f"Figure 3 protocol, {seconds:.0f} s of jobs on this machine", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "fig3.png", dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    args = report_parser(__doc__).parse_args(argv)
    experiment = args.experiment or f"fig3-{args.scale}"
    runs = online_runs(finished_runs(args.tracking_uri, experiment, HISTORY))
    write_outputs(runs, args.out, args.scale)
    print(f"fig3 ({args.scale}): {len(runs)} runs -> {args.out}/fig3.csv, fig3_blocks.csv, fig3.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
