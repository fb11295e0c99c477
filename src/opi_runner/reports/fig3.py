"""Figure 3: online abstraction in blocks world against Wolfe et al. (2006).

    make reproduce-fig3 SCALE=paper      # run.py -m +experiment=fig3 +sweep=fig3_paper, then this
    python -m opi_runner.reports.fig3 --scale paper
    make reproduce-fig3 SCALE=paper FIG3=wolfe   # Wolfe's setting: failures 0.2, both split rules
    python -m opi_runner.reports.fig3 --scale paper --name fig3_wolfe

Reads the MLflow experiment ``<name>-<scale>`` (one run per seed, and per split rule where the
experiment holds both: ``stages=[online]``) and writes ``<name>.csv`` (reward per time step over
time: mean and std over runs of each bin's ``online/reward_per_step``; with a leading ``split``
column, one curve per rule, when the runs used more than one ``thresholds.split``),
``<name>_blocks.csv`` (blocks found at each rebuild against the exact minimal number) and
``<name>.png``.
"""

from __future__ import annotations

import csv
import sys
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from opi_runner.reports.store import Run, latest_per, parsed_runs, report_parser, write_report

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
    split: str = "exact"
    failure_probability: float = 0.0


#: The params that name one run of the protocol: its latest run counts (reports.store.latest_per).
RUN_PARAMS = ("thresholds.split", "seed")


def online_runs(runs: Iterable[Run]) -> list[OnlineRun]:
    """The online runs in (split rule, seed) order, each (split rule, seed) once: its latest run."""
    online = []
    for r in latest_per([r for r in runs if "online/reward_per_step" in r.history], RUN_PARAMS):
        curve, blocks = r.history["online/reward_per_step"], r.history.get("online/num_blocks", [])
        online.append(
            OnlineRun(
                run=int(r.params["seed"]),
                goal_position=int(r.params["env.goal_position"]),
                goal_height=int(r.params["env.goal_height"]),
                bin_steps=[s for s, _ in curve],
                reward_per_step=[v for _, v in curve],
                rebuild_steps=[s for s, _ in blocks],
                num_blocks=[int(v) for _, v in blocks],
                minimal_blocks=int(r.metrics["online/minimal_blocks"]),
                optimal_reward_per_step=r.metrics["online/optimal_reward_per_step"],
                seconds=r.metrics.get("job/seconds", 0.0),
                split=r.params.get("thresholds.split", "exact"),
                failure_probability=float(r.params.get("env.kwargs.failure_probability", 0.0)),
            )
        )
    return sorted(online, key=lambda r: (r.split, r.run))


def by_split(runs: list[OnlineRun]) -> dict[str, list[OnlineRun]]:
    """The runs of each split rule: the split test first, then the paper's rule."""
    return {split: [r for r in runs if r.split == split] for split in sorted({r.split for r in runs}, reverse=True)}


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


LABELS = {"exact": "OPI, paper's split rule", "test": "OPI, split test"}


def write_outputs(runs: list[OnlineRun], out: Path, scale: str, name: str = "fig3") -> None:
    """<name>.csv (the curves), <name>_blocks.csv (blocks per rebuild) and <name>.png."""
    arms = by_split(runs)
    curves = {split: curve(group) for split, group in arms.items()}
    several = len(arms) > 1
    out.mkdir(parents=True, exist_ok=True)
    with open(out / f"{name}.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        head = ["step", "mean_reward_per_step", "std", "optimal_reward_per_step", "wolfe_reward_per_step"]
        w.writerow(["split", *head] if several else head)
        for split, (steps, mean, std, optimal) in curves.items():
            for s, m, d in zip(steps, mean, std):
                row = [int(s), f"{m:.4f}", f"{d:.4f}", f"{optimal:.4f}", WOLFE_REWARD_PER_STEP]
                w.writerow([split, *row] if several else row)
    with open(out / f"{name}_blocks.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        head = ["run", "goal_position", "goal_height", "rebuild_step", "num_blocks", "minimal_blocks"]
        w.writerow(["split", *head] if several else head)
        for r in runs:
            for step, blocks in zip(r.rebuild_steps, r.num_blocks):
                row = [r.run, r.goal_position, r.goal_height, step, blocks, r.minimal_blocks]
                w.writerow([r.split, *row] if several else row)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4))
    jitter = np.random.default_rng(0)
    for split, (steps, mean, std, _) in curves.items():
        label = LABELS.get(split, split) + (f", {len(arms[split])} runs" if several else "") + " (ours)"
        ax.plot(steps, mean, label=label if several else "OPI, decision tree (ours)")
        ax.fill_between(steps, mean - std, mean + std, alpha=0.2)
        found = np.array([r.num_blocks[-1] if r.num_blocks else 0 for r in arms[split]])
        minimal = np.array([r.minimal_blocks for r in arms[split]])
        bx.scatter(minimal + jitter.uniform(-0.2, 0.2, len(minimal)), found, s=12, label=LABELS.get(split, split))
    optimal = float(np.mean([r.optimal_reward_per_step for r in runs]))
    ax.axhline(WOLFE_REWARD_PER_STEP, color="k", ls="--", label=f"Wolfe et al. 2006 ({WOLFE_REWARD_PER_STEP})")
    ax.axhline(optimal, color="g", ls=":", label=f"optimal (exact model, {optimal:.1f})")
    failures = sorted({r.failure_probability for r in runs})
    world = "Blocks world" + (f", failure probability {failures[0]:g}" if failures != [0.0] else "")
    ax.set(
        xlabel="time step",
        ylabel=f"reward per time step (bins of {int(curves[next(iter(curves))][0][0])})",
        title=f"{world}, {len(runs)} runs ({scale})",
    )
    ax.legend(loc="lower right", fontsize=8)
    every = np.array([r.num_blocks[-1] if r.num_blocks else 0 for r in runs] + [r.minimal_blocks for r in runs])
    lim = [0, every.max() + 5]
    bx.plot(lim, lim, "k:", lw=1)
    bx.set(xlabel="exact minimal blocks", ylabel="blocks found (last rebuild)", title="Blocks found vs minimal")
    if several:
        bx.legend(loc="upper left", fontsize=8)
    seconds = sum(r.seconds for r in runs)
    fig.suptitle(f"Figure 3 protocol, {seconds:.0f} s of jobs on this machine", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / f"{name}.png", dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = report_parser(__doc__)
    parser.add_argument(
        "--name",
        choices=["fig3", "fig3_wolfe"],
        default="fig3",
        help="files <name>.csv, ... and the default experiment <name>-<scale> (fig3_wolfe: Wolfe's setting)",
    )
    args = parser.parse_args(argv)
    experiment = args.experiment or f"{args.name}-{args.scale}"
    stored = parsed_runs(args, experiment, HISTORY)
    runs = online_runs(stored)
    write_report(args, experiment, stored, lambda out: write_outputs(runs, out, args.scale, args.name))
    name = args.name
    print(f"{name} ({args.scale}): {len(runs)} runs -> {args.out}/{name}.csv, {name}_blocks.csv, {name}.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
