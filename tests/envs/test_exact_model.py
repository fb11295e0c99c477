"""``ExactModel`` and its adapter for Gymnasium toy-text envs (``from_toy_text``)."""

from __future__ import annotations

from collections import deque

import gymnasium as gym
import numpy as np
import pytest
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path

from opi_runner.envs.exact_model import ExactModel, from_toy_text, stochastic_model, with_failures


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
    model = from_toy_text(env, reachable_only=False)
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
    # By default only reachable states are kept: the 10 cliff cells are never occupied.
    kept = from_toy_text(env)
    assert kept.num_states == 38 == reachable.sum()
    np.testing.assert_array_equal(kept.observations, np.flatnonzero(reachable))
    np.testing.assert_array_equal(kept.optimal_values(), values[reachable])


def test_taxi_reachable_part_matches_env():
    """Taxi's ``P`` also lists unreachable states (passenger already delivered, taxi elsewhere)
    whose moves into the delivered state are not flagged done there; the part reachable from
    the start states is exact."""
    env = gym.make("Taxi-v4")
    model = from_toy_text(env, reachable_only=False)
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


def test_taxi_reachable_states():
    """From the start distribution (passenger waiting at one of 4 stands, not its destination)
    400 live states are reachable (25 taxi cells x 4 passenger stands or in the taxi... minus the
    100 with the passenger at its destination) plus the 4 delivered states, which are terminal."""
    model = from_toy_text(gym.make("Taxi-v4"))
    assert model.num_states == 404 and int(model.terminal.sum()) == 4
    decode = gym.make("Taxi-v4").unwrapped.decode
    _, _, passenger, destination = np.array([list(decode(int(s))) for s in model.observations]).T
    live = ~model.terminal
    assert np.all(passenger[live] != destination[live])
    assert np.all(passenger[~live] == destination[~live])


@pytest.mark.parametrize("map_name", ["4x4", "8x8"])
def test_slippery_frozen_lake_matches_p(map_name):
    """Slippery FrozenLake: every action goes to the intended or either perpendicular
    direction with probability 1/3 each; outcomes into the same cell are merged."""
    env = gym.make("FrozenLake-v1", map_name=map_name, is_slippery=True)
    model = from_toy_text(env)
    assert not model.is_deterministic
    table = env.unwrapped.P
    for s in np.flatnonzero(~model.terminal):
        state = int(model.observations[s])
        for a in range(4):
            expected: dict[tuple[int, float], float] = {}
            for p, nxt, r, _ in table[state][a]:
                expected[nxt, r] = expected.get((nxt, r), 0.0) + p
            got = {
                (int(model.observations[model.next_state[s, a, b]]), float(model.reward[s, a, b])): model.probability[
                    s, a, b
                ]
                for b in range(model.next_state.shape[2])
                if model.next_state[s, a, b] >= 0
            }
            assert got.keys() == expected.keys()
            for key, p in expected.items():
                assert got[key] == pytest.approx(p)
    np.testing.assert_allclose(model.probability[~model.terminal].sum(axis=-1), 1.0)


def test_slippery_frozen_lake_optimal_value_by_monte_carlo():
    """The optimal value of the start state (gamma 0.99) matches the discounted return of its
    greedy policy measured in the env itself."""
    env = gym.make("FrozenLake-v1", is_slippery=True)
    model = from_toy_text(env)
    q = model.optimal_q(gamma=0.99)
    policy = np.zeros(16, dtype=np.int64)  # by observation
    policy[model.observations] = q.argmax(axis=1)
    base = env.unwrapped
    base.reset(seed=0)
    returns = []
    for _ in range(1500):
        base.reset()
        s, total, discount = 0, 0.0, 1.0
        for _ in range(1000):
            s, r, terminated, _, _ = base.step(int(policy[s]))
            total += discount * r
            discount *= 0.99
            if terminated:
                break
        returns.append(total)
    value = model.optimal_values(gamma=0.99)[model.start_states[0]]
    assert abs(np.mean(returns) - value) < 4 * np.std(returns) / np.sqrt(len(returns))


def test_stochastic_model_merges_outcomes_and_stays_deterministic_without_noise():
    obs = np.arange(3)
    noisy = stochastic_model(obs, [[[(0.5, 1, 0.0), (0.25, 1, 0.0), (0.25, 2, 1.0)]], [[(1.0, 2, 1.0)]], None], 1, [0])
    assert not noisy.is_deterministic
    assert sorted(zip(noisy.next_state[0, 0], noisy.probability[0, 0])) == [(1, 0.75), (2, 0.25)]
    assert noisy.expected_reward[0, 0] == 0.25
    # Values: V(1) = 1, V(0) = 0.75 * V(1) + 0.25 * 1 = 1 (undiscounted).
    np.testing.assert_allclose(noisy.optimal_values(), [1.0, 1.0, 0.0])
    plain = stochastic_model(obs, [[[(0.5, 1, 0.0), (0.5, 1, 0.0)]], [[(1.0, 2, 1.0)]], None], 1, [0])
    assert plain.is_deterministic and plain.next_state.shape == (3, 1)
    np.testing.assert_array_equal(plain.next_state[:, 0], [1, 2, -1])


def test_with_failures():
    obs = np.arange(3)
    model = stochastic_model(
        obs, [[[(1.0, 1, 0.0)], [(1.0, 0, 0.0)]], [[(1.0, 2, 5.0)], [(1.0, 2, 5.0)]], None], 2, [0]
    )
    assert with_failures(model, 0.0, -1.0) is model
    failing = with_failures(model, 0.2, 0.0)
    # (0, 1) is a no-op: its failure is the same outcome, so it keeps one outcome.
    assert {
        (int(s), float(r)): p
        for s, r, p in zip(*(x[0, 1] for x in (failing.next_state, failing.reward, failing.probability)))
        if p
    } == {(0, 0.0): 1.0}
    outcomes = {
        (int(s), float(r)): p
        for s, r, p in zip(failing.next_state[1, 0], failing.reward[1, 0], failing.probability[1, 0])
    }
    assert outcomes == {(2, 5.0): pytest.approx(0.8), (1, 0.0): pytest.approx(0.2)}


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
    with pytest.raises(ValueError, match="sum to 1"):
        ExactModel(
            **{**ok, "next_state": np.zeros((3, 2, 1), np.int64), "reward": np.zeros((3, 2, 1))},
            probability=np.full((3, 2, 1), 0.5),
        )


def test_policy_values_and_finite_horizons():
    """The greedy policy of the optimal Q is worth the optimum; with a horizon, a chain of
    1 -> 2 -> goal is worth 1 from state 1 within 2 steps and 0 within 1 step."""
    model = from_toy_text(gym.make("FrozenLake-v1", is_slippery=True))
    q = model.optimal_q(gamma=0.9)
    live = ~model.terminal
    pi = np.zeros(q.shape)
    pi[np.flatnonzero(live), q[live].argmax(axis=1)] = 1.0
    np.testing.assert_allclose(model.policy_values(pi, gamma=0.9), model.optimal_values(gamma=0.9), atol=1e-6)
    chain = stochastic_model(np.arange(3), [[[(1.0, 1, 0.0)]], [[(1.0, 2, 1.0)]], None], 1, [0])
    np.testing.assert_array_equal(chain.policy_values(np.ones((3, 1)), horizon=1), [0.0, 1.0, 0.0])
    np.testing.assert_array_equal(chain.policy_values(np.ones((3, 1)), horizon=2), [1.0, 1.0, 0.0])
    np.testing.assert_array_equal(chain.optimal_values(tol=0, max_iter=1), [0.0, 1.0, 0.0])
    with pytest.raises(ValueError, match="action_probabilities"):
        chain.policy_values(np.ones((3, 2)))


def test_policy_values_with_unit_rewards_is_the_expected_length():
    """One action that ends the episode w.p. 1/4 per step: the expected length is 4."""
    model = stochastic_model(np.arange(2), [[[(0.25, 1, 1.0), (0.75, 0, 0.0)]], None], 1, [0])
    np.testing.assert_allclose(model.policy_values(np.ones((2, 1)), rewards=1.0), [4.0, 0.0], atol=1e-6)
