"""Exact minimal partition of a known MDP and the scores of learned partitions."""

from __future__ import annotations

from fractions import Fraction

import gymnasium as gym
import numpy as np
import pytest

from opi_runner.envs.blocks_world import blocks_world_exact_model
from opi_runner.envs.exact_model import ExactModel, from_toy_text, stochastic_model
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


# ----------------------------------------------------------------------------- stochastic MDPs
def stochastic(outcomes: list, start: int = 0) -> ExactModel:
    """A model from per-state lists of ``(probability, next state, reward)`` per action
    (``None``: terminal); observations are the state indices."""
    num_actions = max(len(rows) for rows in outcomes if rows is not None)
    return stochastic_model(np.arange(len(outcomes)), outcomes, num_actions, [start])


def groups_of(partition, model: ExactModel) -> set[frozenset]:
    """The pair partition as a set of sets of ``(state, action)`` (independent of ids)."""
    out: dict[int, set] = {}
    for s in np.flatnonzero(~model.terminal):
        for a in range(model.num_actions):
            out.setdefault(int(partition.pair_blocks[s, a]), set()).add((int(s), a))
    return {frozenset(v) for v in out.values()}


def test_stochastic_symmetric_states_are_merged():
    """States 0 and 1 are mirror images, 2 differs, 3 is the goal (terminal).

    * ``(0, a)``, ``(1, a)``: goal with reward 1 w.p. 1/2, else stay (reward 0).
    * ``(2, a)``: goal with reward 1 w.p. 1/4, else stay.
    * ``(0, b)``, ``(1, b)``: to 2 (reward 0).
    * ``(2, b)``: to 0 w.p. 1/3, to 1 w.p. 2/3 (reward 0).

    By hand: {0, 1} is one state block (same actions, same outcomes up to the swap). Then
    ``(0, a) ~ (1, a)`` (1/2 goal, 1/2 back into {0, 1}), ``(0, b) ~ (1, b)`` (into {2} w.p. 1),
    ``(2, a)`` alone (1/4 goal), ``(2, b)`` alone (into {0, 1} w.p. 1/3 + 2/3 = 1, and
    ``(0, b)`` goes into {2}): 4 pair blocks, 3 state blocks ({0, 1}, {2}, goal).
    """
    model = stochastic(
        [
            [[(0.5, 3, 1.0), (0.5, 0, 0.0)], [(1.0, 2, 0.0)]],
            [[(0.5, 3, 1.0), (0.5, 1, 0.0)], [(1.0, 2, 0.0)]],
            [[(0.25, 3, 1.0), (0.75, 2, 0.0)], [(1 / 3, 0, 0.0), (2 / 3, 1, 0.0)]],
            None,
        ]
    )
    partition = minimal_partition(model)
    assert groups_of(partition, model) == {
        frozenset({(0, 0), (1, 0)}),
        frozenset({(0, 1), (1, 1)}),
        frozenset({(2, 0)}),
        frozenset({(2, 1)}),
    }
    assert partition.num_state_blocks == 3
    assert partition.state_blocks[0] == partition.state_blocks[1] != partition.state_blocks[2]
    np.testing.assert_allclose(sorted(partition.block_rewards), [0.0, 0.0, 0.25, 0.5])


def test_stochastic_probabilities_compared_with_a_tolerance():
    """One action. 0: goal w.p. 0.7 (reward 1), else 1 w.p. 0.1 or 2 w.p. 0.2; 1: goal w.p.
    0.7, else 1 w.p. 0.3; 2: goal w.p. 0.7, else 0 w.p. 0.3; 3: goal w.p. 0.6, else 3.

    By hand: 0, 1 and 2 all reach the goal w.p. 0.7 and {0, 1, 2} w.p. 0.3 (0.1 + 0.2 is
    0.30000000000000004 in floats: equal within the tolerance), so they form one block; 3
    reaches the goal w.p. 0.6 only: 2 pair blocks, 3 state blocks.
    """
    model = stochastic(
        [
            [[(0.7, 4, 1.0), (0.1, 1, 0.0), (0.2, 2, 0.0)]],
            [[(0.7, 4, 1.0), (0.3, 1, 0.0)]],
            [[(0.7, 4, 1.0), (0.3, 0, 0.0)]],
            [[(0.6, 4, 1.0), (0.4, 3, 0.0)]],
            None,
        ]
    )
    partition = minimal_partition(model)
    assert groups_of(partition, model) == {frozenset({(0, 0), (1, 0), (2, 0)}), frozenset({(3, 0)})}
    assert partition.num_state_blocks == 3


def test_stochastic_rewards_are_compared_per_outcome():
    """0: goal with reward 2 w.p. 1/2, reward 0 w.p. 1/2; 1: goal with reward 1 w.p. 1.

    The expected rewards agree (1), but the outcome distributions (reward, block) differ, and
    OPI observes outcomes: 2 pair blocks; both states are one step from the goal, yet they are
    different abstract states (their only actions differ).
    """
    model = stochastic([[[(0.5, 2, 2.0), (0.5, 2, 0.0)]], [[(1.0, 2, 1.0)]], None])
    partition = minimal_partition(model)
    assert partition.num_blocks == 2 and partition.num_state_blocks == 3
    np.testing.assert_allclose(partition.block_rewards, [1.0, 1.0])


def test_failure_probability_zero_is_the_deterministic_partition():
    """``with_failures(p=0)`` and a stochastic model with merged single outcomes both give the
    deterministic partition, labels included."""
    model = blocks_world_exact_model(1, 1)
    assert blocks_world_exact_model(1, 1, failure_probability=0.0).is_deterministic
    noisy_free = stochastic_model(
        model.observations,
        [
            None
            if model.terminal[s]
            else [
                [(0.5, int(t), float(r)), (0.5, int(t), float(r))] for t, r in zip(model.next_state[s], model.reward[s])
            ]
            for s in range(model.num_states)
        ],
        model.num_actions,
        model.start_states,
    )
    a, b = minimal_partition(model), minimal_partition(noisy_free)
    np.testing.assert_array_equal(a.pair_blocks, b.pair_blocks)
    np.testing.assert_array_equal(a.state_blocks, b.state_blocks)


def reference_stochastic_partition(model: ExactModel) -> np.ndarray:
    """Independent reference in plain Python with exact fractions: refine pair classes by
    their {(reward, state class): probability} until stable; returns the class of each live
    pair (row-major over live states and actions)."""
    live = np.flatnonzero(~model.terminal)
    nxt, rew, prob = model.outcome_states, model.outcome_rewards, model.outcome_probabilities
    pairs = [(int(s), a) for s in live for a in range(model.num_actions)]

    def distribution(s: int, a: int, state_class: dict[int, object]) -> frozenset:
        total: dict[tuple, Fraction] = {}
        for t, r, p in zip(nxt[s, a], rew[s, a], prob[s, a]):
            if t >= 0 and p > 0:
                key = (float(r), state_class[int(t)])
                total[key] = total.get(key, Fraction(0)) + Fraction(float(p)).limit_denominator(10_000)
        return frozenset(total.items())

    pair_class = {pair: 0 for pair in pairs}
    while True:
        state_class = {
            s: ("goal",) if model.terminal[s] else tuple(sorted({pair_class[s, a] for a in range(model.num_actions)}))
            for s in range(model.num_states)
        }
        signature = {pair: (pair_class[pair], distribution(*pair, state_class)) for pair in pairs}
        ids: dict = {}
        new = {pair: ids.setdefault(signature[pair], len(ids)) for pair in pairs}
        if len(ids) == len(set(pair_class.values())):
            return np.array([new[pair] for pair in pairs])
        pair_class = new


@pytest.mark.parametrize(
    "make",
    [
        lambda: from_toy_text(gym.make("FrozenLake-v1", is_slippery=True)),
        lambda: grid_pucks_exact_model(3, 2, failure_probability=0.2),
        lambda: blocks_world_exact_model(1, 2, failure_probability=0.2),
    ],
    ids=["frozen_lake_slippery_4x4", "grid_pucks_3x3_failure", "blocks_1_2_failure"],
)
def test_stochastic_minimal_partition_matches_the_exact_fraction_reference(make):
    model = make()
    partition = minimal_partition(model)
    live = ~model.terminal
    blocks = partition.pair_blocks[live].reshape(-1)
    reference = reference_stochastic_partition(model)
    np.testing.assert_array_equal(blocks[:, None] == blocks[None, :], reference[:, None] == reference[None, :])
    assert np.all(partition.state_blocks[model.terminal] == partition.goal_state_block)


def test_frozen_lake_slippery_4x4_partition():
    """Slippery 4x4: 11 live states x 4 actions (4 holes and the goal are terminal); each action
    moves in its direction or either perpendicular one w.p. 1/3 (left 0, down 1, right 2, up 3).

    In the start corner (state 0, walls up and left): down goes to {0, 4, 1} and right to
    {4, 1, 0}, 1/3 each: the same distribution, one block. Left stays w.p. 2/3 and goes to 4
    w.p. 1/3; up stays w.p. 2/3 and goes to 1: the same block only if states 4 and 1 are
    equivalent, which they are not (their neighbourhoods differ), so 3 blocks in state 0.
    The state blocks are those of the deterministic lake (12: every live state its own, plus
    the goal block), since slipping does not make two states alike here.
    """
    model = from_toy_text(gym.make("FrozenLake-v1", is_slippery=True))
    partition = minimal_partition(model)
    deterministic = minimal_partition(from_toy_text(gym.make("FrozenLake-v1", is_slippery=False)))
    assert int((~model.terminal).sum()) == 11
    assert partition.num_state_blocks == deterministic.num_state_blocks == 12
    row = partition.pair_blocks[0]
    assert row[1] == row[2] and len({row[0], row[1], row[3]}) == 3
    assert partition.state_blocks[4] != partition.state_blocks[1]
    assert partition.num_blocks == len(np.unique(reference_stochastic_partition(model)))
