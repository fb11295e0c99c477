"""The blocks world of Section 5.2 (SPEC 1.3), its features and exact model."""

from __future__ import annotations

import itertools
import warnings
from collections import deque

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import opi_runner  # noqa: F401  (registers opi/ ids)
from opi_runner.envs.blocks_world import (
    BlocksWorldEnv,
    blocks_world_exact_model,
    blocks_world_features,
)

TASKS = list(itertools.product(range(4), range(3)))  # (goal_position, goal_height): 12 tasks


def focus_of(obs: np.ndarray, num_positions: int = 4, num_blocks: int = 3) -> tuple[int, int]:
    return int(np.argmax(obs[:num_positions])), int(np.argmax(obs[num_positions : num_positions + num_blocks]))


def heights_of(obs: np.ndarray, num_positions: int = 4, num_blocks: int = 3) -> np.ndarray:
    start = num_positions + num_blocks
    return obs[start : start + num_positions * num_blocks].reshape(num_positions, num_blocks).sum(axis=1)


@pytest.fixture(scope="module")
def models():
    return {task: blocks_world_exact_model(*task) for task in TASKS}


# ---------------------------------------------------------------- API conformance
@pytest.mark.parametrize(
    "kwargs",
    [
        {},
        {"goal_position": 3, "goal_height": 2, "render_mode": "rgb_array"},
        {"num_distractor_colors": 4},
        {"failure_probability": 0.2, "num_distractor_colors": 2, "render_mode": "rgb_array"},
        {"num_blocks": 4, "num_positions": 3, "goal_height": 3},
    ],
)
def test_check_env(kwargs):
    env = gym.make("opi/BlocksWorld-v0", **kwargs).unwrapped
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any checker warning fails the test
        check_env(env)


def test_registered_defaults_and_feature_layout():
    env = gym.make("opi/BlocksWorld-v0").unwrapped
    assert isinstance(env, BlocksWorldEnv)
    assert (env.goal_position, env.goal_height, env.num_blocks, env.num_positions, env.max_steps) == (0, 0, 3, 4, 20)
    assert env.action_space.n == 16
    assert env.observation_space.shape == (4 + 3 + 12,)
    obs, _ = env.reset(options={"state": [[2], [1, 0], [], []]})
    expected = np.zeros(19, dtype=np.float32)
    expected[1] = 1  # focus at position 1
    expected[4 + 1] = 1  # ... height 1
    expected[7 + 0 * 3 + 0] = 1  # occupancy (0, 0)
    expected[7 + 1 * 3 + 0] = expected[7 + 1 * 3 + 1] = 1  # occupancy (1, 0), (1, 1)
    np.testing.assert_array_equal(obs, expected)
    assert obs.dtype == np.float32


# ---------------------------------------------------------------- rules
def test_move_puts_the_top_block_on_top():
    env = BlocksWorldEnv(goal_position=3, goal_height=2)
    env.reset(options={"state": [[0, 1], [2], [], []]})
    _, reward, terminated, _, _ = env.step(0 * 4 + 1)  # from 0 to 1: block 1 onto block 2
    assert env.stacks == ((0,), (2, 1), (), ())
    assert (reward, terminated) == (-1.0, False)
    env.step(1 * 4 + 3)  # block 1 to the empty position 3
    assert env.stacks == ((0,), (2,), (), (1,))


@pytest.mark.parametrize("action", [0, 5, 10, 15, 2 * 4 + 0, 2 * 4 + 3])  # from == to, or from the empty position 2
def test_noops_cost_a_step(action):
    env = BlocksWorldEnv(goal_position=2, goal_height=0)
    obs0, _ = env.reset(options={"state": [[0, 1], [2], [], []]})
    obs, reward, terminated, truncated, _ = env.step(action)
    np.testing.assert_array_equal(obs, obs0)
    assert env.stacks == ((0, 1), (2,), (), ())
    assert (reward, terminated, truncated) == (-1.0, False, False)


def test_capacity_a_stack_holds_all_blocks():
    """A stack holds up to num_blocks blocks: all of them, so capacity never refuses a move."""
    env = BlocksWorldEnv(goal_position=1, goal_height=2)
    env.reset(options={"state": [[0], [1], [2], []]})
    env.step(2 * 4 + 1)
    _, reward, terminated, _, _ = env.step(0 * 4 + 1)
    assert env.stacks == ((), (1, 2, 0), (), ())
    assert (reward, terminated) == (100.0, True)
    # Under random play no stack ever exceeds num_blocks and blocks are conserved.
    env = BlocksWorldEnv(goal_position=0, goal_height=2, max_steps=1000)
    env.reset(seed=0)
    env.action_space.seed(0)
    for _ in range(500):
        obs, *_ = env.step(env.action_space.sample())
        assert sorted(b for s in env.stacks for b in s) == [0, 1, 2]
        assert heights_of(obs).sum() == 3


def test_goal_reward_is_exactly_100():
    env = BlocksWorldEnv(goal_position=3, goal_height=0)
    env.reset(options={"state": [[1, 0], [2], [], []]})
    obs, reward, terminated, truncated, info = env.step(0 * 4 + 3)
    assert focus_of(obs) == (3, 0)
    assert (reward, terminated, truncated, info["is_success"]) == (100.0, True, False, True)


def test_start_is_never_a_goal_and_covers_every_non_goal_state(models):
    """Random drop order: every non-goal configuration can start (50/56/59 of them by goal height)."""
    for task in [(0, 0), (2, 1), (3, 2)]:
        env = BlocksWorldEnv(*task)
        model = models[task]
        seen = set()
        for seed in range(1500):
            obs, _ = env.reset(seed=seed)
            assert focus_of(obs) != task
            seen.add(model.state_index(obs))
        assert seen == set(model.start_states.tolist())


def test_truncation_after_max_steps():
    for max_steps in (20, 5):
        env = BlocksWorldEnv(max_steps=max_steps)
        env.reset(seed=0)
        for t in range(1, max_steps + 1):
            _, reward, terminated, truncated, _ = env.step(0)  # from == to: a no-op
            assert (reward, terminated) == (-1.0, False)
            assert truncated == (t == max_steps)


@pytest.mark.parametrize("kwargs", [{}, {"num_distractor_colors": 4, "failure_probability": 0.3}])
def test_seeding_is_reproducible(kwargs):
    def rollout(seed: int) -> list[tuple]:
        env = BlocksWorldEnv(goal_position=1, goal_height=1, **kwargs)
        env.action_space.seed(seed)
        obs, _ = env.reset(seed=seed)
        trace = [obs.tobytes()]
        for _ in range(60):
            obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            trace.append((obs.tobytes(), reward))
            if terminated or truncated:
                trace.append(env.reset()[0].tobytes())
        return trace

    assert rollout(7) == rollout(7)
    assert rollout(7) != rollout(8)


# ---------------------------------------------------------------- failures and distractors
def test_failure_probability():
    env = BlocksWorldEnv(goal_position=3, goal_height=2, failure_probability=1.0)
    env.reset(options={"state": [[0], [1], [2], []]})
    for action in range(16):
        env.step(action)
        assert env.stacks == ((0,), (1,), (2,), ())
    env = BlocksWorldEnv(goal_position=3, goal_height=2, failure_probability=0.25, max_steps=10_000)
    env.reset(seed=0, options={"state": [[0], [1, 2], [], []]})
    failures = 0
    for _ in range(4000):
        before = env.stacks
        action = 1 * 4 + 2 if len(before[1]) == 2 else 2 * 4 + 1  # moves block 2 back and forth
        env.step(action)
        failures += env.stacks == before
    assert 0.22 < failures / 4000 < 0.28


def test_distractor_colours_are_fixed_per_episode_and_redrawn_at_reset():
    env = BlocksWorldEnv(goal_position=2, goal_height=1, num_distractor_colors=4)
    assert env.observation_space.shape == (19 + 3 * 4,)
    env.action_space.seed(0)
    colour_sets = set()
    for seed in range(30):
        obs, _ = env.reset(seed=seed)
        colours = obs[19:].reshape(3, 4)
        np.testing.assert_array_equal(colours.sum(axis=1), 1)
        colour_sets.add(colours.tobytes())
        for _ in range(5):
            obs, *_ = env.step(env.action_space.sample())
            np.testing.assert_array_equal(obs[19:].reshape(3, 4), colours)
        # The task features are those of the same configuration without colours.
        np.testing.assert_array_equal(obs[:19], blocks_world_features(env.stacks, 3))
    assert len(colour_sets) > 10


def test_colours_can_be_given_at_reset():
    env = BlocksWorldEnv(goal_position=2, goal_height=1, num_distractor_colors=3)
    obs, _ = env.reset(options={"state": [[0], [1], [2], []], "colors": [2, 0, 1]})
    np.testing.assert_array_equal(obs[19:].reshape(3, 3).argmax(axis=1), [2, 0, 1])
    with pytest.raises(ValueError, match="colors"):
        env.reset(options={"state": [[0], [1], [2], []], "colors": [3, 0, 1]})
    with pytest.raises(ValueError, match="colors"):
        BlocksWorldEnv().reset(options={"state": [[0], [1], [2], []], "colors": [0, 0, 0]})


# ---------------------------------------------------------------- reset to a state, bad input
@pytest.mark.parametrize(
    "bad",
    [
        [[0, 1], [2], []],  # 3 positions, not 4
        [[0, 1], [1], [], []],  # block 1 twice, block 2 missing
        [[0, 1, 2, 3], [], [], []],  # a block that does not exist
        "not stacks",
        [[0], [1], [2], []],  # the goal (0, 0) of the default task
    ],
)
def test_reset_rejects_bad_states(bad):
    with pytest.raises(ValueError, match="options"):
        BlocksWorldEnv().reset(options={"state": bad})


def test_reset_rejects_bad_observations():
    env = BlocksWorldEnv(goal_position=3, goal_height=0)
    good, _ = env.reset(options={"state": [[1, 0], [2], [], []]})
    gap = good.copy()
    gap[7 + 1 * 3 + 0], gap[7 + 1 * 3 + 1] = 0, 1  # block 2 floating at height 1
    focus_above = good.copy()
    focus_above[4:7] = [0, 0, 1]  # focus at height 2 of a stack of 2
    for bad in (good[:-1], gap, focus_above, good * 0.5):
        with pytest.raises(ValueError, match="observation"):
            env.reset(options={"observation": bad})


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"goal_position": 4}, "goal_position"),
        ({"goal_position": -1}, "goal_position"),
        ({"goal_height": 3}, "goal_height"),
        ({"num_blocks": 2, "goal_height": 2}, "goal_height"),
        ({"num_blocks": 0}, "num_blocks"),
        ({"num_positions": 1}, "num_positions"),
        ({"num_distractor_colors": -1}, "num_distractor_colors"),
        ({"failure_probability": 1.5}, "failure_probability"),
        ({"failure_probability": -0.1}, "failure_probability"),
        ({"failure_probability": "high"}, "failure_probability"),
        ({"max_steps": 0}, "max_steps"),
        ({"render_mode": "human"}, "render_mode"),
    ],
)
def test_bad_parameters(kwargs, name):
    with pytest.raises(ValueError, match=name):
        BlocksWorldEnv(**kwargs)


def test_bad_action():
    env = BlocksWorldEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(16)


def test_exact_model_bad_input():
    with pytest.raises(ValueError, match="failure_probability"):
        blocks_world_exact_model(0, 0, failure_probability=1.2)
    with pytest.raises(ValueError, match="goal_height"):
        blocks_world_exact_model(0, 3)
    with pytest.raises(ValueError, match="goal_position"):
        blocks_world_exact_model(4, 0)


def test_render():
    env = BlocksWorldEnv(goal_position=1, goal_height=1, render_mode="rgb_array")
    env.reset(options={"state": [[0], [1], [2], []]})
    before = env.render()
    assert before.ndim == 3 and before.shape[2] == 3 and before.dtype == np.uint8
    env.step(0 * 4 + 1)
    assert not np.array_equal(before, env.render())
    assert BlocksWorldEnv().render() is None


# ---------------------------------------------------------------- exact model
def _all_configurations(num_blocks: int, num_positions: int):
    """Every configuration of labelled blocks: each permutation of the blocks cut into
    num_positions ordered stacks (brute force, independent of the env's own enumeration)."""
    for order in itertools.permutations(range(num_blocks)):
        for cuts in itertools.combinations_with_replacement(range(num_blocks + 1), num_positions - 1):
            bounds = (0, *cuts, num_blocks)
            yield [list(order[bounds[i] : bounds[i + 1]]) for i in range(num_positions)]


@pytest.mark.parametrize("task", TASKS)
def test_exact_model_state_counts(task, models):
    """3 labelled blocks on 4 positions: 4*5*6 = 120 configurations; the two non-focus blocks
    look alike, so 60 observations. Per goal (p, h), 10 / 4 / 1 of them have the focus block at
    (p, h) for h = 0 / 1 / 2: 50 / 56 / 59 non-terminal states, all of them starts. A goal
    state can be entered only with the focus block on top (the episode ends on entering it),
    which 6 / 3 / 1 goal configurations satisfy: the model has 56 / 59 / 60 states."""
    model = models[task]
    goal_position, goal_height = task
    configs = list(_all_configurations(3, 4))
    assert len(configs) == 4 * 5 * 6
    observations = {blocks_world_features(c, 3).tobytes(): c for c in configs}
    assert len(observations) == 60
    goal_stack = [c[goal_position] for c in observations.values()]
    goals = [c for c, st in zip(observations.values(), goal_stack) if len(st) > goal_height and st[goal_height] == 0]
    enterable = [c for c in goals if c[goal_position][-1] == 0]
    assert len(goals) == {0: 10, 1: 4, 2: 1}[goal_height]
    assert model.terminal.sum() == len(enterable) == {0: 6, 1: 3, 2: 1}[goal_height]
    assert (~model.terminal).sum() == 60 - len(goals) == {0: 50, 1: 56, 2: 59}[goal_height]
    assert model.num_states == 60 - len(goals) + len(enterable)
    np.testing.assert_array_equal(np.sort(model.start_states), np.flatnonzero(~model.terminal))
    assert model.num_actions == 16
    # Every model observation is a real configuration.
    assert {o.tobytes() for o in model.observations} <= set(observations)


@pytest.mark.parametrize("task", TASKS)
def test_exact_model_matches_the_env(task, models):
    """The strong test: from every model state, every action gives the model's next
    observation, reward (+100 into the goal, -1 otherwise) and termination."""
    model = models[task]
    env = BlocksWorldEnv(*task)
    for s in np.flatnonzero(~model.terminal):
        for a in range(16):
            env.reset(options={"observation": model.observations[s]})
            obs, reward, terminated, _, _ = env.step(a)
            nxt = model.next_state[s, a]
            np.testing.assert_array_equal(obs, model.observations[nxt])
            assert model.state_index(obs) == nxt
            assert reward == model.reward[s, a] == (100.0 if terminated else -1.0)
            assert terminated == model.terminal[nxt]
    assert np.all(model.next_state[model.terminal] == -1)


def test_exact_model_with_distractor_colours_matches_the_env():
    model = blocks_world_exact_model(2, 1, num_distractor_colors=2)
    assert model.num_states == 59 * 2**3 and model.terminal.sum() == 3 * 2**3
    assert len(model.start_states) == 56 * 2**3
    env = BlocksWorldEnv(2, 1, num_distractor_colors=2)
    assert np.array_equal(env.exact_model().next_state, model.next_state)
    for s in np.flatnonzero(~model.terminal):
        for a in range(16):
            env.reset(options={"observation": model.observations[s]})
            obs, reward, _, _, _ = env.step(a)
            assert model.state_index(obs) == model.next_state[s, a]
            assert reward == model.reward[s, a]
    for seed in range(50):
        assert model.state_index(env.reset(seed=seed)[0]) in set(model.start_states.tolist())


def test_successful_action_mask_matches_model(models):
    model = models[(1, 2)]
    env = BlocksWorldEnv(1, 2)
    for s in np.flatnonzero(~model.terminal):
        env.reset(options={"observation": model.observations[s]})
        mask = env.successful_action_mask()
        np.testing.assert_array_equal(mask, model.next_state[s] != s)
        heights = heights_of(model.observations[s])
        expected = [heights[a // 4] > 0 and a // 4 != a % 4 for a in range(16)]
        np.testing.assert_array_equal(mask, expected)


def _steps_to_goal(model) -> np.ndarray:
    """Fewest moves from each state to a goal, by breadth-first search from each state."""
    dist = np.zeros(model.num_states)
    for start in np.flatnonzero(~model.terminal):
        depth, queue = {start: 0}, deque([start])
        while queue:
            s = queue.popleft()
            if model.terminal[s]:
                dist[start] = depth[s]
                break
            for nxt in model.next_state[s]:
                if nxt not in depth:
                    depth[nxt] = depth[s] + 1
                    queue.append(nxt)
    return dist


@pytest.mark.parametrize("task", TASKS)
def test_optimal_values_match_bfs(task, models):
    """A shortest path of d moves returns -(d - 1) + 100: the goal step pays +100, not 99."""
    model = models[task]
    live = ~model.terminal
    dist = _steps_to_goal(model)
    values = model.optimal_values()
    np.testing.assert_allclose(values[live], 101.0 - dist[live])
    assert np.all(values[model.start_states] >= -19 + 100)  # solvable within 20 steps
    np.testing.assert_array_equal(values[model.terminal], 0.0)


def test_harder_tasks_need_more_steps(models):
    """Goal height 2 needs both other blocks stacked under the focus block first."""
    mean_steps = {}
    for h in range(3):
        per_position = [101 - models[p, h].optimal_values()[models[p, h].start_states].mean() for p in range(4)]
        mean_steps[h] = np.mean(per_position)
    assert mean_steps[0] < mean_steps[2] and mean_steps[1] < mean_steps[2]


# ---------------------------------------------------------------- lookup tables shared by envs
def test_start_distribution_is_that_of_dropping_blocks():
    """A start is one draw over the equally likely (drop order, positions) outcomes that are not
    goals: the same distribution as dropping the blocks one by one and re-drawing goals
    (brute force over the 3! * 4**3 outcomes)."""
    from scipy.stats import chisquare

    task = (1, 0)
    model = blocks_world_exact_model(*task)
    probs = np.zeros(model.num_states)
    for order in itertools.permutations(range(3)):
        for positions in itertools.product(range(4), repeat=3):
            stacks = [[] for _ in range(4)]
            for block, p in zip(order, positions):
                stacks[p].append(block)
            obs = blocks_world_features(stacks, 3)
            if focus_of(obs) != task:
                probs[model.state_index(obs)] += 1
    probs /= probs.sum()
    env = BlocksWorldEnv(*task)
    env.reset(seed=0)
    draws = 20_000
    observations = np.stack([env.reset()[0] for _ in range(draws)])
    counts = np.bincount(model.state_indices(observations), minlength=model.num_states)
    possible = probs > 0
    assert counts[~possible].sum() == 0
    assert chisquare(counts[possible], probs[possible] * draws).pvalue > 1e-3


def test_large_world_follows_the_rules():
    """5 blocks on 4 positions: 5! * 4**5 drop outcomes, more than the start table holds, and
    tables fill as configurations are met; moves still follow the rules."""
    env = BlocksWorldEnv(goal_position=3, goal_height=4, num_blocks=5, num_positions=4, max_steps=40)
    env.action_space.seed(0)
    for seed in range(15):
        obs, _ = env.reset(seed=seed)
        assert focus_of(obs, 4, 5) != (3, 4)
        assert sorted(b for s in env.stacks for b in s) == [0, 1, 2, 3, 4]
        for _ in range(40):
            expected = [list(s) for s in env.stacks]
            mask = env.successful_action_mask()
            action = int(env.action_space.sample())
            src, dst = divmod(action, 4)
            moves = src != dst and len(expected[src]) > 0
            if moves:
                expected[dst].append(expected[src].pop())
            obs, reward, terminated, truncated, _ = env.step(action)
            assert mask[action] == moves
            assert [list(s) for s in env.stacks] == expected
            np.testing.assert_array_equal(obs, blocks_world_features(env.stacks, 5))
            assert terminated == (focus_of(obs, 4, 5) == (3, 4))
            assert reward == (100.0 if terminated else -1.0)
            if terminated or truncated:
                break


def test_observations_are_fresh_and_masks_read_only():
    """Observations come from tables shared by every env of a world: each one returned must be
    a new writeable array, so that modifying it changes nothing else."""
    state, colors = [[1, 0], [2], [], []], [0, 1, 0]
    expected = blocks_world_features(state, 3, colors, 2)
    env, other = BlocksWorldEnv(num_distractor_colors=2), BlocksWorldEnv(num_distractor_colors=2)
    obs0, _ = env.reset(options={"state": state, "colors": colors})
    obs0[:] = 0.5
    obs1, *_ = env.step(0)  # a no-op: the same state again
    ref, _ = other.reset(options={"state": state, "colors": colors})
    np.testing.assert_array_equal(obs1, expected)
    np.testing.assert_array_equal(ref, expected)
    assert not np.shares_memory(obs1, ref)
    mask = env.successful_action_mask()
    with pytest.raises(ValueError):
        mask[0] = True


def test_envs_with_different_colour_counts_do_not_mix():
    stacks, colors = [[1, 0], [2], [], []], [1, 1, 0]
    envs = {c: BlocksWorldEnv(goal_position=3, num_distractor_colors=c) for c in (3, 2, 0, 3, 2)}
    for _ in range(2):
        for c, env in envs.items():
            options = {"state": stacks, "colors": colors} if c else {"state": stacks}
            obs, _ = env.reset(options=options)
            np.testing.assert_array_equal(obs, blocks_world_features(stacks, 3, colors if c else None, c))
            obs, *_ = env.step(1 * 4 + 2)
            moved = [[1, 0], [], [2], []]
            np.testing.assert_array_equal(obs, blocks_world_features(moved, 3, colors if c else None, c))
            assert obs in env.observation_space


def test_copies_and_pickles_step_alike():
    import copy
    import pickle

    env = gym.make("opi/BlocksWorld-v0", num_distractor_colors=2, failure_probability=0.3)
    env.reset(seed=3)
    twins = [copy.deepcopy(env), pickle.loads(pickle.dumps(env))]
    for action in range(16):
        obs, reward, terminated, truncated, _ = env.step(action)
        for twin in twins:
            t_obs, t_reward, t_terminated, t_truncated, _ = twin.step(action)
            np.testing.assert_array_equal(t_obs, obs)
            assert (t_reward, t_terminated, t_truncated) == (reward, terminated, truncated)
        if terminated or truncated:
            break


@pytest.mark.parametrize("task", [(0, 0), (2, 1), (3, 2)])
def test_exact_model_with_failures_matches_the_env(task, models):
    """Failure probability 0.2: every move that changes the configuration reaches the
    deterministic model's next state w.p. 0.8 (its reward) and stays w.p. 0.2 (reward -1, the
    goal is never entered by a failure); a no-op keeps one outcome. The same states."""
    deterministic = models[task]
    model = blocks_world_exact_model(*task, failure_probability=0.2)
    np.testing.assert_array_equal(model.observations, deterministic.observations)
    for s in np.flatnonzero(~model.terminal):
        for a in range(16):
            outcomes = {
                (int(t), float(r)): p
                for t, r, p in zip(model.next_state[s, a], model.reward[s, a], model.probability[s, a])
                if p > 0
            }
            target, reward = int(deterministic.next_state[s, a]), float(deterministic.reward[s, a])
            if target == s:
                assert outcomes == {(s, -1.0): 1.0}
            else:
                assert outcomes == {(target, reward): pytest.approx(0.8), (int(s), -1.0): pytest.approx(0.2)}
    # The stochastic optimum is below the deterministic one but above 0.8 of it per step.
    values, exact = model.optimal_values(), deterministic.optimal_values()
    live = ~model.terminal
    assert np.all(values[live] < exact[live]) and np.all(values[live] > exact[live] - 2.0)
