"""End to end with tabular classifiers: random experience -> OPI -> quotient MDP -> acting.

Learned partitions are compared with the exact minimal partition restricted to the visited
state-action pairs: OPI's blocks only ever hold visited pairs, so "the same number of blocks"
means the learned block count equals the number of distinct exact blocks among the pairs of
the dataset's transitions (ARI 1 on those transitions implies it; with ARI >= 0.99 it is a
separate check).

Experience budgets: OPI projects every next state over *all* actions, so a next state with
an action never tried gets that action's block guessed by the classifier. A wrong guess gives
the state a phantom key, which splits the blocks leading to it; in blocks world the no-op
self-loops then carry every split to the neighbours, and with 3000 random steps (20-70 of
the 800-944 pairs unseen) OPI ends with one block per state whatever T_a is (ARI ~0.37).
The budgets below visit (nearly) every pair: blocks world uses the paper's 15 000 steps per
task, the grid pucks world 20 000 random steps (at 3000 it hits the 10-block cap).
``make blocks-world-budget`` (scripts/blocks_world_budget.py) measures blocks world at 3000 to
15 000 steps: 0 of 60 task-seeds exact at 3000, 60 of 60 from 10 000.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from opi_runner.classifiers import DecisionTreeBlockClassifier, NearestNeighbourBlockClassifier
from opi_runner.envs.blocks_world import BlocksWorldEnv
from opi_runner.envs.exact_model import from_toy_text
from opi_runner.envs.grid_pucks import GridPucksEnv
from opi_runner.experience import collect_random
from opi_runner.homomorphism import minimal_partition, score_partition, store_pair_labels
from opi_runner.opi import OPIConfig, online_partition_iteration
from opi_runner.quotient import QuotientMDP, QuotientPolicy, evaluate

BATCH = 4096  # tabular classifiers have no memory limit on a projection batch


def test_grid_pucks_finds_figure_1():
    env = GridPucksEnv(num_cells=4, num_pucks=2)
    store = collect_random(env, 20_000, seed=0)
    result = online_partition_iteration(
        store, lambda: DecisionTreeBlockClassifier(16), OPIConfig(projection_batch_size=BATCH), seed=0
    )
    quotient = QuotientMDP.from_partition(result)
    # Figure 1: pucks apart, puck in hand, goal; 4 abstract actions over 3 blocks.
    assert quotient.num_states == 3 and quotient.goal_state >= 0
    assert quotient.num_blocks == 3 and quotient.num_abstract_actions == 4
    model = env.exact_model()
    scores = score_partition(result.block_labels, store_pair_labels(store, model, minimal_partition(model)))
    assert scores["ari"] == 1.0
    evaluation = evaluate(env, QuotientPolicy(quotient, result.classifier, rng=0), episodes=50, seed=1)
    assert evaluation.success_rate == 1.0 and evaluation.mean_reward == 10.0


@pytest.mark.parametrize("goal_height", [0, 1, 2])
@pytest.mark.parametrize("goal_position", [0, 1, 2, 3])
def test_blocks_world_matches_exact_partition_and_plans_optimally(goal_position, goal_height):
    env = BlocksWorldEnv(goal_position=goal_position, goal_height=goal_height)
    store = collect_random(env, 15_000, seed=goal_position * 3 + goal_height)
    config = OPIConfig(ta=0, max_blocks=100, projection_batch_size=BATCH)
    result = online_partition_iteration(store, lambda: DecisionTreeBlockClassifier(16), config, seed=0)
    assert result.converged

    model = env.exact_model()
    reference = store_pair_labels(store, model, minimal_partition(model))
    scores = score_partition(result.block_labels, reference)
    assert scores["ari"] >= 0.99
    assert result.num_blocks == scores["reference_blocks"]

    # Planning in the quotient is optimal from every start state.
    quotient = QuotientMDP.from_partition(result)
    policy = QuotientPolicy(quotient, result.classifier, rng=0)
    starts = model.start_states
    evaluation = evaluate(
        env,
        policy,
        episodes=len(starts),
        seed=0,
        start_states=list(model.observations[starts]),
        start_key="observation",
    )
    np.testing.assert_allclose(evaluation.episode_rewards, model.optimal_values()[starts])
    assert evaluation.success_rate == 1.0


@pytest.mark.parametrize("make", [DecisionTreeBlockClassifier, NearestNeighbourBlockClassifier])
def test_frozen_lake_matches_exact_partition(make):
    env = gym.make("FrozenLake-v1", is_slippery=False)
    store = collect_random(env, 3000, seed=0)
    result = online_partition_iteration(
        store, lambda: make(4, observation_space=env.observation_space), OPIConfig(max_blocks=100), seed=0
    )
    model = from_toy_text(env)
    scores = score_partition(result.block_labels, store_pair_labels(store, model, minimal_partition(model)))
    assert scores["ari"] == 1.0 and scores["num_blocks"] == scores["reference_blocks"]
    evaluation = evaluate(env, QuotientPolicy(QuotientMDP.from_partition(result), result.classifier, rng=0), 10, seed=0)
    assert evaluation.success_rate == 1.0
    assert np.all(evaluation.episode_lengths == 6)  # the shortest route
