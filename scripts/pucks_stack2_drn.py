"""Acceptance check: OPI with the DRN classifier on 2-puck stacking at a reduced image size, on CPU.

collect -> Online Partition Iteration (DRN) -> quotient MDP -> plan for 50 episodes, then score
the learned partition against the ground truth. Passes when the mean episode reward of planning
is >= 9 (of 10).

Experience: random pixel actions rarely reach the goal, so the collector mixes in actions
that change the state: with probability ``--p-success`` an action drawn uniformly from the
env's ``successful_action_mask()``, else uniform over all pixels.

Two ground truths are scored (ARI, NMI, purity of the learned blocks):

* ``labels``: the env's hand-coded labelling ("do nothing", "pick a ground puck", "place on the
  ground", "place on a stack of height 1"), as the reference scores it.
* ``minimal``: the coarsest reward-respecting SSP partition of 2-puck stacking, which is what OPI
  converges to: every hand-empty state has the same blocks, so do every hand-full state, hence a
  pair's block is fixed by its next state being hand-empty, hand-full or the goal
  ("do nothing with an empty hand" joins "place on the ground", "pick" joins "do nothing with a
  full hand"). It has 3 blocks where ``labels`` has 4.

Each is scored on the dataset's transitions (OPI's block labels) and on every pixel action of
fresh states (the final classifier's predictions, i.e. what State Projection sees).

Thresholds: with 2 pucks the projection's typical error is a hand-full state whose key misses
the small "place on the puck" block (no pixel of it predicted with confidence >= T_c), not a
phantom block; the transitions into such states land in the wrong block, and the next
iteration splits them off when they are more than T_a. So T_c = 0.9 (not 0.99) and T_a = 100.
With T_c = 0.95, T_a = 50, seed 1 split phantom blocks up to the cap of 10 (mean reward 7.8).

Usage::

    .venv/bin/python scripts/pucks_stack2_drn.py --size 56 --steps 5000 --drn-steps 300 --seed 0
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import opi_runner  # noqa: F401  (registers the opi/ envs)
from opi_runner.classifiers.drn import DRNBlockClassifier
from opi_runner.experience import collect_random
from opi_runner.homomorphism import score_partition
from opi_runner.opi import OPIConfig, online_partition_iteration
from opi_runner.quotient import QuotientMDP, QuotientPolicy, evaluate
from opi_runner.viz import plot_pucks_partition, plot_quotient_graph

ENV_ID = "opi/PucksStack2-v0"
CELL_SIZE = 28


def mixed_policy(env: gym.Env, p_success: float):
    """``policy(obs, rng)``: with probability ``p_success`` a uniformly random state-changing
    action, else a uniformly random pixel."""
    base = env.unwrapped
    num_actions = int(env.action_space.n)

    def policy(obs, rng: np.random.Generator) -> int:
        if rng.random() < p_success:
            succeeding = np.flatnonzero(base.successful_action_mask())
            if succeeding.size:
                return int(rng.choice(succeeding))
        return int(rng.integers(num_actions))

    return policy


def minimal_labels(hand: np.ndarray, labels: np.ndarray, place_stack: int, do_nothing: int) -> np.ndarray:
    """Block of the coarsest partition of 2-puck stacking: 0 next state hand-empty, 1 hand-full, 2 goal.

    A pair's next hand state is its hand state flipped unless the action does nothing.
    """
    next_hand = np.where(labels == do_nothing, hand, 1 - hand)
    return np.where(labels == place_stack, 2, next_hand)


def fresh_states(env: gym.Env, count: int, seed: int) -> tuple[dict, list[np.ndarray]]:
    """``count`` states (half hand-empty starts, half right after a random pick) and the
    ground-truth label of every action in each."""
    base = env.unwrapped
    rng = np.random.default_rng(seed)
    images, hands, labels = [], [], []
    for i in range(count):
        obs, _ = env.reset(seed=seed + i)
        if i % 2:
            obs, *_ = env.step(int(rng.choice(np.flatnonzero(base.successful_action_mask()))))
        images.append(obs["image"])
        hands.append(int(obs["hand"]))
        labels.append(base.label_all_actions())
    return {"image": np.stack(images), "hand": np.array(hands, dtype=np.int64)}, labels


def block_names(block_labels: np.ndarray, labels: np.ndarray, hand: np.ndarray, names: tuple[str, ...]) -> list[str]:
    """Name each learned block by its ground-truth make-up in the dataset (shares >= 5%)."""
    out = []
    for block in range(int(block_labels.max()) + 1):
        member = block_labels == block
        parts = []
        for label in range(len(names)):
            for h in (0, 1):
                share = np.mean((labels[member] == label) & (hand[member] == h)) if member.any() else 0.0
                if share >= 0.05:
                    parts.append(f"{names[label]} [{'full' if h else 'empty'}] {share:.0%}")
        out.append(", ".join(parts) or "(empty)")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", type=int, default=56, help="image size in pixels, a multiple of 28 (paper 112)")
    parser.add_argument("--steps", type=int, default=5000, help="transitions to collect")
    parser.add_argument("--drn-steps", type=int, default=300, help="DRN training steps per OPI iteration (paper 1500)")
    parser.add_argument("--filters", type=int, default=16, help="DRN filter cap (paper 32)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("outputs/pucks_stack2_drn"))
    parser.add_argument("--p-success", type=float, default=0.5, help="share of state-changing exploration actions")
    parser.add_argument("--ta", type=int, default=100, help="block size threshold T_a")
    parser.add_argument("--tc", type=float, default=0.9, help="confidence threshold T_c")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--fresh-states", type=int, default=20, help="fresh states scored on every action")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--device", default="auto")
    args = parser.parse_args()
    if args.size < CELL_SIZE or args.size % CELL_SIZE:
        raise ValueError(f"--size must be a positive multiple of {CELL_SIZE}, got {args.size}")
    if not 0.0 <= args.p_success <= 1.0:
        raise ValueError(f"--p-success must be in [0, 1], got {args.p_success}")
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    env_kwargs = {"num_cells": args.size // CELL_SIZE, "cell_size": CELL_SIZE}
    print(f"{ENV_ID} {env_kwargs} size {args.size}, torch threads {torch.get_num_threads()}, seed {args.seed}")
    started = time.perf_counter()
    timings: dict[str, float] = {}

    # 1. experience
    env = gym.make(ENV_ID, **env_kwargs)
    names = env.unwrapped.label_names
    t = time.perf_counter()
    store = collect_random(env, args.steps, seed=args.seed, policy=mixed_policy(env, args.p_success))
    timings["collect"] = time.perf_counter() - t
    print(
        f"collected {len(store)} transitions in {timings['collect']:.1f} s: {int(store.terminated.sum())} goals, "
        f"labels {dict(zip(names, np.bincount(store.labels, minlength=len(names)).tolist()))}"
    )

    # 2. OPI with the DRN
    def make_classifier() -> DRNBlockClassifier:
        return DRNBlockClassifier(
            filters=args.filters, steps=args.drn_steps, eval_every=max(args.drn_steps // 3, 1), device=args.device
        )

    config = OPIConfig(ta=args.ta, tc=args.tc, max_blocks=10)
    t = time.perf_counter()
    result = online_partition_iteration(store, make_classifier, config, seed=args.seed)
    timings["opi"] = time.perf_counter() - t
    for entry in result.trace:
        print(
            f"  OPI iteration {entry['iteration']}: {entry['num_blocks']} blocks -> {entry['num_state_blocks']} state "
            f"blocks, +{entry['splits']} splits, val bacc {entry.get('val_balanced_accuracy', float('nan')):.4f}, "
            f"T {entry.get('temperature', float('nan')):.3f}, {entry['seconds']:.1f} s"
        )
    print(
        f"OPI: {result.num_blocks} blocks, {result.num_state_blocks} state blocks, {result.stop_reason}, "
        f"{timings['opi']:.1f} s"
    )

    # 3. quotient MDP and planning
    quotient = QuotientMDP.from_partition(result)
    policy = QuotientPolicy(quotient, result.classifier, tc=args.tc, rng=args.seed)
    eval_env = gym.make(ENV_ID, **env_kwargs)
    t = time.perf_counter()
    evaluation = evaluate(eval_env, policy, episodes=args.episodes, seed=args.seed + 10_000)
    timings["evaluate"] = time.perf_counter() - t
    print(
        f"planning: mean episode reward {evaluation.mean_reward:.2f} over {args.episodes} episodes, success rate "
        f"{evaluation.success_rate:.2f}, mean length {evaluation.episode_lengths.mean():.2f} ({timings['evaluate']:.1f} s)"
    )

    # 4. scores against the ground truth
    hand = store.observations["hand"].astype(np.int64)
    do_nothing, place_stack = names.index("do nothing"), names.index("place on a stack of height 1")
    minimal = minimal_labels(hand, store.labels, place_stack, do_nothing)
    scores = {
        "dataset_vs_labels": score_partition(result.block_labels, store.labels),
        "dataset_vs_minimal": score_partition(result.block_labels, minimal),
    }
    t = time.perf_counter()
    states, state_labels = fresh_states(eval_env, args.fresh_states, seed=args.seed + 20_000)
    predicted, confidence = result.classifier.predict_all_actions(states)
    truth = np.concatenate(state_labels)
    state_hand = np.repeat(states["hand"], predicted.shape[1])
    scores["all_actions_vs_labels"] = score_partition(predicted.reshape(-1), truth)
    scores["all_actions_vs_minimal"] = score_partition(
        predicted.reshape(-1), minimal_labels(state_hand, truth, place_stack, do_nothing)
    )
    timings["score"] = time.perf_counter() - t
    for name, score in scores.items():
        print(
            f"  {name:24s} blocks {score['num_blocks']} vs {score['reference_blocks']}: ARI {score['ari']:.4f} "
            f"NMI {score['nmi']:.4f} purity {score['purity']:.4f}"
        )

    # 5. pictures
    named = block_names(result.block_labels, store.labels, hand, names)
    for i, block in enumerate(named):
        print(f"  b{i} (reward {result.block_rewards[i]:g}): {block}")
    for i, tag in ((0, "empty"), (1, "full")):
        plot_pucks_partition(
            states["image"][i],
            int(states["hand"][i]),
            predicted[i],
            confidence[i],
            block_names=named,
            path=args.out / f"partition_hand_{tag}.png",
            num_blocks=result.num_blocks,
            title=f"stack 2, {args.size}x{args.size}: predicted blocks, hand {tag}",
        )
    plot_quotient_graph(quotient, args.out / "quotient.png", block_names=named)

    timings["total"] = time.perf_counter() - started
    passed = evaluation.mean_reward >= 9.0
    summary = {
        "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
        "mean_reward": evaluation.mean_reward,
        "success_rate": evaluation.success_rate,
        "num_blocks": result.num_blocks,
        "num_state_blocks": result.num_state_blocks,
        "stop_reason": result.stop_reason,
        "scores": scores,
        "trace": result.trace,
        "block_names": named,
        "timings_s": timings,
        "passed": passed,
    }
    (args.out / "results.json").write_text(json.dumps(summary, indent=2, default=float))
    print(f"pictures and results.json in {args.out}; wall time {timings['total']:.1f} s")
    print(f"ACCEPTANCE {'PASSED' if passed else 'FAILED'}: mean reward {evaluation.mean_reward:.2f} (needs >= 9)")


if __name__ == "__main__":
    main()
