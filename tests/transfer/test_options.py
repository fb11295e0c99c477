"""Options from a quotient MDP (termination, actions, one per abstract state) and their values."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from stacking import EMPTY, FULL, GOAL, PixelOracle, stacking_quotient  # noqa: F401

import opi_runner  # noqa: F401  (registers the opi/ envs)
from opi_runner.quotient import QuotientMDP
from opi_runner.transfer.options import Option, OptionSet, OptionValues, states_reaching

KW = {"num_cells": 2, "cell_size": 28}  # 56x56
REFERENCE = {"alpha": 0.1, "epsilon": 0.1, "gamma": 0.9}


@pytest.fixture
def options() -> tuple[OptionSet, PixelOracle]:
    oracle = PixelOracle(56)
    return OptionSet.from_quotient(stacking_quotient(), oracle, tc=0.5, rng=0), oracle


# ------------------------------------------------------------------- option set
def test_one_option_per_abstract_state_planning_toward_it(options) -> None:
    option_set, _ = options
    quotient = stacking_quotient()
    assert len(option_set) == quotient.num_states
    np.testing.assert_array_equal(option_set.targets, np.arange(quotient.num_states))
    assert [o.targets_goal for o in option_set] == [False, False, True]
    for option in option_set:
        np.testing.assert_allclose(option.policy.q_values, quotient.plan_to(option.target))
        assert option.policy.tc == 0.5


# ------------------------------------------------------------------- termination
def test_option_to_the_hand_full_state_picks_a_puck_and_stops_there(options) -> None:
    option_set, _ = options
    env = gym.make("opi/PucksStack3-v0", **KW)
    for seed in range(5):
        obs, _ = env.reset(seed=seed)
        option = option_set[FULL]
        option.reset()
        action = option.step(obs)
        assert action is not None
        assert obs["image"].reshape(-1)[action] > 0  # a pixel of a puck, as the oracle predicts
        obs, *_, info = env.step(action)
        assert info["action_succeeded"] and obs["hand"] == 1
        assert option.terminated(obs) and option.step(obs) is None
        assert option.steps_taken == 1


def test_option_whose_target_holds_at_the_start_terminates_at_once(options) -> None:
    option_set, _ = options
    obs, _ = gym.make("opi/PucksStack3-v0", **KW).reset(seed=0)
    option = option_set[EMPTY]
    option.reset()
    assert option.step(obs) is None and option.steps_taken == 0


def test_option_to_the_source_goal_stops_after_a_goal_block_action(options) -> None:
    # Target task stack 3: the source goal (a 2-stack) is not terminal there, and the oracle
    # maps it to the hand-empty key; the option ends after its goal-leading placement.
    option_set, _ = options
    env = gym.make("opi/PucksStack3-v0", **KW)
    obs, _ = env.reset(seed=3)
    option = option_set[GOAL]
    option.reset()
    actions = []
    while (action := option.step(obs)) is not None:
        actions.append(action)
        obs, _, terminated, truncated, _ = env.step(action)
        assert not (terminated or truncated)
    assert option.steps_taken == len(actions) == 2
    assert obs["hand"] == 0 and max(env.unwrapped.get_layout().heights) == 2  # pick, then stack


# ------------------------------------------------------------------- unreachable targets
EXTRA = 3  # a fourth abstract state, key {stack}: the oracle never produces it


def quotient_with(block_next: list[int]) -> QuotientMDP:
    """The stacking states plus EXTRA; ``block_next`` of pick, miss, stack, ground."""
    keys = np.array([[1, 1, 0, 0], [0, 0, 1, 1], [0, 0, 0, 0], [0, 0, 1, 0]], dtype=bool)
    return QuotientMDP(keys, np.array(block_next), np.array([0.0, 0.0, 10.0, 0.0]), GOAL, np.array([EMPTY]))


def run_option(option: Option, seed: int = 0) -> tuple[int, dict]:
    env = gym.make("opi/PucksStack3-v0", **KW)
    obs, _ = env.reset(seed=seed)
    option.reset()
    while (action := option.step(obs)) is not None:
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
    return option.steps_taken, obs


def test_states_reaching_follow_the_blocks_and_stop_at_the_goal() -> None:
    quotient = stacking_quotient()
    np.testing.assert_array_equal(states_reaching(quotient, FULL), [True, True, False])
    np.testing.assert_array_equal(states_reaching(quotient, EMPTY), [True, True, False])
    np.testing.assert_array_equal(states_reaching(quotient, GOAL), [True, True, True])
    # Pick loops back to empty: nothing leads to full any more, and full only to the goal.
    no_full = quotient_with([EMPTY, EMPTY, GOAL, FULL])
    np.testing.assert_array_equal(states_reaching(no_full, FULL), [False, True, False, False])
    np.testing.assert_array_equal(states_reaching(no_full, EMPTY), [True, False, False, False])


def test_option_whose_target_the_quotient_cannot_reach_terminates_at_once() -> None:
    oracle = PixelOracle(56)
    reachable = OptionSet.from_quotient(quotient_with([FULL, EMPTY, GOAL, EMPTY]), oracle, tc=0.5, rng=0)
    unreachable = OptionSet.from_quotient(quotient_with([EMPTY, EMPTY, GOAL, FULL]), oracle, tc=0.5, rng=0)
    assert run_option(reachable[FULL])[0] == 1  # a pick
    # No block leads to full: the option hands the episode to the DQN before acting.
    assert run_option(unreachable[FULL])[0] == 0


def test_option_ends_where_its_target_became_unreachable() -> None:
    # The quotient believes a pick leads to EXTRA; the oracle says the hand is full, and from
    # full no block leads to EXTRA: the option ends after its pick, its target unreached.
    option = OptionSet.from_quotient(quotient_with([EXTRA, EMPTY, GOAL, FULL]), PixelOracle(56), tc=0.5, rng=0)[EXTRA]
    steps, obs = run_option(option)
    assert steps == 1 and obs["hand"] == 1
    assert option.policy.abstract_state(obs) == FULL != EXTRA


def test_option_whose_target_never_shows_runs_to_its_cap() -> None:
    # Reachable in the quotient (miss leads to EXTRA) but the oracle never produces its key:
    # the option misses until the cap (the transfer.option_max_length setting).
    quotient = quotient_with([FULL, EXTRA, GOAL, EMPTY])
    for cap in (3, 7):
        option = OptionSet.from_quotient(quotient, PixelOracle(56), tc=0.5, rng=0, max_length=cap)[EXTRA]
        steps, obs = run_option(option)
        assert steps == cap and obs["hand"] == 0


def test_max_length_stops_an_option(options) -> None:
    _, oracle = options
    quotient = stacking_quotient()
    option = OptionSet.from_quotient(quotient, oracle, rng=0, max_length=1)[GOAL]
    env = gym.make("opi/PucksStack3-v0", **KW)
    obs, _ = env.reset(seed=0)
    option.reset()
    obs, *_ = env.step(option.step(obs))
    assert obs["hand"] == 1 and option.step(obs) is None  # stopped before its placement
    option.reset()
    assert option.steps_taken == 0


def test_one_classifier_call_per_option_step(options) -> None:
    option_set, oracle = options
    obs, _ = gym.make("opi/PucksStack3-v0", **KW).reset(seed=0)
    option = option_set[FULL]
    option.reset()
    option.step(obs)  # termination test, action, its block: one forward pass
    assert oracle.calls == 1
    obs2 = {"image": obs["image"] * 2, "hand": obs["hand"]}
    option_set[GOAL].reset()
    option_set[GOAL].step(obs2)
    assert oracle.calls == 2  # a new state is predicted again


def test_option_rejects_bad_parameters(options) -> None:
    option_set, _ = options
    policy = option_set[0].policy
    with pytest.raises(ValueError, match="target must be in"):
        Option(3, policy)
    with pytest.raises(ValueError, match="max_length must be"):
        Option(0, policy, max_length=0)


# ------------------------------------------------------------------- option values
def test_discounted_return_and_monte_carlo_update() -> None:
    values = OptionValues(2, alpha=0.1, epsilon=0.1, gamma=0.9, rng=0)
    assert values.no_option == 2 and values.values.shape == (3,)
    g = values.discounted_return([0.0, 0.0, 10.0])
    assert g == pytest.approx(10 * 0.9**2)
    assert values.update(1, g) == pytest.approx(0.1 * g)
    assert values.update(1, 0.0) == pytest.approx(0.9 * 0.1 * g)
    assert values.update(2, 5.0) == pytest.approx(0.5)
    np.testing.assert_allclose(values.values, [0.0, 0.09 * g, 0.5])
    np.testing.assert_array_equal(values.counts, [0, 2, 1])
    with pytest.raises(ValueError, match="choice must be in"):
        values.update(3, 1.0)


def test_greedy_choice_and_random_ties() -> None:
    greedy = OptionValues(3, **{**REFERENCE, "epsilon": 0.0}, rng=1)
    assert {greedy.choose() for _ in range(200)} == {0, 1, 2, 3}  # all tied at 0
    greedy.values[:] = [0.0, 2.0, 2.0, -1.0]
    assert {greedy.choose() for _ in range(200)} == {1, 2}
    greedy.values[2] = 1.0
    assert {greedy.choose() for _ in range(50)} == {1}


def test_epsilon_greedy_explores_at_rate_epsilon() -> None:
    n, draws, epsilon = 4, 20_000, 0.1
    values = OptionValues(n, **{**REFERENCE, "epsilon": epsilon}, rng=2)
    values.values[3] = 1.0
    counts = np.bincount([values.choose() for _ in range(draws)], minlength=n + 1)
    # Greedy index 3 gets 1 - eps + eps / (n + 1); every other one eps / (n + 1).
    expected = np.full(n + 1, epsilon / (n + 1))
    expected[3] += 1 - epsilon
    np.testing.assert_allclose(counts / draws, expected, atol=4 * np.sqrt(0.1 / draws))


def test_choices_are_seeded() -> None:
    def run(seed: int) -> list[int]:
        values = OptionValues(5, **{**REFERENCE, "epsilon": 0.5}, rng=seed)
        return [values.choose() for _ in range(100)]

    assert run(7) == run(7)
    assert run(7) != run(8)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"num_options": -1}, "num_options"),
        ({"num_options": 2, "alpha": 0.0}, "alpha"),
        ({"num_options": 2, "epsilon": 1.5}, "epsilon"),
        ({"num_options": 2, "gamma": -0.1}, "gamma"),
    ],
)
def test_option_values_reject_bad_parameters(kwargs, match) -> None:
    with pytest.raises(ValueError, match=match):
        OptionValues(**{**REFERENCE, **kwargs})
