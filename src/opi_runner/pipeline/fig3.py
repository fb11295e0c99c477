"""Figure 3: online abstraction in blocks world against Wolfe et al. (2006).

Runs the paper's protocol (decision tree, abstraction rebuilt every 3 000 steps, 15 000 steps per
task, 100 runs with different goals), then writes ``fig3.csv`` (reward per time step over time),
``fig3_blocks.csv`` (blocks found per rebuild against the exact minimal number) and ``fig3.png``.

    python -m opi_runner.pipeline.fig3 --scale paper --out results
"""

from __future__ import annotations

import argparse
import csv
import functools
import sys
import time
from pathlib import Path

import numpy as np

# The reference code's horizontal line: "the highest mean reward per time step reached by
# Wolfe et al." (SPEC 6; the constant is not explained there).
WOLFE_REWARD_PER_STEP = 22.368

SCALES = {
    # runs, steps per task, steps between rebuilds, time bin of the curve
    "smoke": dict(runs=4, total_steps=3000, rebuild_every=1000, bin_steps=250),
    "small": dict(runs=100, total_steps=15_000, rebuild_every=3000, bin_steps=500),
    "paper": dict(runs=100, total_steps=15_000, rebuild_every=3000, bin_steps=500),
}


def task_of_run(run: int) -> tuple[int, int]:
    """Run i solves task i mod 12: goal position (0..3) x goal height (0..2)."""
    return run % 4, (run // 4) % 3


def one_run(run: int, total_steps: int, rebuild_every: int) -> dict:
    """One online run on task ``task_of_run(run)`` with seed ``run``."""
    import gymnasium as gym

    import opi_runner  # noqa: F401
    from opi_runner.classifiers import DecisionTreeBlockClassifier
    from opi_runner.online import run_online_abstraction
    from opi_runner.opi import OPIConfig

    position, height = task_of_run(run)
    # The bare env: the protocol needs no wrapper checks, and it runs 1.5 M steps.
    env = gym.make("opi/BlocksWorld-v0", goal_position=position, goal_height=height).unwrapped
    config = OPIConfig(ta=0, tc=0.0, max_blocks=100, projection_batch_size=4096)
    result = run_online_abstraction(
        env,
        lambda: DecisionTreeBlockClassifier(16, observation_space=env.observation_space),
        config,
        total_steps=total_steps,
        rebuild_every=rebuild_every,
        seed=run,
    )
    minimal_blocks, optimal = task_reference(position, height)
    return {
        "run": run,
        "goal_position": position,
        "goal_height": height,
        "rewards": result.rewards,
        "num_blocks": result.num_blocks,
        "rebuild_steps": result.rebuild_steps,
        "minimal_blocks": minimal_blocks,
        "optimal_reward_per_step": optimal,
    }


@functools.lru_cache(maxsize=None)
def task_reference(goal_position: int, goal_height: int) -> tuple[int, float]:
    """Exact minimal block count and optimal reward per step of a task (12 tasks, 100 runs)."""
    from opi_runner.envs.blocks_world import blocks_world_exact_model
    from opi_runner.homomorphism import minimal_partition

    model = blocks_world_exact_model(goal_position, goal_height)
    return minimal_partition(model).num_blocks, optimal_reward_per_step(goal_position, goal_height)


def optimal_reward_per_step(goal_position: int, goal_height: int, samples: int = 20_000, seed: int = 12345) -> float:
    """Long-run reward per time step of the optimal policy: E[return] / E[length] over the
    start distribution (renewal-reward), from the exact model's optimal values."""
    import gymnasium as gym

    import opi_runner  # noqa: F401
    from opi_runner.envs.blocks_world import blocks_world_exact_model

    model = blocks_world_exact_model(goal_position, goal_height)
    values = model.optimal_values()
    # Optimal episode length from each state: its return is 101 - length (+100 once, -1 per other step).
    lengths = 101.0 - values
    env = gym.make("opi/BlocksWorld-v0", goal_position=goal_position, goal_height=goal_height).unwrapped
    starts = [model.state_index(env.reset(seed=seed if i == 0 else None)[0]) for i in range(samples)]
    return float(values[starts].mean() / lengths[starts].mean())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scale", choices=sorted(SCALES), default="paper")
    parser.add_argument("--out", type=Path, default=Path("results"))
    parser.add_argument("--jobs", type=int, default=2, help="parallel processes (joblib)")
    args = parser.parse_args(argv)
    spec = SCALES[args.scale]
    from joblib import Parallel, delayed

    # By module path, so workers import it (and share its per-task cache) even under `python -m`.
    from opi_runner.pipeline.fig3 import one_run as run_one

    started = time.time()
    runs = Parallel(n_jobs=args.jobs)(
        delayed(run_one)(run, spec["total_steps"], spec["rebuild_every"]) for run in range(spec["runs"])
    )
    seconds = time.time() - started
    args.out.mkdir(parents=True, exist_ok=True)
    write_outputs(runs, spec, args.out, args.scale, seconds)
    print(
        f"fig3 ({args.scale}): {len(runs)} runs of {spec['total_steps']} steps in {seconds:.1f} s -> {args.out}/fig3.png"
    )
    return 0


def write_outputs(runs: list[dict], spec: dict, out: Path, scale: str, seconds: float) -> None:
    """The curve (csv + png) and the blocks table."""
    rewards = np.stack([r["rewards"] for r in runs])  # (runs, steps)
    bins = rewards.reshape(len(runs), -1, spec["bin_steps"]).mean(axis=2)  # reward per step, per bin
    mean, std = bins.mean(axis=0), bins.std(axis=0)
    steps = (np.arange(bins.shape[1]) + 1) * spec["bin_steps"]
    optimal = float(np.mean([r["optimal_reward_per_step"] for r in runs]))
    with open(out / "fig3.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["step", "mean_reward_per_step", "std", "optimal_reward_per_step", "wolfe_reward_per_step"])
        for s, m, d in zip(steps, mean, std):
            w.writerow([int(s), f"{m:.4f}", f"{d:.4f}", f"{optimal:.4f}", WOLFE_REWARD_PER_STEP])
    with open(out / "fig3_blocks.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["run", "goal_position", "goal_height", "rebuild_step", "num_blocks", "minimal_blocks"])
        for r in runs:
            for step, blocks in zip(r["rebuild_steps"], r["num_blocks"]):
                w.writerow([r["run"], r["goal_position"], r["goal_height"], step, blocks, r["minimal_blocks"]])

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4))
    ax.plot(steps, mean, label="OPI, decision tree (ours)")
    ax.fill_between(steps, mean - std, mean + std, alpha=0.2)
    ax.axhline(WOLFE_REWARD_PER_STEP, color="k", ls="--", label=f"Wolfe et al. 2006 ({WOLFE_REWARD_PER_STEP})")
    ax.axhline(optimal, color="g", ls=":", label=f"optimal (exact model, {optimal:.1f})")
    ax.set(
        xlabel="time step",
        ylabel=f"reward per time step (bins of {spec['bin_steps']})",
        title=f"Blocks world, {len(runs)} runs ({scale})",
    )
    ax.legend(loc="lower right", fontsize=8)
    found = np.array([r["num_blocks"][-1] for r in runs])
    minimal = np.array([r["minimal_blocks"] for r in runs])
    bx.scatter(minimal + np.random.default_rng(0).uniform(-0.2, 0.2, len(runs)), found, s=12)
    lim = [0, max(found.max(), minimal.max()) + 5]
    bx.plot(lim, lim, "k:", lw=1)
    bx.set(xlabel="exact minimal blocks", ylabel="blocks found (last rebuild)", title="Blocks found vs minimal")
    fig.suptitle(f"Figure 3 protocol, {seconds:.0f} s on this machine", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "fig3.png", dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
