"""Training a target task with options and the two DQN baselines (SPEC 5, Table 1)."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.env_util import make_vec_env
from stacking import EMPTY, FULL, GOAL, PICK, STACK, PixelOracle, stacking_quotient  # noqa: F401

import opi_runner  # noqa: F401  (registers the opi/ envs)
from opi_runner.classifiers.drn import DRNBlockClassifier
from opi_runner.dqn import DQNConfig, make_dqn
from opi_runner.experience import collect_random
from opi_runner.opi import OPIConfig, online_partition_iteration
from opi_runner.quotient import QuotientMDP
from opi_runner.transfer.metrics import steps_to_success_rate
from opi_runner.transfer.options import OptionValues
from opi_runner.transfer.train import (
    OptionsDQN,
    TransferConfig,
    TransferSource,
    load_source_weights,
    train_on_target,
)

KW = {"num_cells": 2, "cell_size": 28}  # 56x56 with the finer network (SPEC 8)
SIZE = 56
STACK2, STACK3 = "opi/PucksStack2-v0", "opi/PucksStack3-v0"
# No gradient step (learning_starts beyond the run): SB3 acts uniformly at random, cheaply.
NO_UPDATES = DQNConfig(second_stride=1, optimizer="adam", learning_starts=100_000, buffer_size=1000)
# A few cheap gradient steps.
FEW_UPDATES = dataclasses.replace(NO_UPDATES, learning_starts=40, batch_size=8, train_freq=8, exploration_steps=200)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


ORACLE = TransferSource(stacking_quotient(), PixelOracle(SIZE), tc=0.5)


def train(method, env_id=STACK3, dqn=NO_UPDATES, steps=200, seed=0, source=TransferSource(), **settings):
    """train_on_target on CPU; ``settings`` are TransferConfig fields."""
    config = TransferConfig(method=method, steps=steps, **settings)
    return train_on_target(config, source, env_id, KW, dqn, seed=seed, device="cpu")


def oracle_run(env_id=STACK3, config=NO_UPDATES, steps=200, seed=0, **settings):
    settings.setdefault("option_epsilon", 1.0)  # every option gets tried
    return train("options", env_id, config, steps, seed, ORACLE, **settings)


def sample_observations(seed: int, n: int = 4) -> dict[str, th.Tensor]:
    env = gym.make(STACK3, **KW)
    obs = [env.reset(seed=seed + i)[0] for i in range(n)]
    return {
        "image": th.as_tensor(np.stack([o["image"] for o in obs])),
        "hand": th.as_tensor(np.array([int(o["hand"]) for o in obs])),
    }


# ------------------------------------------------------------------ options agent
def test_option_actions_enter_the_replay_buffer_as_the_dqn_pixel_index() -> None:
    result = oracle_run(steps=200)
    model = result.model
    assert isinstance(model, OptionsDQN)
    actors = np.asarray(model.step_actors)
    assert len(actors) == 200 and (actors >= 0).sum() > 5
    buffer = model.replay_buffer
    actions = buffer.actions[:200, 0, 0].astype(np.int64)
    image = buffer.observations["image"][:200, 0, 0].reshape(200, -1)
    hand = buffer.observations["hand"][:200, 0, 0]
    next_hand = buffer.next_observations["hand"][:200, 0, 0]
    on_puck = image[np.arange(200), actions] > 0
    option_step = actors >= 0
    # Each option action is a puck pixel of the stored state (what the oracle predicts) ...
    assert on_puck[option_step].all()
    # ... and the env read the stored index as that pixel: every option pick succeeded.
    picks = option_step & (hand == 0)
    assert picks.any() and (next_hand[picks] == 1).all()
    # Random DQN warm-up actions rarely hit a puck: the check above is not vacuous.
    assert on_puck[~option_step].mean() < 0.3


def test_options_run_their_length_then_the_dqn_acts() -> None:
    result = oracle_run(steps=400)
    model = result.model
    assert len(result.episode_options) == len(result.episode_end_steps) == 20
    # The hand-empty target holds at the start (0 steps), hand-full is one pick away, and the
    # source goal is a pick and a placement away (stack 3 does not end there).
    expected = {-1: 0, EMPTY: 0, FULL: 1, GOAL: 2}
    assert set(result.episode_options) == set(expected)
    for option, steps in zip(result.episode_options, result.episode_option_steps):
        assert steps == expected[int(option)]
    # Per episode, the option acts first and the DQN afterwards.
    actors = np.asarray(model.step_actors).reshape(20, 20)
    for row, option, steps in zip(actors, result.episode_options, result.episode_option_steps):
        np.testing.assert_array_equal(row, [option] * steps + [-1] * (20 - steps))


def test_option_values_are_the_monte_carlo_estimates_of_the_episode_returns() -> None:
    result = oracle_run(env_id=STACK2, steps=300, option_epsilon=0.2)
    model = result.model
    replay = OptionValues(len(model.option_set), alpha=0.1, epsilon=0.2, gamma=0.9)
    for choice, rewards_len, success in zip(model.episode_choices, result.episode_lengths, result.episode_successes):
        rewards = np.zeros(rewards_len)
        rewards[-1] = 10.0 if success else 0.0
        replay.update(choice, replay.discounted_return(rewards))
    np.testing.assert_allclose(result.option_values, replay.values)
    np.testing.assert_allclose(
        model.episode_discounted_returns, 10 * 0.9 ** (result.episode_lengths - 1) * result.episode_successes
    )
    # The goal option of the source (a 2-stack) solves stack 2 and becomes the greedy choice.
    assert int(np.argmax(result.option_values)) == GOAL


@pytest.mark.parametrize("stop_at_target", [False, True])
def test_every_finished_episode_has_its_option_record(stop_at_target: bool) -> None:
    result = oracle_run(
        env_id=STACK2, steps=300, option_epsilon=0.0, window=10, rate=0.8, stop_at_target=stop_at_target
    )
    model = result.model
    episodes = len(result.episode_end_steps)
    assert episodes > 10
    for name in ("episode_returns", "episode_lengths", "episode_successes", "episode_options", "episode_option_steps"):
        assert len(getattr(result, name)) == episodes, name
    assert len(model.episode_choices) == len(model.episode_discounted_returns) == episodes
    # Every episode updated its option value, the one training stopped in included.
    assert model.option_values.counts.sum() == episodes
    if stop_at_target:
        assert result.num_timesteps == result.episode_end_steps[-1] == result.steps_to_80pct < 300
    else:
        assert result.num_timesteps == 300


def test_episodes_and_the_metric_are_consistent() -> None:
    result = oracle_run(env_id=STACK2, steps=300, option_epsilon=0.0, window=10, rate=0.8)
    assert result.steps_to_80pct is not None  # the goal option succeeds in 2 steps
    assert result.steps_to_80pct == steps_to_success_rate(
        result.episode_end_steps, result.episode_successes, window=10, rate=0.8
    )
    np.testing.assert_array_equal(result.episode_end_steps, np.cumsum(result.episode_lengths))
    np.testing.assert_allclose(result.episode_returns, 10.0 * result.episode_successes)
    assert result.summary()["reached"] == 1.0
    strict = oracle_run(env_id=STACK2, steps=300, option_epsilon=0.0, window=10, rate=1.0)
    assert strict.steps_to_80pct == steps_to_success_rate(
        strict.episode_end_steps, strict.episode_successes, window=10, rate=1.0
    )


def test_stop_at_target_ends_the_run_where_the_metric_is_reached() -> None:
    full = oracle_run(env_id=STACK2, steps=300, option_epsilon=0.0, window=10, rate=0.8)
    stopped = oracle_run(env_id=STACK2, steps=300, option_epsilon=0.0, window=10, rate=0.8, stop_at_target=True)
    assert full.steps_to_80pct is not None and full.num_timesteps == 300
    assert stopped.steps_to_80pct == full.steps_to_80pct  # same seed, same run up to the stop
    assert stopped.num_timesteps == stopped.steps_to_80pct < 300
    assert stopped.episode_end_steps[-1] == stopped.steps_to_80pct
    # Never reached: the flag changes nothing.
    never = oracle_run(
        env_id=STACK2, steps=120, option_epsilon=0.0, window=10, rate=1.0, stop_at_target=True, option_max_length=1
    )
    assert never.steps_to_80pct is None and never.num_timesteps == 120


def test_options_agent_follows_the_baseline_epsilon_schedule() -> None:
    # The transfer's own schedule, not the DQN config's (the source collection's, 40 000 here).
    assert NO_UPDATES.exploration_steps != 100
    options = oracle_run(steps=150, exploration_steps=100)
    baseline = train("baseline", steps=150, exploration_steps=100)
    np.testing.assert_array_equal(options.epsilon, baseline.epsilon)
    np.testing.assert_array_equal(options.epsilon_step, np.arange(1, 151))
    # Recorded at each step before SB3 moves the schedule on: step k acts with the epsilon
    # after k - 1 steps, linear from 1.0 to 0.1 over 100 steps.
    done = options.epsilon_step - 1
    np.testing.assert_allclose(options.epsilon, np.maximum(1.0 - 0.9 * done / 100, 0.1))


def test_options_agent_saves_as_a_plain_dqn(tmp_path) -> None:
    model = oracle_run(steps=40).model
    model.save(tmp_path / "dqn.zip")  # the options (source classifier) are left out
    loaded = DQN.load(tmp_path / "dqn.zip", device="cpu")
    assert type(loaded) is DQN
    obs = sample_observations(seed=9)
    with th.no_grad():
        assert th.equal(loaded.q_net(obs), model.q_net(obs))


def test_same_seed_same_run() -> None:
    first, second, other = (oracle_run(config=FEW_UPDATES, steps=120, seed=s, option_epsilon=0.5) for s in (3, 3, 4))
    assert first.model._n_updates > 5 and len(first.loss) > 0
    for name in ("episode_end_steps", "episode_successes", "episode_options", "option_values", "loss"):
        np.testing.assert_array_equal(getattr(first, name), getattr(second, name))
    np.testing.assert_array_equal(first.model.replay_buffer.actions, second.model.replay_buffer.actions)
    for p, q in zip(first.model.policy.parameters(), second.model.policy.parameters()):
        assert th.equal(p, q)
    assert not np.array_equal(first.model.replay_buffer.actions, other.model.replay_buffer.actions)


# ------------------------------------------------------------------ baselines
@pytest.fixture(scope="module")
def source_dqn(tmp_path_factory):
    """An SB3 DQN of the source task saved as the collect stage does (weights of seed 123)."""
    model = make_dqn(make_vec_env(STACK2, n_envs=1, seed=123, env_kwargs=KW), NO_UPDATES, seed=123, device="cpu")
    path = tmp_path_factory.mktemp("source") / "dqn.zip"
    model.save(path)
    return model, path


def test_share_weights_starts_from_the_source_q_values(source_dqn) -> None:
    source, path = source_dqn
    shared = train("share_weights", steps=60, source=TransferSource(dqn_path=path))
    baseline = train("baseline", steps=60)
    obs = sample_observations(seed=50)
    with th.no_grad():
        q_source = source.q_net(obs)
        assert th.allclose(shared.model.q_net(obs), q_source)
        assert th.allclose(shared.model.q_net_target(obs), q_source)
        assert not th.allclose(baseline.model.q_net(obs), q_source)
    for result in (shared, baseline):
        assert result.epsilon[0] == 1.0  # exploration starts over
        assert result.model.replay_buffer.pos == 60  # only the target's own transitions
        assert result.method in ("share_weights", "baseline")
        np.testing.assert_array_equal(result.episode_options, -1)
        assert result.option_values is None


def test_baseline_trains_and_records_episodes() -> None:
    result = train("baseline", STACK2, FEW_UPDATES, 96)  # 12 rollouts of 8
    assert result.model._n_updates > 0 and len(result.loss) == len(result.loss_step) > 0
    np.testing.assert_array_equal(result.episode_end_steps, np.cumsum(result.episode_lengths))
    assert result.num_timesteps == 96 and len(result.epsilon) == 96


def test_source_weights_of_another_network_are_refused(source_dqn, tmp_path) -> None:
    _, path = source_dqn
    coarse = dataclasses.replace(NO_UPDATES, second_stride=2)  # same weight shapes, other strides
    model = make_dqn(make_vec_env(STACK3, n_envs=1, seed=0, env_kwargs=KW), coarse, seed=0, device="cpu")
    with pytest.raises(ValueError, match="conv_layers"):
        load_source_weights(model, path)
    bigger = make_dqn(make_vec_env(STACK3, n_envs=1, seed=0), NO_UPDATES, seed=0, device="cpu")  # 112x112
    with pytest.raises(ValueError, match="observation shapes"):
        load_source_weights(bigger, path)


# ------------------------------------------------------------------ bad input
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"method": "nope"}, "method must be one of"),
        ({"steps": 0}, "steps"),
        ({"exploration_steps": 0}, "exploration_steps"),
        ({"option_alpha": 0.0}, "option_alpha"),
        ({"option_epsilon": 2.0}, "option_epsilon"),
        ({"option_gamma": 1.5}, "option_gamma"),
        ({"option_max_length": 0}, "option_max_length"),
        ({"window": 0}, "window"),
        ({"rate": 0.0}, "rate"),
    ],
)
def test_transfer_config_rejects_bad_values(kwargs, match) -> None:
    with pytest.raises(ValueError, match=match):
        TransferConfig(**kwargs)


def test_options_plan_with_the_sources_discount() -> None:
    """The options' value iteration uses ``TransferSource.gamma`` (the pipeline's ``plan.gamma``)."""
    quotient = ORACLE.quotient
    for gamma in (0.5, 0.99):
        model = train("options", steps=5, source=dataclasses.replace(ORACLE, gamma=gamma)).model
        for option in model.option_set:
            np.testing.assert_allclose(option.policy.q_values, quotient.plan_to(option.target, gamma=gamma))


def test_train_on_target_rejects_missing_or_mismatched_sources() -> None:
    with pytest.raises(ValueError, match="needs the source quotient"):
        train("options", steps=10)
    with pytest.raises(ValueError, match="needs the source dqn_path"):
        train("share_weights", steps=10)
    with pytest.raises(ValueError, match="n_envs = 1"):
        train("options", dqn=dataclasses.replace(NO_UPDATES, n_envs=2), steps=10, source=ORACLE)
    with pytest.raises(ValueError, match="tc must be in"):
        train("options", steps=10, source=dataclasses.replace(ORACLE, tc=1.5))
    with pytest.raises(ValueError, match="gamma must be in"):
        train("options", steps=10, source=dataclasses.replace(ORACLE, gamma=1.0))
    with pytest.raises(ValueError, match="scores 3136 actions"):
        train_on_target(TransferConfig(steps=10), ORACLE, STACK3, None, NO_UPDATES, seed=0)  # 112x112
    with pytest.raises(ValueError, match="method must be one of"):
        train("dqn", steps=10)


# ------------------------------------------------------------------ a real source
@pytest.fixture(scope="module")
def stack2_partition():
    """OPI with a small DRN on a small mixed dataset of 2-puck stacking at 56x56."""
    env = gym.make(STACK2, **KW)
    base = env.unwrapped

    def mixed(obs, rng):
        if rng.random() < 0.5:
            return int(rng.choice(np.flatnonzero(base.successful_action_mask())))
        return int(rng.integers(SIZE * SIZE))

    store = collect_random(env, 400, seed=0, policy=mixed)
    result = online_partition_iteration(
        store,
        lambda: DRNBlockClassifier(filters=8, steps=40, batch_size=16, eval_every=40, device="cpu"),
        OPIConfig(ta=20, tc=0.9, max_blocks=6, max_iterations=1),
        seed=0,
    )
    return QuotientMDP.from_partition(result), result.classifier


def test_options_from_a_real_opi_source_end_to_end(stack2_partition) -> None:
    quotient, classifier = stack2_partition
    result = train(
        "options", STACK3, FEW_UPDATES, 160, 0, TransferSource(quotient, classifier, 0.9), option_epsilon=0.5
    )
    n = quotient.num_states
    np.testing.assert_array_equal(result.option_targets, np.arange(n))
    assert result.option_values.shape == (n + 1,)
    assert len(result.episode_end_steps) == 8 and result.model._n_updates > 0
    assert set(result.episode_options) <= set(range(-1, n)) and (result.episode_options >= 0).any()
    # Steps of the episode still running at the budget's end belong to no episode record.
    actors = np.asarray(result.model.step_actors)[: int(result.episode_end_steps[-1])]
    assert (actors >= 0).sum() == result.episode_option_steps.sum()
    assert result.steps_to_80pct == steps_to_success_rate(result.episode_end_steps, result.episode_successes)
