"""The fully convolutional DQN policy and the DQN collection (SPEC 2 and 8)."""

from __future__ import annotations

from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import DQN
from stable_baselines3.common.buffers import DictReplayBuffer

from opi_runner.dqn import (
    PAPER_CONV_LAYERS,
    DQNConfig,
    FCNDQNPolicy,
    FCNQNetwork,
    FCNQValues,
    collect_with_dqn,
    conv_layers_with_output_stride,
    greedy_success_rate,
    make_dqn,
    pucks_hit,
    reachable_action_mask,
)
from opi_runner.envs.pucks_world import PucksWorldEnv

# Small pucks world for the SB3 runs: 32x32 with 4x4 Q-maps keeps a gradient step cheap.
SMALL_ID = "opi/PucksStack2-v0"
SMALL = {"num_cells": 2, "cell_size": 16, "radius_range": (5, 7)}


def small_env() -> PucksWorldEnv:
    return gym.make(SMALL_ID, **SMALL).unwrapped


pytestmark = pytest.mark.usefixtures("one_torch_thread")


FINE = conv_layers_with_output_stride(4)


# ------------------------------------------------------------------------- network


@pytest.mark.parametrize(
    ("size", "layers", "map_size"),
    [(112, PAPER_CONV_LAYERS, 14), (56, PAPER_CONV_LAYERS, 7), (56, FINE, 14), (100, PAPER_CONV_LAYERS, 13)],
)
def test_q_values_have_one_entry_per_pixel(size, layers, map_size):
    net = FCNQNetwork(size, layers)
    image = th.rand(3, 1, size, size)
    assert net.map_size == map_size
    assert net.coarse_maps(image).shape == (3, 2, map_size, map_size)
    assert net(image, th.tensor([0, 1, 0])).shape == (3, size * size)


def test_hand_state_selects_the_q_map():
    th.manual_seed(0)
    net = FCNQNetwork(56, FINE)
    image = th.rand(2, 1, 56, 56)
    with th.no_grad():
        maps = net.upsample(net.coarse_maps(image)).flatten(start_dim=2)  # (2, 2, S*S)
        empty = net(image, th.tensor([0, 0]))
        full = net(image, th.tensor([1, 1]))
        mixed = net(image, th.tensor([1, 0]))
    th.testing.assert_close(empty, maps[:, 0])
    th.testing.assert_close(full, maps[:, 1])
    th.testing.assert_close(mixed, th.stack([maps[0, 1], maps[1, 0]]))
    assert not th.allclose(empty, full)


def test_sb3_q_values_accept_env_and_replay_hand_layouts():
    env = small_env()
    q = FCNQValues(env.observation_space, env.action_space, conv_layers=FINE)
    image = th.rand(2, 1, 32, 32)
    expected = q.fcn(image, th.tensor([1, 0]))
    # VecEnv observations give the hand as (batch,), SB3's replay buffer as (batch, 1).
    for hand in (th.tensor([1.0, 0.0]), th.tensor([[1.0], [0.0]])):
        th.testing.assert_close(q({"image": image, "hand": hand}), expected)


def test_greedy_ties_are_broken_at_random():
    env = small_env()
    q = FCNQValues(env.observation_space, env.action_space, conv_layers=FINE)
    obs = {"image": th.zeros(400, 1, 32, 32), "hand": th.zeros(400)}
    values = th.zeros(400, 32 * 32)
    values[:, [10, 500, 1000]] = 1.0
    q.forward = lambda _: values  # fixed Q-values: three tied maxima
    th.manual_seed(0)
    actions = q._predict(obs).numpy()
    assert set(np.unique(actions)) == {10, 500, 1000}
    assert min(np.bincount(actions)[[10, 500, 1000]]) > 80
    values[:, 500] = 1.0 + 1e-4  # a unique maximum is always taken
    assert np.all(q._predict(obs).numpy() == 500)


def test_invalid_networks_and_spaces_raise():
    with pytest.raises(ValueError, match="output_stride"):
        conv_layers_with_output_stride(3)
    with pytest.raises(ValueError, match="2 filters"):
        FCNQNetwork(56, ((32, 8, 4), (4, 1, 1)))
    with pytest.raises(ValueError, match="image_size"):
        FCNQNetwork(0)
    env = small_env()
    with pytest.raises(ValueError, match="action_space"):
        FCNQValues(env.observation_space, spaces.Discrete(10))
    with pytest.raises(ValueError, match="observation_space"):
        FCNQValues(spaces.Box(0, 1, (1, 32, 32)), env.action_space)


# ------------------------------------------------------------------------- reachable actions


def _greedy_pixels(net: FCNQNetwork, maps: th.Tensor, gen: th.Generator) -> np.ndarray:
    """Greedy pixel of each coarse map, ties broken at random like the policy does."""
    hits = []
    for chunk in maps.split(1024):
        with th.no_grad():
            values = net.upsample(chunk).flatten(start_dim=1)
        scores = th.rand(values.shape, generator=gen, dtype=values.dtype)
        scores[values < values.max(dim=1, keepdim=True).values] = -1.0
        hits.append(scores.argmax(dim=1).numpy())
    return np.concatenate(hits)


@pytest.mark.parametrize(
    ("size", "layers", "both_ways"),
    [(56, PAPER_CONV_LAYERS, True), (56, FINE, True), (112, PAPER_CONV_LAYERS, False)],
)
def test_reachable_mask_is_the_set_of_greedy_pixels(size, layers, both_ways):
    net = FCNQNetwork(size, layers)
    mask = reachable_action_mask(net).reshape(-1)
    h = net.map_size
    gen = th.Generator().manual_seed(1)
    # Random maps, and sharp peaks at every node over random neighbours.
    random_maps = th.randn(1000, 1, h, h, generator=gen, dtype=th.float64)
    repeats = 64 if both_ways else 2
    peaks = th.eye(h * h, dtype=th.float64).reshape(h * h, 1, h, h).repeat(repeats, 1, 1, 1) * 5.0
    peaks = peaks + th.rand(peaks.shape, generator=gen, dtype=th.float64)
    hits = np.concatenate([_greedy_pixels(net, random_maps, gen), _greedy_pixels(net, peaks, gen)])
    assert mask[hits].all()  # no greedy action outside the mask
    if both_ways:  # and every pixel of the mask is some map's greedy action
        assert np.array_equal(np.isin(np.arange(size * size), hits), mask)
    assert not mask.all()


def _start_layouts(num_cells: int, cell_size: int, count: int):
    """Puck centres and radii of ``count`` start states of 3-puck stacking (SPEC 1.1)."""
    env = PucksWorldEnv(task="stack", num_pucks=3, num_cells=num_cells, cell_size=cell_size)
    for seed in range(count):
        env.reset(seed=seed)
        pucks = np.array([puck for stack in env.get_layout().stacks for puck in stack])
        yield pucks[:, :2], pucks[:, 2]


@pytest.mark.parametrize(
    ("num_cells", "cell_size", "layers", "covers"),
    [
        (4, 28, PAPER_CONV_LAYERS, True),  # 112x112, radii 7-11
        (4, 14, FINE, True),  # 56x56, radii 4-6, second conv stride 1
        # SPEC 8: the paper's network at 56x56 leaves some pucks without a greedy action.
        (4, 14, PAPER_CONV_LAYERS, False),
    ],
)
def test_reachable_actions_cover_every_puck(num_cells, cell_size, layers, covers):
    mask = reachable_action_mask(FCNQNetwork(num_cells * cell_size, layers))
    hit = np.array([pucks_hit(mask, c, r).all() for c, r in _start_layouts(num_cells, cell_size, 300)])
    assert hit.all() == covers
    if not covers:
        assert 0.05 < 1 - hit.mean() < 0.95


@pytest.mark.parametrize(
    ("num_cells", "cell_size", "layers", "num_pucks"),
    [
        (4, 28, PAPER_CONV_LAYERS, 2),
        (4, 28, PAPER_CONV_LAYERS, 3),
        (4, 14, FINE, 3),
    ],
)
def test_every_action_type_of_visited_states_has_a_greedy_pixel(num_cells, cell_size, layers, num_pucks):
    """Along a walk through stacking states, each ground-truth label present has a reachable pixel."""
    mask = reachable_action_mask(FCNQNetwork(num_cells * cell_size, layers)).reshape(-1)
    env = PucksWorldEnv(task="stack", num_pucks=num_pucks, num_cells=num_cells, cell_size=cell_size)
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    labels_seen = set()
    for step in range(2000):
        if step % 10 == 0:
            labels = env.label_all_actions()
            assert set(np.unique(labels[mask])) == set(np.unique(labels))
            labels_seen |= set(np.unique(labels))
        succeeding = np.flatnonzero(env.successful_action_mask())
        # Mostly successful actions, so that the walk builds stacks.
        action = rng.choice(succeeding) if rng.random() < 0.7 else rng.integers(env.action_space.n)
        _, _, terminated, truncated, _ = env.step(int(action))
        if terminated or truncated:
            env.reset()
    assert labels_seen == set(range(len(env.label_names)))


def test_pucks_hit_uses_the_strict_disc():
    mask = np.zeros((10, 10), bool)
    mask[2, 5] = True
    assert pucks_hit(mask, np.array([[2, 8], [2, 7]]), np.array([3, 3])).tolist() == [False, True]
    with pytest.raises(ValueError, match="same length"):
        pucks_hit(mask, np.zeros((2, 2)), np.ones(3))


# ------------------------------------------------------------------------- SB3 and collection


def test_sb3_dqn_learns_with_the_fcn_policy():
    env = small_env()
    config = DQNConfig(total_steps=100, learning_starts=60, optimizer="adam")
    model = make_dqn(env, config, seed=0, device="cpu")
    assert isinstance(model.policy, FCNDQNPolicy)
    assert isinstance(model.replay_buffer, DictReplayBuffer)
    assert isinstance(model.q_net, FCNQValues) and isinstance(model.q_net_target, FCNQValues)
    before = [p.detach().clone() for p in model.q_net.parameters()]
    model.learn(100)
    assert model._n_updates == 100 - 60
    assert any(not th.equal(a, b) for a, b in zip(before, model.q_net.parameters()))
    # The target network started as a copy and was copied again at step 100.
    assert any(not th.equal(a, b) for a, b in zip(before, model.q_net_target.parameters()))
    action, _ = model.predict(env.reset(seed=0)[0], deterministic=True)
    assert 0 <= int(action) < 32 * 32


def test_saved_model_loads_with_the_same_q_values(tmp_path):
    env = small_env()
    config = DQNConfig(second_stride=1, optimizer="momentum")
    model = make_dqn(env, config, seed=0, device="cpu")
    model.save(tmp_path / "dqn.zip")
    loaded = DQN.load(tmp_path / "dqn.zip", device="cpu")
    assert loaded.policy.conv_layers == config.network_layers()
    assert type(loaded.policy.optimizer) is th.optim.SGD
    obs, _ = env.reset(seed=1)
    tensor, _ = model.policy.obs_to_tensor(obs)
    with th.no_grad():
        th.testing.assert_close(loaded.q_net(tensor), model.q_net(tensor))


def test_config_conv_layers_replace_the_papers():
    layers = ((16, 8, 4), (32, 3, 1), (2, 1, 1))
    config = DQNConfig(conv_layers=[list(layer) for layer in layers])  # lists, as from a YAML file
    assert config.conv_layers == layers and config.network_layers() == layers
    model = make_dqn(small_env(), config, seed=0, device="cpu")
    assert model.policy.conv_layers == layers
    assert DQNConfig(second_stride=1).network_layers() == FINE


@pytest.mark.parametrize(("optimizer", "cls"), [("momentum", th.optim.SGD), ("adam", th.optim.Adam)])
def test_optimizer_choice(optimizer, cls):
    model = make_dqn(small_env(), DQNConfig(optimizer=optimizer), seed=0, device="cpu")
    assert type(model.policy.optimizer) is cls
    assert model.policy.optimizer.defaults["lr"] == pytest.approx(1e-4)
    if optimizer == "momentum":
        assert model.policy.optimizer.defaults["momentum"] == pytest.approx(0.9)


@pytest.mark.parametrize(
    "bad",
    [
        dict(optimizer="rmsprop"),
        dict(gamma=1.5),
        dict(buffer_size=0),
        dict(second_stride=3),
        dict(explore_succeed_prob=2.0),
        dict(learning_starts=-1),
        dict(n_envs=0),
        dict(exploration_final_eps=2.0),
        dict(conv_layers=((16, 8, 4), (3, 1, 1))),
        dict(conv_layers=((16, 8, 0), (2, 1, 1))),
    ],
)
def test_invalid_config_raises(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        DQNConfig(**bad)


def _equal_obs(a: dict, b: dict, i: int, j: int) -> bool:
    return all(np.array_equal(a[k][i], b[k][j]) for k in a)


def _check_store(store, n_envs: int) -> None:
    obs, nxt = store.observations, store.next_observations
    done = store.terminated | store.truncated
    n = len(store)
    for i in range(n - n_envs):
        j = i + n_envs  # the same env's next transition
        assert store.is_start[j] == done[i]
        if not done[i]:
            assert _equal_obs(nxt, obs, i, j)
    # A start state holds every puck on the ground with an empty hand.
    assert np.all(obs["image"][store.is_start].max(axis=(1, 2, 3)) == 1.0)
    assert np.all(obs["hand"][store.is_start] == 0)
    # The goal's observation (a stack of two, hand empty) survives SB3's auto-reset.
    goal = np.nonzero(store.terminated)[0]
    assert len(goal) > 0
    for i in goal:
        assert nxt["image"][i].max() == 2.0 and nxt["hand"][i] == 0
        if i + n_envs < n:  # the next row starts a new episode
            assert not _equal_obs(nxt, obs, i, i + n_envs)
    assert np.all(store.rewards[store.terminated] == 10.0)
    assert np.all(store.rewards[~store.terminated] == 0.0)
    # Truncation comes from the env's own flag, after its 20 steps.
    assert store.truncated.any()


def test_collect_with_dqn_returns_consistent_last_transitions():
    config = DQNConfig(total_steps=400, learning_starts=340, exploration_steps=400)
    store, model, metrics = collect_with_dqn(SMALL_ID, SMALL, config, seed=3, last_n=300, device="cpu")
    assert len(store) == 300 and isinstance(model, DQN)
    assert store.observations["image"].shape == (300, 1, 32, 32)
    assert store.env_id == SMALL_ID and store.env_kwargs["cell_size"] == 16
    _check_store(store, n_envs=1)
    names = small_env().label_names
    assert store.labels is not None and set(np.unique(store.labels)) <= set(range(len(names)))
    # Labels follow the transitions: a successful pick fills the hand.
    picked = store.labels == names.index("pick a ground puck")
    assert picked.any() and np.all(store.next_observations["hand"][picked] == 1)
    # Metrics: one entry per episode, per update and per step.
    ends = metrics["step"]
    assert np.all(np.diff(ends) > 0) and ends[-1] <= 400
    assert metrics["episode_success"].sum() >= store.terminated.sum()
    assert np.array_equal(metrics["episode_reward"] == 10.0, metrics["episode_success"])
    assert np.all(metrics["episode_length"][~metrics["episode_success"]] == 20)
    assert len(metrics["loss"]) == 400 - 340 and np.all(metrics["loss_step"] > 340)
    assert np.array_equal(metrics["epsilon_step"], np.arange(1, 401))
    np.testing.assert_allclose(metrics["epsilon"], 1.0 - 0.9 * (metrics["epsilon_step"] - 1) / 400, atol=1e-9)


def test_long_runs_thin_the_loss_and_epsilon_series():
    config = DQNConfig(total_steps=2100, learning_starts=2000, exploration_steps=2100)
    _, model, metrics = collect_with_dqn(SMALL_ID, SMALL, config, seed=0, last_n=10, device="cpu")
    # 2100 steps -> every 2nd step and the mean of every 2 updates.
    assert np.array_equal(metrics["epsilon_step"], np.arange(1, 2101, 2))
    np.testing.assert_allclose(metrics["epsilon"], 1.0 - 0.9 * (metrics["epsilon_step"] - 1) / 2100, atol=1e-9)
    assert model._n_updates == 100 and len(metrics["loss"]) == 50
    assert np.array_equal(metrics["loss_step"], np.arange(2002, 2101, 2))


def test_collect_with_dqn_vectorised_envs():
    config = DQNConfig(total_steps=300, learning_starts=280, n_envs=2)
    store, _, metrics = collect_with_dqn(SMALL_ID, SMALL, config, seed=0, last_n=250, device="cpu")
    assert len(store) == 250
    _check_store(store, n_envs=2)
    assert metrics["num_timesteps"] == 300


def test_guided_exploration_takes_state_changing_actions():
    # Warm-up only: every action is exploratory, so with probability 1 every action succeeds,
    # and a successful pick or place toggles the hand.
    guided = DQNConfig(total_steps=120, learning_starts=1000, explore_succeed_prob=1.0)
    runs = [collect_with_dqn(SMALL_ID, SMALL, guided, seed=3, last_n=120, device="cpu")[0] for _ in range(2)]
    assert np.all(runs[0].next_observations["hand"] != runs[0].observations["hand"])
    assert np.array_equal(runs[0].actions, runs[1].actions)  # seeded
    uniform = collect_with_dqn(
        SMALL_ID, SMALL, replace(guided, explore_succeed_prob=0.0), seed=3, last_n=120, device="cpu"
    )[0]
    assert np.mean(uniform.next_observations["hand"] != uniform.observations["hand"]) < 0.5


def test_collect_with_dqn_is_seeded():
    config = DQNConfig(total_steps=100, learning_starts=70)
    runs = [collect_with_dqn(SMALL_ID, SMALL, config, seed=s, last_n=80, device="cpu") for s in (7, 7, 8)]
    (a, _, ma), (b, _, mb), (c, _, _) = runs
    for name in ("actions", "rewards", "terminated", "is_start", "labels"):
        assert np.array_equal(getattr(a, name), getattr(b, name))
    assert np.array_equal(a.observations["image"], b.observations["image"])
    assert np.array_equal(ma["loss"], mb["loss"]) and len(ma["loss"]) == 30
    assert not np.array_equal(a.actions, c.actions)


def test_collect_with_dqn_rejects_bad_last_n():
    with pytest.raises(ValueError, match="last_n"):
        collect_with_dqn(SMALL_ID, SMALL, DQNConfig(total_steps=10), seed=0, last_n=0)


class _FixedAction:
    """A stand-in model for ``evaluate_policy``: always the same action."""

    def __init__(self, action: int) -> None:
        self.action = action

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        return np.full(len(observation), self.action), state


def test_greedy_success_rate_counts_goal_episodes_only():
    # One row "SG": moving right (2) reaches the goal at once; moving left (0) never does and
    # the episode is truncated after 100 steps (a truncation is not a success).
    kwargs = {"desc": ["SG"], "is_slippery": False}
    assert greedy_success_rate(_FixedAction(2), "FrozenLake-v1", kwargs, episodes=4, seed=0) == 1.0
    assert greedy_success_rate(_FixedAction(0), "FrozenLake-v1", kwargs, episodes=2, seed=0) == 0.0
    assert np.isnan(greedy_success_rate(_FixedAction(2), "FrozenLake-v1", kwargs, episodes=0, seed=0))


def test_collect_with_dqn_reports_the_greedy_success_rate():
    config = DQNConfig(total_steps=80, learning_starts=70, eval_episodes=3)
    _, _, metrics = collect_with_dqn(SMALL_ID, SMALL, config, seed=0, last_n=10, device="cpu")
    assert metrics["greedy_success_rate"] in (0.0, 1 / 3, 2 / 3, 1.0)
    _, _, skipped = collect_with_dqn(SMALL_ID, SMALL, replace(config, eval_episodes=0), seed=0, last_n=10, device="cpu")
    assert np.isnan(skipped["greedy_success_rate"])
