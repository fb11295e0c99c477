"""Exact minimal partition of a known MDP and the scores of learned partitions."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from opi_runner.envs.blocks_world import blocks_world_exact_model
from opi_runner.envs.exact_model import ExactModel, from_toy_text
from opi_runner.envs.grid_pucks import grid_pucks_exact_model
from opi_runner.experience import collect_random
from opi_runner.homomorphism import minimal_partition, score_partition, store_pair_indices, store_pair_labels


def greatest_equivalence(model: ExactModel) -> np.ndarray:
    """Independent reference: the greatest relation E on live pairs with equal rewards whose
    next states are equivalent, two states being equivalent when both are terminal or every
    pair of each has an E-related pair in the other (a fixed point over a P x P matrix)."""
    live = np.flatnonzero(~model.terminal)
    n_live, a = len(live), model.num_actions
    reward = model.reward[live].reshape(-1)
    nxt = model.next_state[live].reshape(-1)
    position = np.full(model.num_states, -1)
    position[live] = np.arange(n_live)
    relation = reward[:, None] == reward[None, :]
    while True:
        forward = relation.reshape(n_live, a, n_live, a).any(axis=3).all(axis=1)
        live_equiv = forward & forward.T
        state_equiv = np.zeros((model.num_states, model.num_states), dtype=bool)
        state_equiv[np.ix_(live, live)] = live_equiv
        state_equiv[np.ix_(model.terminal, model.terminal)] = True
        new = relation & state_equiv[nxt[:, None], nxt[None, :]]
        if np.array_equal(new, relation):
            return relation
        relation = new


MODELS = {
    "frozen_lake": lambda: from_toy_text(gym.make("FrozenLake-v1", is_slippery=False)),
    "grid_pucks_2": lambda: grid_pucks_exact_model(4, 2),
    "blocks_0_0": lambda: blocks_world_exact_model(0, 0),
    "blocks_2_1": lambda: blocks_world_exact_model(2, 1),
    "blocks_3_2": lambda: blocks_world_exact_model(3, 2),
}


@pytest.mark.parametrize("name", sorted(MODELS))
def test_minimal_partition_is_the_coarsest_stable_one(name):
    model = MODELS[name]()
    partition = minimal_partition(model)
    live = ~model.terminal
    blocks = partition.pair_blocks[live].reshape(-1)
    np.testing.assert_array_equal(blocks[:, None] == blocks[None, :], greatest_equivalence(model))
    # Reward respecting, and SSP: a block's pairs lead to one state block.
    reward = model.reward[live].reshape(-1)
    nxt = partition.state_blocks[model.next_state[live].reshape(-1)]
    for b in range(partition.num_blocks):
        assert np.all(reward[blocks == b] == partition.block_rewards[b])
        assert len(np.unique(nxt[blocks == b])) == 1
    # Terminal states: no pairs, one goal state block of their own.
    assert np.all(partition.pair_blocks[model.terminal] == -1)
    assert np.all(partition.state_blocks[model.terminal] == partition.goal_state_block)
    assert np.all(partition.state_blocks[live] != partition.goal_state_block)
    assert partition.num_state_blocks == len(np.unique(partition.state_blocks))


def test_grid_pucks_figure_1():
    # Figure 1: 3 abstract states (pucks apart, puck in hand, goal) and 3 state-action blocks.
    partition = minimal_partition(grid_pucks_exact_model(4, 2))
    assert partition.num_state_blocks == 3 and partition.num_blocks == 3
    assert sorted(partition.block_rewards) == [0.0, 0.0, 10.0]


def test_store_pair_labels():
    env = gym.make("FrozenLake-v1", is_slippery=False)
    model = from_toy_text(env)
    partition = minimal_partition(model)
    store = collect_random(env, 100, seed=0)
    states, actions = store_pair_indices(store, model)
    np.testing.assert_array_equal(states, store.observations)  # FrozenLake states are their index
    np.testing.assert_array_equal(store_pair_labels(store, model, partition), partition.pair_blocks[states, actions])


def test_score_partition():
    reference = np.array([0, 0, 1, 1, 2, 2])
    same = score_partition(np.array([5, 5, 3, 3, 9, 9]), reference)  # ids do not matter
    assert same == {"num_blocks": 3, "reference_blocks": 3, "ari": 1.0, "nmi": pytest.approx(1.0), "purity": 1.0}
    coarse = score_partition(np.array([0, 0, 0, 0, 1, 1]), reference)
    assert coarse["num_blocks"] == 2 and coarse["purity"] == pytest.approx(4 / 6)
    assert coarse["ari"] < 1.0
    fine = score_partition(np.arange(6), reference)
    assert fine["purity"] == 1.0 and fine["ari"] < 1.0
    with pytest.raises(ValueError, match="6 predicted labels but 5"):
        score_partition(np.arange(6), reference[:5])
    with pytest.raises(ValueError, match="no items"):
        score_partition(np.array([]), np.array([]))
