"""``collect.dqn.precision=bfloat16``: mixed precision for the Q-network (issue 12).

The hidden layers compute in bfloat16 under ``torch.autocast``; weights, gradients, the last
layer and the Q-values stay float32. Not float32's arithmetic, so these tests bound the
difference instead of asking for float rounding (README "Benchmarks" compares the learning).
"""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import DQN

from opi_runner.dqn import DQNConfig, FCNQNetwork, collect_with_dqn, make_dqn

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SLIM = ((16, 8, 4), (32, 3, 1), (32, 3, 1), (32, 1, 1), (2, 1, 1))  # conf/scale/small.yaml
SMALL_ID = "opi/PucksStack2-v0"
SMALL = {"num_cells": 2, "cell_size": 16, "radius_range": (5, 7)}


def _pair(size: int = 56) -> tuple[FCNQNetwork, FCNQNetwork]:
    th.manual_seed(0)
    full = FCNQNetwork(size, SLIM)
    mixed = FCNQNetwork(size, SLIM, precision="bfloat16")
    mixed.load_state_dict(full.state_dict())
    return full, mixed


def test_hidden_layers_run_in_bfloat16_and_q_values_stay_float32():
    full, mixed = _pair()
    seen: dict[int, th.dtype] = {}
    for index, layer in enumerate(mixed.body):
        layer.register_forward_hook(lambda _m, _i, out, index=index: seen.__setitem__(index, out.dtype))
    image, hand = th.rand(4, 1, 56, 56), th.tensor([0, 1, 1, 0])
    q_mixed, q_full = mixed(image, hand), full(image, hand)
    last = len(mixed.body) - 1
    assert {seen[i] for i in range(last)} == {th.bfloat16} and seen[last] == th.float32
    assert q_mixed.dtype == th.float32 and q_mixed.shape == q_full.shape
    assert not th.equal(q_mixed, q_full)  # bfloat16 is really used...
    scale = q_full.abs().max()
    assert (q_mixed - q_full).abs().max() < 0.05 * scale  # ...and close to float32
    # Gradients reach the float32 weights in float32, pointing the same way as float32's.
    actions = th.randint(0, 56 * 56, (4, 1))
    for net, q in ((mixed, q_mixed), (full, q_full)):
        q.gather(1, actions).pow(2).sum().backward()
    for (name, a), b in zip(mixed.named_parameters(), full.parameters()):
        assert a.dtype == th.float32 and a.grad.dtype == th.float32, name
        cosine = th.nn.functional.cosine_similarity(a.grad.flatten(), b.grad.flatten(), dim=0)
        assert cosine > 0.99, (name, float(cosine))


def test_bfloat16_losses_track_float32_and_are_seeded():
    """Same seed: the first 200 losses of a mixed-precision DQN are float32's within a few
    percent (median far below), and a second run repeats them exactly."""
    losses, actions = {}, {}
    for run, precision in enumerate(("float32", "bfloat16", "bfloat16")):
        config = DQNConfig(total_steps=260, learning_starts=60, optimizer="adam", conv_layers=SLIM, precision=precision)
        store, _, metrics = collect_with_dqn(SMALL_ID, SMALL, config, seed=4, last_n=260, device="cpu")
        losses[run], actions[run] = np.asarray(metrics["loss"]), store.actions
    assert len(losses[0]) == len(losses[1]) == 200
    np.testing.assert_array_equal(losses[1], losses[2])
    np.testing.assert_array_equal(actions[1], actions[2])
    relative = np.abs(losses[1] - losses[0]) / np.abs(losses[0])
    assert relative.max() < 0.1 and np.median(relative) < 0.01
    assert not np.array_equal(losses[1], losses[0])


def test_precision_is_saved_with_the_model(tmp_path):
    env = gym.make(SMALL_ID, **SMALL).unwrapped
    model = make_dqn(env, DQNConfig(conv_layers=SLIM, precision="bfloat16"), seed=0, device="cpu")
    assert model.q_net.fcn.precision == model.q_net_target.fcn.precision == "bfloat16"
    model.save(tmp_path / "dqn.zip")
    loaded = DQN.load(tmp_path / "dqn.zip", device="cpu")
    assert loaded.policy.precision == loaded.q_net.fcn.precision == "bfloat16"


def test_emulated_bfloat16_is_warned_about(monkeypatch):
    from opi_runner.dqn import collect

    env = gym.make(SMALL_ID, **SMALL).unwrapped
    monkeypatch.setattr(collect, "native_cpu_bfloat16", lambda: False)
    with pytest.warns(UserWarning, match="torch emulates bfloat16"):
        make_dqn(env, DQNConfig(conv_layers=SLIM, precision="bfloat16"), seed=0, device="cpu")
    monkeypatch.setattr(collect, "native_cpu_bfloat16", lambda: True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        make_dqn(env, DQNConfig(conv_layers=SLIM, precision="bfloat16"), seed=0, device="cpu")
    monkeypatch.setattr(collect, "native_cpu_bfloat16", lambda: False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        make_dqn(env, DQNConfig(conv_layers=SLIM), seed=0, device="cpu")  # float32: nothing to say


def test_unknown_precisions_are_refused():
    with pytest.raises(ValueError, match=r"precision must be one of \('float32', 'bfloat16'\), got 'float16'"):
        DQNConfig(precision="float16")
    with pytest.raises(ValueError, match="precision must be one of"):
        FCNQNetwork(56, SLIM, precision="half")
