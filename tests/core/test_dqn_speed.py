"""The faster Q-network (issue 12) computes the paper's network: same values, gradients and learning.

The reference is the network as it was before: TensorFlow "same" padding by ``F.pad``, plain
(contiguous) convolutions, ReLU, bilinear ``F.interpolate`` of the selected map, and optimizers
unfused. It runs on the same parameters.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
import torch.nn.functional as F

from opi_runner.dqn import PAPER_CONV_LAYERS, DQNConfig, FCNQNetwork, collect_with_dqn, conv_layers_with_output_stride
from opi_runner.dqn import policy as policy_module
from opi_runner.dqn.policy import _same_padding, bilinear_matrix

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SLIM = ((16, 8, 4), (32, 3, 1), (32, 3, 1), (32, 1, 1), (2, 1, 1))  # conf/scale/small.yaml
# Even kernels at stride 1 pad one pixel more at the bottom/right (the asymmetric case).
ODD_PADDING = ((16, 4, 1), (16, 2, 2), (16, 3, 1), (2, 1, 1))


def reference_forward(net: FCNQNetwork, image: th.Tensor, hand: th.Tensor) -> th.Tensor:
    """The network's Q-values computed the way the code did before issue 12."""
    x = image.contiguous()
    for module in net.body:
        if isinstance(module, th.nn.ReLU):
            x = F.relu(x)
            continue
        top, bottom = _same_padding(x.shape[-2], module.kernel, module.stride)
        left, right = _same_padding(x.shape[-1], module.kernel, module.stride)
        conv = module.conv
        x = F.conv2d(F.pad(x, (left, right, top, bottom)), conv.weight.contiguous(), conv.bias, stride=module.stride)
    selected = x[th.arange(x.shape[0]), hand.reshape(-1).long()].unsqueeze(1)
    size = net.image_size
    return F.interpolate(selected, size=(size, size), mode="bilinear", align_corners=False).flatten(start_dim=1)


@pytest.mark.parametrize(
    ("size", "kernel", "stride", "padding"),
    [(56, 8, 4, (2, 2)), (28, 8, 2, (3, 3)), (30, 4, 1, (1, 2)), (14, 3, 1, (1, 1)), (13, 1, 1, (0, 0))],
)
def test_same_padding_is_tensorflows(size, kernel, stride, padding):
    # (30, 4, 1) is ODD_PADDING's first layer: the extra pixel goes after (bottom/right).
    assert _same_padding(size, kernel, stride) == padding


@pytest.mark.parametrize(("image", "maps"), [(56, 14), (112, 14), (56, 7), (100, 13), (32, 8)])
@pytest.mark.parametrize("dtype", [th.float32, th.float64])
def test_matrix_upsampling_is_bilinear_interpolation(image, maps, dtype):
    gen = th.Generator().manual_seed(0)
    coarse = th.randn(3, 2, maps, maps, generator=gen, dtype=dtype)
    w = bilinear_matrix(maps, image, dtype)
    expected = F.interpolate(coarse, size=(image, image), mode="bilinear", align_corners=False)
    th.testing.assert_close(w @ coarse @ w.T, expected)
    assert th.allclose(w.sum(dim=1), th.ones(image, dtype=dtype))  # convex weights


@pytest.mark.parametrize(
    ("size", "layers", "memory_format"),
    [
        (56, SLIM, th.channels_last),
        (56, SLIM, th.contiguous_format),
        (56, conv_layers_with_output_stride(4), th.channels_last),
        (64, PAPER_CONV_LAYERS, th.channels_last),
        (30, ODD_PADDING, th.channels_last),
        (30, ODD_PADDING, th.contiguous_format),
    ],
)
def test_network_values_and_gradients_match_the_reference(size, layers, memory_format):
    th.manual_seed(0)
    net = FCNQNetwork(size, layers, memory_format=memory_format)
    image, hand = th.rand(5, 1, size, size), th.tensor([0, 1, 1, 0, 1])
    actions = th.randint(0, size * size, (5, 1))
    grads = []
    for forward in (net.forward, lambda i, h: reference_forward(net, i, h)):
        net.zero_grad()
        q = forward(image, hand)
        q.gather(1, actions).pow(2).sum().backward()  # gradient of a few pixels, as DQN's loss has
        grads.append((q.detach(), [p.grad.clone() for p in net.parameters()]))
    (q_new, g_new), (q_ref, g_ref) = grads
    th.testing.assert_close(q_new, q_ref, rtol=1e-4, atol=1e-6)
    for a, b in zip(g_new, g_ref):
        th.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)


def test_channels_last_only_where_onednn_is_safe():
    assert FCNQNetwork(56, SLIM).memory_format is th.channels_last
    assert FCNQNetwork(112, PAPER_CONV_LAYERS).memory_format is th.channels_last
    # A 3x3 convolution with 8 filters: oneDNN's channels_last backward segfaults (classifiers/drn.py).
    narrow = FCNQNetwork(56, ((8, 8, 4), (8, 3, 1), (2, 1, 1)))
    assert narrow.memory_format is th.contiguous_format
    assert narrow.body[0].conv.weight.is_contiguous()
    wide = FCNQNetwork(56, SLIM)
    assert wide.body[2].conv.weight.is_contiguous(memory_format=th.channels_last)
    # 1x1 layers are matrix products, never oneDNN: 2 filters there do not matter.
    assert wide.body[-1].pointwise and not wide.body[0].pointwise


def test_saved_weights_keep_their_names():
    """Source DQNs saved before the change still load (share_weights)."""
    names = set(FCNQNetwork(56, SLIM).state_dict())
    assert names == {f"body.{i}.conv.{p}" for i in (0, 2, 4, 6, 8) for p in ("weight", "bias")}


SMALL_ID = "opi/PucksStack2-v0"
SMALL = {"num_cells": 2, "cell_size": 16, "radius_range": (5, 7)}


def test_first_200_losses_match_the_reference_update(monkeypatch):
    """Same seed, same config: the DQN's first 200 losses agree with the update before issue 12."""
    config = DQNConfig(total_steps=260, learning_starts=60, optimizer="adam", conv_layers=SLIM)
    kwargs = dict(seed=4, last_n=260, device="cpu")
    store, model, metrics = collect_with_dqn(SMALL_ID, SMALL, config, **kwargs)
    assert model.policy.optimizer.defaults["fused"] is True
    with monkeypatch.context() as patch:
        patch.setattr(FCNQNetwork, "forward", reference_forward)
        patch.setattr(policy_module, "_FOREACH_OPTIMIZERS", ())
        ref_store, ref_model, ref_metrics = collect_with_dqn(SMALL_ID, SMALL, config, **kwargs)
    assert "fused" not in ref_model.policy.optimizer_kwargs
    assert len(metrics["loss"]) == len(ref_metrics["loss"]) == 200
    np.testing.assert_array_equal(store.actions, ref_store.actions)
    np.testing.assert_allclose(metrics["loss"], ref_metrics["loss"], rtol=1e-5, atol=1e-8)
    assert not np.allclose(metrics["loss"][:20], metrics["loss"][-20:])  # the losses do move


def _bench(name: str):
    """A script of bench/ as a module."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "bench" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_benchmarks_flop_count_is_the_networks():
    """bench/bench_dqn.py reports GFLOP/s from this count: 0.79 GFLOP per slim update, 8.8 at paper scale."""
    bench = _bench("bench_dqn")
    layers, size = bench._layers_and_size("56x56 slim net")
    assert layers == SLIM and size == 56
    assert bench.update_gflop(layers, size) == pytest.approx(0.787, abs=1e-3)
    # By hand for one layer: 14x14 outputs x 16 filters x 8x8 kernel, 32 samples, forward and target
    # forward plus the weight gradient (no input gradient for the first layer).
    assert bench.update_gflop(((16, 8, 4),), 56) == pytest.approx(2 * 32 * 14 * 14 * 16 * 64 * 3 / 1e9)
    assert bench.update_gflop(*bench._layers_and_size("112x112 paper net")) == pytest.approx(8.84, abs=0.01)


def test_the_per_convolution_rates_count_each_layers_flop():
    """``bench_dqn.py --profile``'s table: each k x k layer once, its FLOP over its measured time."""
    bench = _bench("bench_dqn")
    network = FCNQNetwork(16, ((4, 4, 2), (8, 3, 1), (8, 1, 1), (2, 1, 1)))
    rows = bench.convolution_rates(network, batch=2, repeats=2)
    assert [label for label, *_ in rows] == ["1->4 4x4 /2 at 16", "4->8 3x3 /1 at 8"]  # not the 1x1 layers
    # Forward: 2 x outputs x filters x inputs x k^2; backward adds the weight gradient, and the
    # input's too but for the first layer, whose input is the image.
    macs = [2 * 8 * 8 * 4 * 1 * 16, 2 * 8 * 8 * 8 * 4 * 9]
    for (_, forward_ms, forward_rate, both_ms, both_rate), mac, passes in zip(rows, macs, (2, 3)):
        assert forward_rate * forward_ms * 1e6 == pytest.approx(2 * mac)
        assert both_rate * both_ms * 1e6 == pytest.approx(2 * mac * passes)


def test_the_startup_floor_groups_modules_by_the_package_that_brings_them():
    groups = _bench("bench_startup").by_package(
        ["hydra", "antlr4.LL1Analyzer", "mlflow", "sqlalchemy.dialects.sqlite", "sklearn.tree", "PIL.GifImagePlugin"]
    )
    assert groups == {
        "hydra": ["hydra", "antlr4.LL1Analyzer"],
        "mlflow": ["mlflow", "sqlalchemy.dialects.sqlite"],
        "sklearn": ["sklearn.tree"],
        "matplotlib": ["PIL.GifImagePlugin"],
    }
