"""The grid pucks world of Figure 1 (SPEC 1.2) and its exact model."""

from __future__ import annotations

import warnings
from collections import deque
from math import comb

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import opi_runner  # noqa: F401  (registers opi/ ids)
from opi_runner.envs.grid_pucks import GridPucksEnv, grid_pucks_exact_model


def state(cells: dict[int, int], hand: int = 0, num_cells: int = 4) -> np.ndarray:
    """An observation-format state: ``cells`` maps cell index -> puck count."""
    obs = np.zeros(num_cells**2 + 1, dtype=np.int64)
    for cell, count in cells.items():
        obs[cell] = count
    obs[-1] = hand
    return obs


@pytest.fixture(scope="module")
def model2():
    return grid_pucks_exact_model(4, 2)


@pytest.fixture(scope="module")
def model3():
    return grid_pucks_exact_model(4, 3)


# ---------------------------------------------------------------- API conformance
@pytest.mark.parametrize(
    "kwargs",
    [{}, {"render_mode": "rgb_array"}, {"num_pucks": 3}, {"num_cells": 3, "num_pucks": 2}],
)
def test_check_env(kwargs):
    env = gym.make("opi/GridPucks-v0", **kwargs).unwrapped
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any checker warning fails the test
        check_env(env)


def test_registered_defaults():
    env = gym.make("opi/GridPucks-v0").unwrapped
    assert isinstance(env, GridPucksEnv)
    assert (env.num_cells, env.num_pucks, env.max_steps) == (4, 2, 20)
    assert env.action_space.n == 16
    assert env.observation_space.shape == (17,) and env.observation_space.dtype == np.int64


# ---------------------------------------------------------------- rules
def test_pick_takes_the_top_puck():
    env = GridPucksEnv(num_pucks=3)
    env.reset(seed=0, options={"state": state({5: 2, 9: 1})})
    obs, reward, terminated, truncated, _ = env.step(5)
    np.testing.assert_array_equal(obs, state({5: 1, 9: 1}, hand=1))
    assert (reward, terminated, truncated) == (0.0, False, False)


def test_pick_from_empty_cell_is_a_noop():
    env = GridPucksEnv()
    start, _ = env.reset(options={"state": state({0: 1, 15: 1})})
    obs, reward, terminated, _, _ = env.step(7)
    np.testing.assert_array_equal(obs, start)
    assert (reward, terminated) == (0.0, False)


def test_place_on_ground_and_on_a_puck():
    env = GridPucksEnv()
    env.reset(options={"state": state({3: 1}, hand=1)})
    obs, reward, terminated, _, _ = env.step(12)  # ground
    np.testing.assert_array_equal(obs, state({3: 1, 12: 1}))
    assert (reward, terminated) == (0.0, False)
    env.step(12)  # pick it back up
    obs, reward, terminated, _, info = env.step(3)  # onto the other puck: the goal
    np.testing.assert_array_equal(obs, state({3: 2}))
    assert (reward, terminated, info["is_success"]) == (10.0, True, True)


def test_three_pucks_goal_needs_all_three():
    env = GridPucksEnv(num_pucks=3)
    env.reset(options={"state": state({0: 1, 1: 1}, hand=1)})
    _, reward, terminated, _, _ = env.step(0)  # a stack of 2 of 3: not yet
    assert (reward, terminated) == (0.0, False)
    env.step(1)
    obs, reward, terminated, _, _ = env.step(0)
    np.testing.assert_array_equal(obs, state({0: 3}))
    assert (reward, terminated) == (10.0, True)


def test_start_is_pucks_on_distinct_cells_never_a_goal():
    for num_pucks in (2, 3, 5):
        env = GridPucksEnv(num_pucks=num_pucks)
        cells_seen = set()
        for seed in range(200):
            obs, _ = env.reset(seed=seed)
            assert obs[-1] == 0
            assert set(np.unique(obs[:-1])) <= {0, 1} and obs[:-1].sum() == num_pucks
            cells_seen.update(np.flatnonzero(obs[:-1]).tolist())
        assert cells_seen == set(range(16))  # every cell can hold a starting puck


def test_truncation_after_max_steps():
    for max_steps in (20, 3):
        env = GridPucksEnv(max_steps=max_steps)
        obs, _ = env.reset(seed=1)
        empty_cell = int(np.flatnonzero(obs[:-1] == 0)[0])
        for t in range(1, max_steps + 1):
            _, _, terminated, truncated, _ = env.step(empty_cell)
            assert not terminated
            assert truncated == (t == max_steps)


def test_goal_on_last_step_is_terminated_and_truncated():
    env = GridPucksEnv(max_steps=1)
    env.reset(options={"state": state({4: 1}, hand=1)})
    _, reward, terminated, truncated, _ = env.step(4)
    assert (reward, terminated, truncated) == (10.0, True, True)


def test_seeding_is_reproducible():
    def rollout(seed: int) -> list[np.ndarray]:
        env = GridPucksEnv()
        env.action_space.seed(seed)
        obs, _ = env.reset(seed=seed)
        trace = [obs]
        for _ in range(40):
            obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
            trace.append(obs)
            if terminated or truncated:
                trace.append(env.reset()[0])
        return trace

    a, b = rollout(3), rollout(3)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    starts = {GridPucksEnv().reset(seed=s)[0].tobytes() for s in range(20)}
    assert len(starts) > 1  # the seed matters


# ---------------------------------------------------------------- reset to a state, bad input
def test_reset_to_state_accepts_observation_alias():
    env = GridPucksEnv()
    target = state({2: 1, 6: 1})
    obs, _ = env.reset(options={"observation": target})
    np.testing.assert_array_equal(obs, target)


@pytest.mark.parametrize(
    "bad",
    [
        state({0: 1}),  # one puck missing
        state({0: 1, 1: 1}, hand=1),  # one puck too many
        state({0: 2}),  # already the goal
        state({0: 1, 1: 1})[:-1],  # no hand entry
        state({0: 3, 1: -1}),  # negative count
        state({}, hand=2),  # hand out of range
        np.array([0.5, 1.5] + [0.0] * 15),  # not integers
    ],
)
def test_reset_rejects_bad_states(bad):
    with pytest.raises(ValueError, match="options"):
        GridPucksEnv().reset(options={"state": bad})


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"num_cells": 1}, "num_cells"),
        ({"num_cells": 2.5}, "num_cells"),
        ({"num_pucks": 1}, "num_pucks"),
        ({"num_pucks": 17}, "num_pucks"),
        ({"max_steps": 0}, "max_steps"),
        ({"render_mode": "human"}, "render_mode"),
    ],
)
def test_bad_parameters(kwargs, name):
    with pytest.raises(ValueError, match=name):
        GridPucksEnv(**kwargs)


@pytest.mark.parametrize("num_cells, num_pucks, name", [(1, 2, "num_cells"), (4, 1, "num_pucks"), (2, 5, "num_pucks")])
def test_exact_model_bad_parameters(num_cells, num_pucks, name):
    with pytest.raises(ValueError, match=name):
        grid_pucks_exact_model(num_cells, num_pucks)


def test_bad_action():
    env = GridPucksEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(16)


# ---------------------------------------------------------------- rendering
def test_render_shows_pucks_and_hand():
    env = GridPucksEnv(render_mode="rgb_array")
    env.reset(options={"state": state({0: 1, 5: 1})})
    before = env.render()
    assert before.shape == (112, 112, 3) and before.dtype == np.uint8
    env.step(5)  # pick: cell 5 empties, the hand fills
    holding = env.render()
    assert not np.array_equal(before[28:56, 28:56], holding[28:56, 28:56])
    assert not np.array_equal(before[0, 60], holding[0, 60])  # the frame shows the hand
    env.step(0)  # a stack of 2 on cell 0 looks different from a single puck
    assert not np.array_equal(before[:28, :28], env.render()[:28, :28])
    assert GridPucksEnv().render() is None


# ---------------------------------------------------------------- exact model
@pytest.mark.parametrize("num_cells, num_pucks", [(4, 2), (4, 3), (3, 2), (2, 3)])
def test_exact_model_state_counts(num_cells, num_pucks):
    """Every placement of the pucks is reachable, so with ``k`` pucks on ``n`` cells there are
    ``C(n+k-1, k)`` multisets of puck cells with the hand empty and ``C(n+k-2, k-1)`` holding
    one (152 states for 2 pucks on 4x4); ``n`` of them (one full stack per cell) are the goals;
    ``C(n, k)`` are starts (pucks on distinct cells)."""
    n, k = num_cells**2, num_pucks
    model = grid_pucks_exact_model(num_cells, num_pucks)
    assert model.num_states == comb(n + k - 1, k) + comb(n + k - 2, k - 1)
    assert model.num_actions == n
    assert model.terminal.sum() == n
    assert len(model.start_states) == comb(n, k)
    assert np.all(model.observations[model.terminal][:, :-1].max(axis=1) == k)
    assert np.all(model.next_state[model.terminal] == -1)
    assert np.all(model.next_state[~model.terminal] >= 0)
    assert not model.terminal[model.start_states].any()


def test_exact_model_matches_the_env(model3):
    """The strong test: from every model state, every action gives the model's next
    observation, reward and termination."""
    model = model3
    env = GridPucksEnv(num_pucks=3)
    for s in np.flatnonzero(~model.terminal):
        for a in range(model.num_actions):
            env.reset(options={"state": model.observations[s]})
            obs, reward, terminated, _, _ = env.step(a)
            nxt = model.next_state[s, a]
            np.testing.assert_array_equal(obs, model.observations[nxt])
            assert model.state_index(obs) == nxt
            assert reward == model.reward[s, a]
            assert terminated == model.terminal[nxt]


def test_exact_model_covers_env_starts_and_random_play(model2):
    env = GridPucksEnv()
    env.action_space.seed(0)
    starts = set(model2.start_states.tolist())
    for seed in range(100):
        obs, _ = env.reset(seed=seed)
        assert model2.state_index(obs) in starts
        for _ in range(20):
            obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
            model2.state_index(obs)  # KeyError if the model lacks it
            if terminated or truncated:
                break


def test_successful_action_mask_matches_model(model2):
    env = GridPucksEnv()
    for s in np.flatnonzero(~model2.terminal):
        env.reset(options={"state": model2.observations[s]})
        np.testing.assert_array_equal(env.successful_action_mask(), model2.next_state[s] != s)


def _distance_to_goal(model) -> np.ndarray:
    """Fewest steps from each state to a goal, by backward breadth-first search."""
    dist = np.full(model.num_states, np.inf)
    preds: list[list[int]] = [[] for _ in range(model.num_states)]
    for s, a in zip(*np.nonzero(model.next_state >= 0)):
        preds[model.next_state[s, a]].append(s)
    queue = deque(np.flatnonzero(model.terminal).tolist())
    dist[model.terminal] = 0
    while queue:
        s = queue.popleft()
        for p in preds[s]:
            if dist[p] == np.inf:
                dist[p] = dist[s] + 1
                queue.append(p)
    return dist


@pytest.mark.parametrize("num_pucks", [2, 3])
def test_optimal_values_match_bfs(num_pucks, model2, model3):
    model = model2 if num_pucks == 2 else model3
    dist = _distance_to_goal(model)
    live = ~model.terminal
    assert np.all(np.isfinite(dist))
    values = model.optimal_values(gamma=0.9)
    np.testing.assert_allclose(values[live], 10.0 * 0.9 ** (dist[live] - 1), atol=1e-6)
    # From a start: (num_pucks - 1) picks and places.
    np.testing.assert_array_equal(dist[model.start_states], 2 * (num_pucks - 1))
    np.testing.assert_allclose(model.optimal_values()[live], 10.0, atol=1e-6)


def _coarsest_partition(model) -> tuple[np.ndarray, np.ndarray]:
    """A small reward-respecting SSP partition refinement (the homomorphism module has the
    real one): state-action blocks start as reward classes and are split by the class of the
    next state (the set of blocks of its actions; terminal states form their own class)."""
    live = np.flatnonzero(~model.terminal)
    sa_block = {(s, a): model.reward[s, a] for s in live for a in range(model.num_actions)}
    while True:
        state_key = {s: ("goal",) for s in np.flatnonzero(model.terminal)}
        for s in live:
            state_key[s] = tuple(sorted({sa_block[s, a] for a in range(model.num_actions)}))
        refined_keys = {k: (v, state_key[model.next_state[k]]) for k, v in sa_block.items()}
        labels = {key: i for i, key in enumerate(sorted(set(refined_keys.values()), key=repr))}
        refined = {k: labels[v] for k, v in refined_keys.items()}
        if len(set(refined.values())) == len(set(sa_block.values())):
            states = {state_key[s] for s in range(model.num_states)}
            abstract_actions = sum(len(k) for k in states if k != ("goal",))
            return len(states), len(set(sa_block.values())), abstract_actions
        sa_block = refined


def test_minimal_quotient_sizes(model2, model3):
    """Figure 1: 2 pucks -> 3 states (pucks apart, one in hand, goal), 3 state-action blocks
    ({no-op pick, place on ground}, {pick a puck}, {place on the puck}) and 4 abstract actions.
    3 pucks -> 5 states: (1,1,1) empty hand, (1,1) holding, (2,1) empty hand, (2) holding,
    goal, with abstract actions 2 + 2 + 3 (no-op, pick the single puck, pick from the stack)
    + 2 = 9."""
    assert _coarsest_partition(model2) == (3, 3, 4)
    num_states, _, abstract_actions = _coarsest_partition(model3)
    assert (num_states, abstract_actions) == (5, 9)


# ---------------------------------------------------------------- lookup tables shared by envs
def test_start_is_uniform_over_placements(model2):
    """A start is one draw over the C(16, 2) = 120 placements of the pucks on distinct cells."""
    from scipy.stats import chisquare

    env = GridPucksEnv()
    env.reset(seed=0)
    draws = 12_000
    observations = np.stack([env.reset()[0] for _ in range(draws)])
    counts = np.bincount(model2.state_indices(observations), minlength=model2.num_states)
    starts = model2.start_states
    assert counts.sum() == counts[starts].sum() == draws
    assert np.all(counts[starts] > 0)
    assert chisquare(counts[starts]).pvalue > 1e-3


def test_large_grid_follows_the_rules():
    """8 pucks on 5x5 cells: C(25, 8) starts, more than the start table holds, and tables fill
    as states are met; picks and places still follow the rules."""
    env = GridPucksEnv(num_cells=5, num_pucks=8, max_steps=30)
    env.action_space.seed(0)
    for seed in range(15):
        obs, _ = env.reset(seed=seed)
        assert obs[-1] == 0 and set(np.unique(obs[:-1])) == {0, 1} and obs[:-1].sum() == 8
        for _ in range(30):
            before, expected = obs.copy(), obs.copy()
            mask = env.successful_action_mask()
            action = int(env.action_space.sample())
            if expected[-1] == 1:
                expected[action] += 1
                expected[-1] = 0
            elif expected[action] > 0:
                expected[action] -= 1
                expected[-1] = 1
            obs, reward, terminated, truncated, _ = env.step(action)
            np.testing.assert_array_equal(obs, expected)
            assert mask[action] == (not np.array_equal(expected, before))
            assert terminated == (obs[:-1].max() == 8)
            assert reward == (10.0 if terminated else 0.0)
            if terminated or truncated:
                break


def test_observations_are_fresh_and_masks_read_only():
    """Observations come from tables shared by every env of a grid: each one returned must be a
    new writeable array, so that modifying it changes nothing else."""
    start = state({0: 1, 5: 1})
    env, other = GridPucksEnv(), GridPucksEnv()
    obs0, _ = env.reset(options={"state": start})
    obs0[:] = 7
    obs1, *_ = env.step(3)  # pick from an empty cell: the same state again
    ref, _ = other.reset(options={"state": start})
    np.testing.assert_array_equal(obs1, start)
    np.testing.assert_array_equal(ref, start)
    assert not np.shares_memory(obs1, ref)
    mask = env.successful_action_mask()
    with pytest.raises(ValueError):
        mask[0] = False


def test_copies_and_pickles_step_alike():
    import copy
    import pickle

    env = gym.make("opi/GridPucks-v0", num_pucks=3)
    env.reset(seed=4)
    twins = [copy.deepcopy(env), pickle.loads(pickle.dumps(env))]
    for action in [0, 1, 2, 3, 5, 8, 13, 0, 2]:
        obs, reward, terminated, truncated, _ = env.step(action)
        for twin in twins:
            t_obs, t_reward, t_terminated, t_truncated, _ = twin.step(action)
            np.testing.assert_array_equal(t_obs, obs)
            assert (t_reward, t_terminated, t_truncated) == (reward, terminated, truncated)
        if terminated or truncated:
            break


def test_failure_probability_and_its_exact_model():
    """A failed action is a no-op: with p = 1 nothing changes; with p = 0.25 about a quarter
    of the picks fail; the exact model gives each state-changing action a 0.2 stay outcome."""
    env = GridPucksEnv(failure_probability=1.0)
    obs, _ = env.reset(seed=0)
    for action in range(16):
        assert np.array_equal(env.step(action)[0], obs)
    env = GridPucksEnv(failure_probability=0.25, max_steps=10_000)
    obs, _ = env.reset(seed=0)
    cell = int(np.flatnonzero(obs[:-1])[0])
    failures = 0
    for _ in range(2000):
        before = env.step(cell)[0]  # pick, then place back on the same cell
        failures += int(before[-1] == 0)
        while env.step(cell)[0][-1] != 0:
            pass
    assert 0.2 < failures / 2000 < 0.3
    with pytest.raises(ValueError, match="failure_probability"):
        GridPucksEnv(failure_probability=2.0)
    model = grid_pucks_exact_model(failure_probability=0.2)
    base = grid_pucks_exact_model()
    live = ~model.terminal
    changes = base.next_state[live] != np.flatnonzero(live)[:, None]
    stays = (model.next_state[live] == np.flatnonzero(live)[:, None, None]) & (model.probability[live] > 0)
    np.testing.assert_allclose(np.where(stays, model.probability[live], 0).sum(axis=-1)[changes], 0.2)
    assert np.all(np.where(stays, model.probability[live], 0).sum(axis=-1)[~changes] == 1.0)
