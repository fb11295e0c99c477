"""How much random experience OPI needs in blocks world: learned vs exact minimal partition.

For every one of the 12 blocks-world tasks (3 blocks, 4 positions), every budget of uniform
random steps and every seed: collect -> Online Partition Iteration with a decision tree
(scikit-learn defaults, T_a = 0 unless ``--ta``, block cap 100: the paper's blocks-world
settings) -> score the learned partition on the visited state-action pairs against the exact
coarsest reward-respecting partition, and plan in its quotient MDP from every start state of
the exact model.

Columns of the per-budget summary (``<out>.md``):

* ``unseen pairs``: non-terminal state-action pairs of the exact model never tried.
* ``exact``: tasks whose learned partition has ARI >= 0.99 against the exact one and the same
  number of blocks (the acceptance check of ``tests/core/test_acceptance_tabular.py``).
* ``ARI``, ``blocks / minimal``: mean over tasks and seeds.
* ``purity``: 1 means every learned block lies inside one exact block (the learned partition
  refines the minimal one: a valid, if larger, homomorphism).
* ``optimal``: tasks whose quotient plans the optimal return from every start state;
  ``return``: achieved / optimal return summed over start states.

With ``--failure-probability p > 0`` every move fails with probability p (Wolfe & Barto's
0.2), the exact model and minimal partition are the stochastic ones, and planning is scored
by the exact expected return of the learned policy within the env's 20-step limit against
the exact optimum over the same limit (no sampling noise). ``--split test`` runs OPI with the
split test for stochastic dynamics (``OPIConfig.split``, level ``--alpha``).

``<out>.csv`` has one row per task, budget and seed; ``<out>.png`` plots the summary.

Usage::

    .venv/bin/python scripts/blocks_world_budget.py --steps 3000 5000 7500 10000 15000 --seeds 0 1 2
    .venv/bin/python scripts/blocks_world_budget.py --failure-probability 0.2 --split test \\
        --steps 20000 50000 100000 --seeds 0 1 2 3 4 --out results/stochastic-budget/blocks_world_budget_failure
"""

from __future__ import annotations

import argparse
import csv
import functools
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from opi_runner.classifiers import DecisionTreeBlockClassifier, NearestNeighbourBlockClassifier
from opi_runner.envs.blocks_world import BlocksWorldEnv
from opi_runner.envs.exact_model import ExactModel
from opi_runner.experience import collect_random
from opi_runner.homomorphism import (
    ExactPartition,
    minimal_partition,
    score_partition,
    store_pair_indices,
    store_pair_labels,
)
from opi_runner.opi import OPIConfig, online_partition_iteration
from opi_runner.progress import progress_bar
from opi_runner.quotient import QuotientMDP, QuotientPolicy, evaluate

CLASSIFIERS = {"tree": DecisionTreeBlockClassifier, "nn": NearestNeighbourBlockClassifier}
TASKS = [(position, height) for position in range(4) for height in range(3)]


@dataclass(frozen=True)
class Case:
    """One finite MDP of a budget study: how to make its env, its exact model, minimal
    partition and optimal values, and the horizon over which returns are compared."""

    make_env: Callable[[], gym.Env]
    model: ExactModel
    minimal: ExactPartition
    optimal_values: np.ndarray
    horizon: int
    columns: dict[str, object]  # what identifies the case in the CSV


@functools.cache
def blocks_world_case(goal_position: int, goal_height: int, failure_probability: float = 0.0) -> Case:
    """A blocks-world task (exact model, minimal partition and optima once per task)."""

    def make_env() -> BlocksWorldEnv:
        return BlocksWorldEnv(
            goal_position=goal_position, goal_height=goal_height, failure_probability=failure_probability
        )

    env = make_env()
    model = env.exact_model()
    # Deterministic: the infinite-horizon optimum (every optimal path is shorter than the
    # time limit); stochastic: the optimum over the env's time limit, exactly.
    optimal = model.optimal_values() if model.is_deterministic else model.optimal_values(tol=0, max_iter=env.max_steps)
    columns = {"goal_position": goal_position, "goal_height": goal_height}
    return Case(make_env, model, minimal_partition(model), optimal, env.max_steps, columns)


def by_budget(rows: list[dict[str, float]]) -> dict[int, list[dict[str, float]]]:
    """The rows of each budget, budgets in increasing order."""
    return {steps: [row for row in rows if row["steps"] == steps] for steps in sorted({row["steps"] for row in rows})}


def policy_action_probabilities(policy: QuotientPolicy, model: ExactModel) -> np.ndarray:
    """``(S, A)`` probability that ``policy`` takes each action in each live state of ``model``."""
    pi = np.zeros((model.num_states, model.num_actions))
    for s in np.flatnonzero(~model.terminal):
        actions, weights = policy.action_distribution(model.observations[s])
        pi[s, actions] = 1.0 / len(actions) if weights is None else weights
    return pi


def run_case(case: Case, steps: int, seed: int, make_classifier: Callable[[], object], config: OPIConfig):
    """Collect, partition, score and plan for one case, budget and seed.

    Planning is scored from every start state of the exact model: for a deterministic model
    by one episode from each in the env (the return is then exact); for a stochastic one by
    the exact expected return of the policy over the env's time limit (policy evaluation in
    the exact model, no sampling noise), against the exact optimum over the same horizon.
    """
    env = case.make_env()
    store = collect_random(env, steps, seed=seed)
    model, minimal = case.model, case.minimal
    states, actions = store_pair_indices(store, model)
    live_pairs = int((~model.terminal).sum()) * model.num_actions
    visited = len(np.unique(states * model.num_actions + actions))

    result = online_partition_iteration(store, make_classifier, config, seed=seed)
    scores = score_partition(result.block_labels, store_pair_labels(store, model, minimal))

    starts = model.start_states
    optimal = case.optimal_values[starts]
    policy = QuotientPolicy(QuotientMDP.from_partition(result), result.classifier, rng=seed)
    if model.is_deterministic:
        achieved = evaluate(
            env,
            policy,
            episodes=len(starts),
            seed=seed,
            start_states=list(model.observations[starts]),
            start_key="observation",
        ).episode_rewards
    else:
        pi = policy_action_probabilities(policy, model)
        achieved = model.policy_values(pi, horizon=case.horizon)[starts]
    return {
        **case.columns,
        "steps": steps,
        "seed": seed,
        "unseen_pairs": live_pairs - visited,
        "live_pairs": live_pairs,
        "num_blocks": result.num_blocks,
        "minimal_blocks": scores["reference_blocks"],
        "stop_reason": result.stop_reason,
        "ari": scores["ari"],
        "purity": scores["purity"],
        "exact": bool(scores["ari"] >= 0.99 and result.num_blocks == scores["reference_blocks"]),
        "optimal_from_every_start": bool(np.allclose(achieved, optimal)),
        "return_ratio": float(achieved.sum() / optimal.sum()),
    }


def run_one(
    goal_position: int,
    goal_height: int,
    steps: int,
    seed: int,
    classifier: str,
    ta: int = 0,
    failure_probability: float = 0.0,
    split: str = "exact",
    alpha: float = 1e-6,
) -> dict[str, float]:
    """Collect, partition, score and plan for one blocks-world task, budget and seed."""
    config = OPIConfig(ta=ta, max_blocks=100, projection_batch_size=4096, split=split, alpha=alpha)
    make = CLASSIFIERS[classifier]
    case = blocks_world_case(goal_position, goal_height, failure_probability)
    return run_case(case, steps, seed, lambda: make(case.model.num_actions), config)


def summarise(rows: list[dict[str, float]]) -> str:
    """One markdown row per budget (means over tasks and seeds)."""
    lines = [
        "| random steps | unseen pairs | exact (ARI >= 0.99, same blocks) | ARI | blocks / minimal | purity "
        "| optimal from every start | return / optimal |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for steps, group in by_budget(rows).items():
        n = len(group)

        def mean(key: str, group: list[dict[str, float]] = group) -> float:
            return float(np.mean([row[key] for row in group]))

        lines.append(
            f"| {steps} | {mean('unseen_pairs'):.0f} of {mean('live_pairs'):.0f} "
            f"| {sum(row['exact'] for row in group)}/{n} | {mean('ari'):.3f} "
            f"| {mean('num_blocks'):.1f} / {mean('minimal_blocks'):.1f} | {mean('purity'):.3f} "
            f"| {sum(row['optimal_from_every_start'] for row in group)}/{n} | {mean('return_ratio'):.3f} |"
        )
    return "\n".join(lines) + "\n"


def plot(rows: list[dict[str, float]], path: Path) -> None:
    """Left: ARI and the share of exact / optimally planning tasks; right: blocks and unseen pairs."""
    groups = by_budget(rows)
    budgets = list(groups)

    def column(key: str, reduce=np.mean) -> np.ndarray:
        return np.array([reduce([float(row[key]) for row in group]) for group in groups.values()])

    figure = Figure(figsize=(10, 3.8), dpi=120)
    FigureCanvasAgg(figure)
    left, right = figure.subplots(1, 2)
    ari, ari_std = column("ari"), column("ari", np.std)
    left.plot(budgets, ari, "o-", label="ARI vs exact minimal (mean)")
    left.fill_between(budgets, np.clip(ari - ari_std, 0, 1), np.clip(ari + ari_std, 0, 1), alpha=0.2)
    left.plot(budgets, column("exact"), "s--", label="share of runs: exact partition")
    left.plot(budgets, column("optimal_from_every_start"), "^:", label="share of runs: optimal from every start")
    left.set(xlabel="uniform random steps", ylim=(0, 1.05), title="Learned vs exact partition")
    left.legend(fontsize=8, loc="lower right")
    right.plot(budgets, column("num_blocks"), "o-", label="learned blocks")
    right.plot(budgets, column("minimal_blocks"), "k--", label="minimal blocks")
    right.plot(budgets, column("unseen_pairs"), "s:", label="unseen state-action pairs")
    right.set(xlabel="uniform random steps", title="Blocks and coverage (mean over runs)")
    right.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, bbox_inches="tight")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, nargs="+", default=[3000, 5000, 7500, 10000, 15000])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--classifier", choices=sorted(CLASSIFIERS), default="tree")
    parser.add_argument("--ta", type=int, default=0, help="block size threshold T_a (the paper: 0 for blocks world)")
    parser.add_argument(
        "--failure-probability",
        type=float,
        default=0.0,
        help="probability that a move fails and is a no-op (Wolfe & Barto: 0.2; the paper: 0)",
    )
    parser.add_argument(
        "--split", choices=["exact", "test"], default="exact", help="OPI split rule (test: for stochastic dynamics)"
    )
    parser.add_argument("--alpha", type=float, default=1e-6, help="level of the split test (--split test)")
    parser.add_argument("--out", type=Path, default=Path("results/blocks-world-budget/blocks_world_budget"))
    args = parser.parse_args(argv)
    if min(args.steps) < 1:
        parser.error(f"--steps must be >= 1, got {min(args.steps)}")
    if args.ta < 0:
        parser.error(f"--ta must be >= 0, got {args.ta}")
    if not 0.0 <= args.failure_probability < 1.0:
        parser.error(f"--failure-probability must be in [0, 1), got {args.failure_probability}")
    if not 0.0 < args.alpha < 1.0:
        parser.error(f"--alpha must be in (0, 1), got {args.alpha}")

    jobs = [(p, h, s, seed) for s in args.steps for seed in args.seeds for p, h in TASKS]
    rows = [
        run_one(p, h, s, seed, args.classifier, args.ta, args.failure_probability, args.split, args.alpha)
        for p, h, s, seed in progress_bar(jobs, desc="tasks")
    ]
    setting = ""
    if args.failure_probability > 0 or args.split != "exact":
        setting = f", failure probability {args.failure_probability:g}, split {args.split}"
        setting += f" (alpha {args.alpha:g})" if args.split == "test" else ""
    write_outputs(
        rows,
        args.out,
        f"Blocks world, 12 tasks x seeds {args.seeds}, classifier {args.classifier}, "
        f"T_a {args.ta}, cap 100{setting} (`scripts/blocks_world_budget.py`)",
    )
    return 0


def write_outputs(rows: list[dict[str, float]], out: Path, title: str) -> None:
    """``<out>.csv`` (one row per run), ``<out>.md`` (the summary under ``title``) and ``<out>.png``."""
    out.parent.mkdir(parents=True, exist_ok=True)
    with out.with_suffix(".csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    table = summarise(rows)
    out.with_suffix(".md").write_text(f"{title}:\n\n{table}")
    plot(rows, out.with_suffix(".png"))
    print(table, end="")
    print(f"wrote {out.with_suffix('.md')}, .csv and .png")


if __name__ == "__main__":
    raise SystemExit(main())
