"""Decision-tree State Projection throughput on blocks world (prints a markdown table).

``predict_all_actions`` scores every action of a batch of states; it is compared with
scikit-learn's bare ``predict_proba`` on the same ``n * 16`` feature rows. The tabular
classifier scores each distinct state once, so the dataset's repeated states (random
experience revisits the 56-60 blocks-world states constantly) are cheaper than distinct ones.

The last lines time a large partition: Taxi-v4 (404 reachable states x 6 actions, 753
minimal state-action blocks) from ``--taxi-steps`` random transitions: State Projection of
every next state with a tree trained on the exact 753-block labels, and OPI with the tree and a
1 000-block cap recovering that partition from scratch; then one split round (Algorithm 4) of
10^5 synthetic transitions over 1 000 blocks and 1 000 state blocks.

Run: ``.venv/bin/python bench/bench_opi.py [--steps 20000] [--repeats 3] [--taxi-steps 100000]``
(with ``PYTHONPATH`` at another tree's ``src``, the same cases time that tree's OPI).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import gymnasium as gym
import numpy as np

from opi_runner.classifiers import DecisionTreeBlockClassifier
from opi_runner.envs.blocks_world import BlocksWorldEnv
from opi_runner.envs.exact_model import from_toy_text
from opi_runner.experience import collect_random
from opi_runner.homomorphism import minimal_partition, score_partition, store_pair_labels
from opi_runner.opi import OPIConfig, _split_round, online_partition_iteration, project_states


def best_of(repeats: int, fn: Callable[[], object]) -> float:
    """Fastest of ``repeats`` runs, in seconds."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000, help="random transitions (the OPI dataset size)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--taxi-steps", type=int, default=100_000, help="random Taxi transitions (0: skip Taxi)")
    args = parser.parse_args()

    env = BlocksWorldEnv(goal_position=1, goal_height=1)
    store = collect_random(env, args.steps, seed=0)
    model = env.exact_model()
    labels = store_pair_labels(store, model, minimal_partition(model))
    num_blocks = int(labels.max()) + 1
    clf = DecisionTreeBlockClassifier(16)
    clf.fit(store.observations, store.actions, labels, num_blocks, seed=0)
    tree = clf.sklearn_model()

    states = store.next_observations
    distinct = np.unique(states, axis=0)
    n, a = len(states), clf.num_actions

    def rows(batch: np.ndarray) -> np.ndarray:
        feats = clf.state_features(batch)
        return np.concatenate(
            [np.repeat(feats, a, axis=0), np.tile(np.eye(a, dtype=np.float32), (len(batch), 1))], axis=1
        )

    all_rows = rows(states)
    cases = [
        ("sklearn predict_proba, n*16 rows, one call", lambda: tree.predict_proba(all_rows)),
        ("predict_all_actions, dataset states, one call", lambda: clf.predict_all_actions(states)),
        ("predict_all_actions, 256-state batches", lambda: project_states(clf, states, num_blocks, 0.0, 256)),
        (
            "predict_all_actions, one state per call (acting)",
            lambda: [clf.predict_all_actions(states[i : i + 1]) for i in range(1000)],
        ),
    ]
    print(
        f"blocks world, {n} states x {a} actions, tree with {tree.get_n_leaves()} leaves, {len(distinct)} distinct states\n"
    )
    print("| case | states | seconds | states/s | (s,a) rows/s |")
    print("|---|---|---|---|---|")
    for name, fn in cases:
        count = 1000 if "one state" in name else n
        seconds = best_of(args.repeats, fn)
        print(f"| {name} | {count} | {seconds:.4f} | {count / seconds:,.0f} | {count * a / seconds:,.0f} |")

    start = time.perf_counter()
    result = online_partition_iteration(
        store, lambda: DecisionTreeBlockClassifier(16), OPIConfig(max_blocks=100, projection_batch_size=4096), seed=0
    )
    seconds = time.perf_counter() - start
    print(
        f"\nfull OPI on the {n} transitions: {result.num_blocks} blocks, {len(result.trace)} classifier fits, "
        f"{seconds:.2f} s ({seconds / len(result.trace):.3f} s per iteration)"
    )
    if args.taxi_steps > 0:
        bench_taxi(args.taxi_steps, args.repeats)
    bench_split_round(args.repeats)


def bench_taxi(steps: int, repeats: int) -> None:
    """A ~1 000-block partition of ~10^5 transitions: projection, and OPI from scratch."""
    env = gym.make("Taxi-v4")
    store = collect_random(env, steps, seed=0)
    model = from_toy_text(env)
    labels = store_pair_labels(store, model, minimal_partition(model))
    num_blocks = int(labels.max()) + 1

    def make() -> DecisionTreeBlockClassifier:
        return DecisionTreeBlockClassifier(6, observation_space=env.observation_space)

    clf = make()
    fit = best_of(repeats, lambda: clf.fit(store.observations, store.actions, labels, num_blocks, seed=0))
    project = best_of(repeats, lambda: project_states(clf, store.next_observations, num_blocks, 0.0, 4096))
    print(
        f"\nTaxi-v4, {len(store)} transitions, {len(np.unique(labels))} exact blocks: tree fit {fit:.3f} s, "
        f"State Projection of every next state {project:.3f} s ({len(store) / project:,.0f} states/s)"
    )
    start = time.perf_counter()
    config = OPIConfig(max_blocks=1000, max_iterations=300, projection_batch_size=4096)
    result = online_partition_iteration(store, make, config, seed=0)
    seconds = time.perf_counter() - start
    scores = score_partition(result.block_labels, labels)
    print(
        f"OPI with the tree, cap 1000: {result.num_blocks} blocks (exact on the visited pairs: "
        f"{scores['reference_blocks']}, ARI {scores['ari']:.3f}), {len(result.trace)} classifier fits, "
        f"{seconds:.2f} s ({seconds / len(result.trace):.3f} s per iteration)"
    )


def bench_split_round(repeats: int, n: int = 100_000, num_blocks: int = 1_000, num_keys: int = 1_000) -> None:
    """One split round over ``num_blocks`` blocks whose transitions reach a few state blocks each."""
    rng = np.random.default_rng(0)
    labels = rng.integers(num_blocks, size=n)
    next_keys = (labels * 7 + rng.integers(4, size=n)) % num_keys
    counted = np.ones(n, dtype=bool)
    seconds = best_of(repeats, lambda: _split_round(labels, num_blocks, next_keys, num_keys, counted, 0, 10**6))
    _, after = _split_round(labels, num_blocks, next_keys, num_keys, counted, 0, 10**6)
    print(
        f"split round, {n} transitions, {num_blocks} blocks x {num_keys} state blocks -> {after} blocks: "
        f"{seconds:.4f} s"
    )


if __name__ == "__main__":
    main()
