"""The fully convolutional DQN policy and the DQN collection (SPEC 2 and 8)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from gymnasium.envs.registration import register, registry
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
    make_dqn,
    pucks_hit,
    reachable_action_mask,
)


class StandInPucks(gym.Env):
    """Two pucks, stack them: the pucks world's spaces and rules in miniature (test only)."""

    def __init__(self, size: int = 56, radius: int = 5) -> None:
        self.size, self.radius = size, radius
        self.observation_space = spaces.Dict(
            {"image": spaces.Box(0.0, 2.0, (1, size, size), np.float32), "hand": spaces.Discrete(2)}
        )
        self.action_space = spaces.Discrete(size * size)
        self.yy, self.xx = np.mgrid[:size, :size]

    def _obs(self) -> dict:
        image = np.zeros((1, self.size, self.size), np.float32)
        for k, (y, x) in enumerate(self.pucks):
            if k != self.held:
                image[0][(self.yy - y) ** 2 + (self.xx - x) ** 2 < self.radius**2] = self.heights[k]
        return {"image": image, "hand": int(self.held is not None)}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        r, s = self.radius, self.size
        while True:
            self.pucks = [tuple(int(v) for v in self.np_random.integers(r, s - r, 2)) for _ in range(2)]
            if np.hypot(*np.subtract(*self.pucks)) > 2 * r:
                break
        self.heights, self.held, self.t = [1, 1], None, 0
        return self._obs(), {}

    def step(self, action):
        y, x = divmod(int(action), self.size)
        self.t += 1
        r, label, done = self.radius, 3, False
        inside = [(y - py) ** 2 + (x - px) ** 2 < r * r for py, px in self.pucks]
        if self.held is None:
            if any(inside):
                self.held, label = int(np.argmax(inside)), 0
        else:
            other = 1 - self.held
            if inside[other]:
                self.pucks[self.held], self.heights[self.held] = (y, x), 2
                self.held, label, done = None, 2, True
            elif r <= y < self.size - r and r <= x < self.size - r and np.hypot(y - self.pucks[other][0], x - self.pucks[other][1]) > 2 * r:
                self.pucks[self.held], self.held, label = (y, x), None, 1
        return self._obs(), 10.0 * done, done, self.t >= 20, {"action_label": label}


STAND_IN = "opi_test/StandInPucks-v0"
if STAND_IN not in registry:
    register(id=STAND_IN, entry_point=StandInPucks)


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """One torch thread: the suite shares the CPU with other processes."""
    before = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(before)


FINE = conv_layers_with_output_stride(4)


# ------------------------------------------------------------------------- network


@pytest.mark.parametrize(("size", "layers", "map_size"), [(112, PAPER_CONV_LAYERS, 14), (56, PAPER_CONV_LAYERS, 7), (56, FINE, 14), (100, PAPER_CONV_LAYERS, 13)])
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
    env = StandInPucks()
    q = FCNQValues(env.observation_space, env.action_space, conv_layers=FINE)
    image = th.rand(2, 1, 56, 56)
    expected = q.fcn(image, th.tensor([1, 0]))
    # VecEnv observations give the hand as (batch,), SB3's replay buffer as (batch, 1).
    for hand in (th.tensor([1.0, 0.0]), th.tensor([[1.0], [0.0]])):
        th.testing.assert_close(q({"image": image, "hand": hand}), expected)


def test_greedy_ties_are_broken_at_random():
    env = StandInPucks()
    q = FCNQValues(env.observation_space, env.action_space, conv_layers=FINE)
    obs = {"image": th.zeros(400, 1, 56, 56), "hand": th.zeros(400)}
    values = th.zeros(400, 56 * 56)
    values[:, [10, 500, 3000]] = 1.0
    q.forward = lambda _: values  # fixed Q-values: three tied maxima
    th.manual_seed(0)
    actions = q._predict(obs).numpy()
    assert set(np.unique(actions)) == {10, 500, 3000}
    assert min(np.bincount(actions)[[10, 500, 3000]]) > 80
    values[:, 500] = 1.0 + 1e-4  # a unique maximum is always taken
    assert np.all(q._predict(obs).numpy() == 500)


def test_invalid_networks_and_spaces_raise():
    with pytest.raises(ValueError, match="output_stride"):
        conv_layers_with_output_stride(3)
    with pytest.raises(ValueError, match="2 filters"):
        FCNQNetwork(56, ((32, 8, 4), (4, 1, 1)))
    with pytest.raises(ValueError, match="image_size"):
        FCNQNetwork(0)
    env = StandInPucks()
    with pytest.raises(ValueError, match="action_space"):
        FCNQValues(env.observation_space, spaces.Discrete(10))
    with pytest.raises(ValueError, match="observation_space"):
        FCNQValues(spaces.Box(0, 1, (1, 56, 56)), env.action_space)


# ------------------------------------------------------------------------- reachable actions


def _argmax_pixels(net: FCNQNetwork, maps: th.Tensor) -> np.ndarray:
    with th.no_grad():
        values = net.upsample(maps).flatten(start_dim=1)
    return values.argmax(dim=1).numpy()


@pytest.mark.parametrize(("size", "layers"), [(56, PAPER_CONV_LAYERS), (56, FINE), (112, PAPER_CONV_LAYERS)])
def test_greedy_actions_lie_in_the_reachable_mask(size, layers):
    net = FCNQNetwork(size, layers)
    mask = reachable_action_mask(net)
    h = net.map_size
    gen = th.Generator().manual_seed(1)
    # Random maps, and sharp peaks at every node with random neighbours.
    random_maps = th.randn(2000, 1, h, h, generator=gen, dtype=th.float64)
    peaks = th.eye(h * h, dtype=th.float64).reshape(h * h, 1, h, h).repeat(4, 1, 1, 1) * 5.0
    peaks = peaks + th.rand(peaks.shape, generator=gen, dtype=th.float64)
    hits = np.concatenate([_argmax_pixels(net, random_maps), _argmax_pixels(net, peaks)])
    assert mask.reshape(-1)[hits].all()
    # Every peak's maximum is reachable, so every node has reachable pixels nearby.
    assert mask.any() and not mask.all()


def _disc_layouts(size: int, radii: tuple[int, int], count: int, pucks: int, seed: int):
    """Random non-touching in-bounds puck layouts (SPEC 1.1 start states)."""
    rng = np.random.default_rng(seed)
    for _ in range(count):
        while True:
            r = rng.integers(radii[0], radii[1] + 1, pucks)
            c = np.stack([rng.integers(r, size - r), rng.integers(r, size - r)], axis=1)
            d = np.hypot(*(c[:, None] - c[None]).transpose(2, 0, 1))
            if np.all(d[np.triu_indices(pucks, 1)] > (r[:, None] + r[None])[np.triu_indices(pucks, 1)]):
                yield c, r
                break


@pytest.mark.parametrize(("size", "radii", "layers", "covers"), [
    (112, (7, 11), PAPER_CONV_LAYERS, True),
    (56, (4, 6), FINE, True),
    # SPEC 8: the paper's network at 56x56 leaves some pucks without a greedy action.
    (56, (4, 6), PAPER_CONV_LAYERS, False),
])
def test_reachable_actions_cover_every_puck(size, radii, layers, covers):
    mask = reachable_action_mask(FCNQNetwork(size, layers))
    hit = np.array([pucks_hit(mask, c, r).all() for c, r in _disc_layouts(size, radii, 300, 3, seed=0)])
    assert hit.all() == covers
    if not covers:
        assert 0.05 < 1 - hit.mean() < 0.95


def test_pucks_hit_uses_the_strict_disc():
    mask = np.zeros((10, 10), bool)
    mask[2, 5] = True
    assert pucks_hit(mask, np.array([[2, 8], [2, 7]]), np.array([3, 3])).tolist() == [False, True]
    with pytest.raises(ValueError, match="same length"):
        pucks_hit(mask, np.zeros((2, 2)), np.ones(3))


# ------------------------------------------------------------------------- SB3 and collection


def test_sb3_dqn_learns_with_the_fcn_policy():
    env = StandInPucks()
    config = DQNConfig(total_timesteps=200, learning_starts=50, output_stride=4, optimizer="adam")
    model = make_dqn(env, config, seed=0, device="cpu")
    assert isinstance(model.policy, FCNDQNPolicy)
    assert isinstance(model.replay_buffer, DictReplayBuffer)
    assert isinstance(model.q_net, FCNQValues) and isinstance(model.q_net_target, FCNQValues)
    before = [p.detach().clone() for p in model.q_net.parameters()]
    model.learn(200)
    assert model._n_updates == 200 - 50
    assert any(not th.equal(a, b) for a, b in zip(before, model.q_net.parameters()))
    action, _ = model.predict(env.reset(seed=0)[0], deterministic=True)
    assert 0 <= int(action) < 56 * 56


@pytest.mark.parametrize(("optimizer", "cls"), [("momentum", th.optim.SGD), ("adam", th.optim.Adam)])
def test_optimizer_choice(optimizer, cls):
    model = make_dqn(StandInPucks(), DQNConfig(optimizer=optimizer, output_stride=4), seed=0, device="cpu")
    assert type(model.policy.optimizer) is cls
    assert model.policy.optimizer.defaults["lr"] == pytest.approx(1e-4)
    if optimizer == "momentum":
        assert model.policy.optimizer.defaults["momentum"] == pytest.approx(0.9)


@pytest.mark.parametrize("bad", [dict(optimizer="rmsprop"), dict(gamma=1.5), dict(buffer_size=0), dict(output_stride=3), dict(learning_starts=-1), dict(n_envs=0)])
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
    # The goal's observation (a stack of two, hand empty) survives SB3's auto-reset.
    goal = np.nonzero(store.terminated)[0]
    assert len(goal) > 0
    for i in goal:
        assert nxt["image"][i].max() == 2.0 and nxt["hand"][i] == 0
        assert store.rewards[i] == 10.0
    assert np.all(store.rewards[~store.terminated] == 0.0)
    # Truncation comes from the env's own flag.
    assert store.truncated.any()


def test_collect_with_dqn_returns_consistent_last_transitions():
    config = DQNConfig(total_timesteps=400, learning_starts=50, output_stride=4, exploration_steps=400)
    store, model, metrics = collect_with_dqn(STAND_IN, {"radius": 8}, config, seed=3, last_n=300, device="cpu")
    assert len(store) == 300 and isinstance(model, DQN)
    assert store.observations["image"].shape == (300, 1, 56, 56)
    assert store.env_id == STAND_IN and store.env_kwargs["radius"] == 8
    _check_store(store, n_envs=1)
    assert store.labels is not None and set(np.unique(store.labels)) <= {0, 1, 2, 3}
    # Labels follow the transitions: a successful pick fills the hand.
    picked = store.labels == 0
    assert np.all(store.next_observations["hand"][picked] == 1)
    # Metrics: one entry per episode, per update and per step.
    ends = metrics["episode_end_step"]
    assert np.all(np.diff(ends) > 0) and ends[-1] <= 400
    assert metrics["episode_success"].sum() >= store.terminated.sum()
    assert np.array_equal(metrics["episode_reward"] == 10.0, metrics["episode_success"])
    assert len(metrics["loss"]) == 400 - 50 and np.all(metrics["loss_step"] > 50)
    steps = np.arange(400)
    np.testing.assert_allclose(metrics["epsilon"][1:], 1.0 - 0.9 * steps[1:] / 400, atol=1e-9)


def test_collect_with_dqn_vectorised_envs():
    config = DQNConfig(total_timesteps=200, learning_starts=40, output_stride=4, n_envs=2)
    store, _, metrics = collect_with_dqn(STAND_IN, {"radius": 8}, config, seed=0, last_n=150, device="cpu")
    assert len(store) == 150
    _check_store(store, n_envs=2)
    assert metrics["num_timesteps"] == 200


def test_collect_with_dqn_is_seeded():
    config = DQNConfig(total_timesteps=120, learning_starts=30, output_stride=4)
    runs = [collect_with_dqn(STAND_IN, None, config, seed=s, last_n=100, device="cpu") for s in (7, 7, 8)]
    (a, _, ma), (b, _, mb), (c, _, _) = runs
    for name in ("actions", "rewards", "terminated", "is_start", "labels"):
        assert np.array_equal(getattr(a, name), getattr(b, name))
    assert np.array_equal(a.observations["image"], b.observations["image"])
    assert np.array_equal(ma["loss"], mb["loss"])
    assert not np.array_equal(a.actions, c.actions)


def test_collect_with_dqn_rejects_bad_last_n():
    with pytest.raises(ValueError, match="last_n"):
        collect_with_dqn(STAND_IN, None, DQNConfig(total_timesteps=10), seed=0, last_n=0)
