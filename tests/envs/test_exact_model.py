"""``ExactModel`` and its adapter for Gymnasium toy-text envs (``from_toy_text``)."""

from __future__ import annotations

from collections import deque

import gymnasium as gym
import numpy as np
import pytest
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path

from opi_runner.envs.exact_model import ExactModel, from_toy_text


def _reachable(model: ExactModel) -> np.ndarray:
    """States reachable from the start states (terminal states are not left)."""
    seen = np.zeros(model.num_states, dtype=bool)
    seen[model.start_states] = True
    queue = deque(model.start_states.tolist())
    while queue:
        s = queue.popleft()
        for nxt in model.next_state[s]:
            if nxt >= 0 and not seen[nxt]:
                seen[nxt] = True
                queue.append(nxt)
    return seen


def _assert_matches_env(model: ExactModel, env_id: str, states: np.ndarray, **kwargs) -> None:
    """Step the toy-text env from each given non-terminal state with every action."""
    env = gym.make(env_id, **kwargs).unwrapped
    env.reset(seed=0)
    for s in states:
        if model.terminal[s]:
            continue
        for a in range(model.num_actions):
            env.s = int(s)
            obs, reward, terminated, _, _ = env.step(a)
            nxt = model.next_state[s, a]
            assert model.state_index(obs) == nxt
            assert reward == model.reward[s, a]
            assert terminated == model.terminal[nxt]


def test_frozen_lake_deterministic():
    env = gym.make("FrozenLake-v1", is_slippery=False)
    model = from_toy_text(env)
    desc = env.unwrapped.desc.ravel()
    assert model.num_states == 16 and model.num_actions == 4
    np.testing.assert_array_equal(np.flatnonzero(model.terminal), np.flatnonzero((desc == b"H") | (desc == b"G")))
    np.testing.assert_array_equal(model.start_states, np.flatnonzero(desc == b"S"))
    assert np.all(model.next_state[model.terminal] == -1)
    # Reward 1 exactly on the transitions into the goal.
    live = ~model.terminal
    goal = int(np.flatnonzero(desc == b"G")[0])
    np.testing.assert_array_equal(model.reward[live] == 1.0, model.next_state[live] == goal)
    _assert_matches_env(model, "FrozenLake-v1", np.arange(16), is_slippery=False)


def test_frozen_lake_optimal_values_match_bfs():
    """With reward 1 only at the goal, V*(s) = gamma**(d - 1) for d moves to the goal that
    avoid the holes (holes are terminal with reward 0)."""
    env = gym.make("FrozenLake-v1", is_slippery=False)
    model = from_toy_text(env)
    goal = int(np.flatnonzero(env.unwrapped.desc.ravel() == b"G")[0])
    live = np.flatnonzero(~model.terminal)
    rows, cols = [], []
    for s in live:
        for nxt in set(model.next_state[s].tolist()) - {s}:
            rows.append(s)
            cols.append(nxt)
    graph = csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(16, 16))
    dist = shortest_path(graph, unweighted=True, directed=True)[:, goal]
    values = model.optimal_values(gamma=0.9)
    expected = np.where(np.isfinite(dist), 0.9 ** (dist - 1), 0.0)
    np.testing.assert_allclose(values[live], expected[live], atol=1e-6)
    assert values[model.start_states[0]] == pytest.approx(0.9**5)  # 6 moves on the 4x4 map


def test_cliff_walking():
    env = gym.make("CliffWalking-v1")
    model = from_toy_text(env)
    assert model.num_states == 48 and model.num_actions == 4
    np.testing.assert_array_equal(np.flatnonzero(model.terminal), [47])  # only the goal; the cliff resets
    np.testing.assert_array_equal(model.start_states, [36])
    live = ~model.terminal
    assert set(np.unique(model.reward[live])) == {-1.0, -100.0}
    # Falling off (reward -100) sends the agent back to the start.
    np.testing.assert_array_equal(model.next_state[live][model.reward[live] == -100.0], 36)
    reachable = _reachable(model)
    _assert_matches_env(model, "CliffWalking-v1", np.flatnonzero(reachable))
    # Optimal return = minus the cheapest path cost, each move costing -reward.
    rows, cols, costs = [], [], []
    for s in np.flatnonzero(live):
        for a in range(4):
            rows.append(s)
            cols.append(model.next_state[s, a])
            costs.append(-model.reward[s, a])
    graph = csr_matrix((costs, (rows, cols)), shape=(48, 48))
    cost = shortest_path(graph, directed=True)[:, 47]
    values = model.optimal_values()
    np.testing.assert_allclose(values[reachable & live], -cost[reachable & live])
    assert values[36] == -13.0  # up, 11 x right, down


def test_taxi_reachable_part_matches_env():
    """Taxi's ``P`` also lists unreachable states (passenger already delivered, taxi elsewhere)
    whose moves into the delivered state are not flagged done there; the part reachable from
    the start states is exact."""
    env = gym.make("Taxi-v4")
    model = from_toy_text(env)
    assert model.num_states == 500 and model.num_actions == 6
    np.testing.assert_array_equal(model.start_states, np.flatnonzero(env.unwrapped.initial_state_distrib))
    reachable = _reachable(model)
    _assert_matches_env(model, "Taxi-v4", np.flatnonzero(reachable))
    table = env.unwrapped.P
    disagree = {
        s
        for s in np.flatnonzero(~model.terminal)
        for a in range(6)
        if bool(table[s][a][0][3]) != model.terminal[model.next_state[s, a]]
    }
    assert disagree and not reachable[list(disagree)].any()


@pytest.mark.parametrize("kwargs", [{"is_slippery": True}, {}])
def test_slippery_frozen_lake_raises(kwargs):
    with pytest.raises(ValueError, match="deterministic"):
        from_toy_text(gym.make("FrozenLake-v1", **kwargs))


def test_state_index_and_bad_models():
    model = from_toy_text(gym.make("FrozenLake-v1", is_slippery=False))
    assert model.state_index(5) == 5
    np.testing.assert_array_equal(model.state_indices(np.array([3, 0, 15])), [3, 0, 15])
    with pytest.raises(KeyError):
        model.state_index(16)
    obs = np.arange(3)
    ok = dict(
        observations=obs,
        next_state=np.zeros((3, 2), dtype=np.int64),
        reward=np.zeros((3, 2)),
        terminal=np.zeros(3, dtype=bool),
        start_states=np.array([0]),
    )
    assert ExactModel(**ok).num_states == 3
    with pytest.raises(ValueError, match="disagree"):
        ExactModel(**{**ok, "reward": np.zeros((3, 3))})
    with pytest.raises(ValueError, match="terminal"):
        ExactModel(**{**ok, "terminal": np.zeros(2, dtype=bool)})
    with pytest.raises(ValueError, match="share"):
        ExactModel(**{**ok, "observations": np.array([0, 1, 1])})
