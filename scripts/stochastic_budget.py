"""How much random experience OPI needs on slippery FrozenLake: learned vs exact minimal partition.

The FrozenLake half of the stochastic budget study (the blocks-world half is
``scripts/blocks_world_budget.py --failure-probability 0.2 --split test``, whose collection,
scoring and planning this script reuses): for every map, budget of uniform random steps and
seed, collect -> Online Partition Iteration with a decision tree (cap 400) and the split test
(or the paper's rule with ``--split exact``) -> score against the exact stochastic minimal
partition on the visited pairs -> the exact expected return of the quotient MDP's policy from
the start state within the env's time limit (100 steps on 4x4, 200 on 8x8), against the exact
optimum over the same limit. The columns are those of ``blocks_world_budget.py``.

Usage::

    .venv/bin/python scripts/stochastic_budget.py --maps 4x4 8x8 --steps 20000 50000 --seeds 0 1 2 3 4
"""

from __future__ import annotations

import argparse
import functools
import sys
from pathlib import Path

import gymnasium as gym

sys.path.insert(0, str(Path(__file__).resolve().parent))
import blocks_world_budget as budget  # noqa: E402  (the shared study code)

from opi_runner.classifiers import DecisionTreeBlockClassifier  # noqa: E402
from opi_runner.envs.exact_model import from_toy_text  # noqa: E402
from opi_runner.homomorphism import minimal_partition  # noqa: E402
from opi_runner.opi import OPIConfig  # noqa: E402
from opi_runner.progress import progress_bar  # noqa: E402

MAPS = ("4x4", "8x8")


@functools.cache
def frozen_lake_case(map_name: str) -> budget.Case:
    """Slippery FrozenLake on one of Gymnasium's maps (exact model and optimum once per map)."""

    def make_env() -> gym.Env:
        return gym.make("FrozenLake-v1", map_name=map_name, is_slippery=True)

    env = make_env()
    horizon = int(env.spec.max_episode_steps)
    model = from_toy_text(env)
    optimal = model.optimal_values(tol=0, max_iter=horizon)
    return budget.Case(make_env, model, minimal_partition(model), optimal, horizon, {"map": map_name})


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--maps", nargs="+", choices=MAPS, default=list(MAPS))
    parser.add_argument("--steps", type=int, nargs="+", default=[20000, 50000])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--split", choices=["exact", "test"], default="test")
    parser.add_argument("--alpha", type=float, default=1e-6, help="level of the split test")
    parser.add_argument("--max-blocks", type=int, default=400, help="OPI's block cap")
    parser.add_argument("--out", type=Path, default=Path("results/frozen-lake-budget/frozen_lake_budget"))
    args = parser.parse_args(argv)
    if min(args.steps) < 1:
        parser.error(f"--steps must be >= 1, got {min(args.steps)}")
    if not 0.0 < args.alpha < 1.0:
        parser.error(f"--alpha must be in (0, 1), got {args.alpha}")
    if args.max_blocks < 2:
        parser.error(f"--max-blocks must be >= 2, got {args.max_blocks}")

    config = OPIConfig(max_blocks=args.max_blocks, projection_batch_size=4096, split=args.split, alpha=args.alpha)
    jobs = [(m, s, seed) for m in args.maps for s in args.steps for seed in args.seeds]
    rows = []
    for map_name, steps, seed in progress_bar(jobs, desc="runs"):
        case = frozen_lake_case(map_name)
        space = case.make_env().observation_space

        def make(space: gym.Space = space) -> DecisionTreeBlockClassifier:
            return DecisionTreeBlockClassifier(4, observation_space=space)

        rows.append(budget.run_case(case, steps, seed, make, config))
    for map_name in args.maps:
        out = args.out.with_name(f"{args.out.name}_{map_name}")
        title = (
            f"FrozenLake {map_name} slippery, seeds {args.seeds}, classifier tree, cap {args.max_blocks}, "
            f"split {args.split}"
            + (f" (alpha {args.alpha:g})" if args.split == "test" else "")
            + " (`scripts/stochastic_budget.py`)"
        )
        budget.write_outputs([row for row in rows if row["map"] == map_name], out, title)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
