"""The paper's shallow fully convolutional Q-network (Section 5.1) as a stable-baselines3 policy.

Five convolutions with TensorFlow-style "same" padding produce two coarse Q-maps, one per hand
state (empty / full). The map that matches the hand is bilinearly upsampled to the image size,
which gives one Q-value per pixel action: action ``a`` is pixel ``divmod(a, S)``. There is no
dense head: SB3's default Q-network would put a ``(S*S) x (S*S)`` layer on top.

Bilinear upsampling limits the pixels that can ever be a greedy action to those next to the
coarse grid nodes (SPEC 8); :func:`reachable_action_mask` computes that set exactly and
:func:`pucks_hit` checks it against puck layouts.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from scipy.optimize import linprog
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import preprocess_obs
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.dqn.policies import DQNPolicy
from torch import nn

from opi_runner.dqn.config import check_precision
from opi_runner.dqn.layers import PAPER_CONV_LAYERS, ConvLayers, conv_layers_with_output_stride, validate_conv_layers
from opi_runner.memory_format import memory_format_for_channels

__all__ = [
    "PAPER_CONV_LAYERS",
    "ConvLayers",
    "FCNDQNPolicy",
    "FCNQNetwork",
    "FCNQValues",
    "bilinear_matrix",
    "conv_layers_with_output_stride",
    "pucks_hit",
    "reachable_action_mask",
    "validate_conv_layers",
]


def _same_padding(size: int, kernel: int, stride: int) -> tuple[int, int]:
    """TensorFlow "same" padding (before, after) of one axis: output ``ceil(size / stride)``,
    the extra pixel of an odd total after."""
    out = -(-size // stride)
    total = max((out - 1) * stride + kernel - size, 0)
    return total // 2, total - total // 2


class _SameConv2d(nn.Module):
    """Convolution with TensorFlow "same" padding (output = ceil(input / stride)).

    PyTorch's ``padding="same"`` refuses strides above 1, and the paper's network pads the
    TensorFlow way (the extra pixel of an odd padding goes to the bottom/right). The
    symmetric part of the padding is the convolution's own (no padded copy of the input); only
    an odd total pads the extra row and column first. A 1x1 stride-1 convolution is a matrix
    product over channels (``F.linear``), several times faster than oneDNN's backward for it
    and free of oneDNN's small-channel limits (:func:`opi_runner.memory_format.channels_last_safe`).
    """

    def __init__(self, in_channels: int, out_channels: int, kernel: int, stride: int) -> None:
        super().__init__()
        self.kernel = kernel
        self.stride = stride
        self.conv = nn.Conv2d(in_channels, out_channels, kernel, stride=stride)

    @property
    def pointwise(self) -> bool:
        """A 1x1 stride-1 convolution, computed as ``F.linear`` over the channels."""
        return self.kernel == 1 and self.stride == 1

    def forward(self, x: th.Tensor) -> th.Tensor:
        weight, bias = self.conv.weight, self.conv.bias
        if self.pointwise:
            # (B, C, H, W) -> (B, H, W, C): a view of a channels_last tensor; the result
            # permuted back is channels_last again.
            return F.linear(x.permute(0, 2, 3, 1), weight.flatten(1), bias).permute(0, 3, 1, 2)
        top, bottom = _same_padding(x.shape[-2], self.kernel, self.stride)
        left, right = _same_padding(x.shape[-1], self.kernel, self.stride)
        if bottom > top or right > left:
            x = F.pad(x, (0, right - left, 0, bottom - top))
        return F.conv2d(x, weight, bias, stride=self.stride, padding=(top, left))


def bilinear_matrix(in_size: int, out_size: int, dtype: th.dtype = th.float32) -> th.Tensor:
    """``(out_size, in_size)`` weights of 1-D bilinear upsampling (``align_corners=False``).

    Read off ``F.interpolate`` itself, so that ``W_y @ m @ W_x.T`` is its 2-D bilinear
    upsampling of a map ``m`` (which is separable) up to float rounding.
    """
    basis = th.eye(in_size, dtype=th.float64).reshape(in_size, 1, in_size, 1)
    columns = F.interpolate(basis, size=(out_size, 1), mode="bilinear", align_corners=False)
    return columns.reshape(in_size, out_size).T.to(dtype).contiguous()


class FCNQNetwork(nn.Module):
    """Fully convolutional Q-network: depth image + hand state -> one Q-value per pixel.

    Speed (one CPU thread, ``bench/bench_dqn.py``): convolutions run in channels_last where
    oneDNN is safe in it (:func:`opi_runner.memory_format.channels_last_safe`), 1x1 layers as matrix products, and the
    bilinear upsampling is two small matrix products (:func:`bilinear_matrix`) instead of
    ``F.interpolate``, whose forward and backward took a tenth of an update. The maths is
    the paper's network; results agree with the plain layers to float rounding.

    :param image_size: side ``S`` of the square input image; the output has ``S*S`` values.
    :param conv_layers: (filters, kernel size, stride) per layer; ReLU follows every layer but
        the last, which must have 2 filters (Q-map for hand empty, hand full).
    :param in_channels: channels of the input image (1 for the pucks world depth image).
    :param memory_format: ``None`` picks channels_last where it is safe; ``th.contiguous_format``
        forces the plain layout (tests compare the two).
    :param precision: ``"float32"``, or ``"bfloat16"``: every layer but the last runs under
        ``torch.autocast`` (bfloat16 convolutions and ReLUs, float32 weights and gradients);
        the last layer and the upsampling stay float32, so Q-values (and their argmax ties)
        keep float32's resolution. See :class:`~opi_runner.dqn.config.DQNConfig`.
    """

    def __init__(
        self,
        image_size: int,
        conv_layers: Sequence[Sequence[int]] = PAPER_CONV_LAYERS,
        in_channels: int = 1,
        memory_format: th.memory_format | None = None,
        precision: str = "float32",
    ) -> None:
        super().__init__()
        self.precision = check_precision(precision)
        if int(image_size) < 1:
            raise ValueError(f"image_size must be >= 1, got {image_size!r}")
        if int(in_channels) < 1:
            raise ValueError(f"in_channels must be >= 1, got {in_channels!r}")
        self.image_size = int(image_size)
        self.in_channels = int(in_channels)
        self.conv_layers = validate_conv_layers(conv_layers)
        layers: list[nn.Module] = []
        channels = self.in_channels
        onednn_channels: list[int] = []
        for index, (filters, kernel, stride) in enumerate(self.conv_layers):
            conv = _SameConv2d(channels, filters, kernel, stride)
            if not conv.pointwise:
                onednn_channels += [channels, filters]
            layers.append(conv)
            if index < len(self.conv_layers) - 1:
                layers.append(nn.ReLU())
            channels = filters
        self.body = nn.Sequential(*layers)
        if memory_format is None:
            memory_format = memory_format_for_channels(onednn_channels)
        self.memory_format = memory_format
        # oneDNN picks a convolution's layout from its input and weights: both must be set.
        self.to(memory_format=memory_format)
        # Not in the state dict: saved models and SB3's target copies stay as they were.
        upsample_y = bilinear_matrix(self.map_size, self.image_size)
        self.register_buffer("_upsample_y", upsample_y, persistent=False)
        self.register_buffer("_upsample_x", upsample_y.T.contiguous(), persistent=False)

    @property
    def map_size(self) -> int:
        """Side of the coarse Q-maps (``ceil`` of the image size over each stride in turn)."""
        size = self.image_size
        for _, _, stride in self.conv_layers:
            size = -(-size // stride)
        return size

    def coarse_maps(self, image: th.Tensor) -> th.Tensor:
        """The two coarse Q-maps, shape ``(batch, 2, map_size, map_size)``, float32."""
        x = image.contiguous(memory_format=self.memory_format)
        if self.precision == "float32":
            return self.body(x)
        *hidden, last = self.body
        with th.autocast(device_type=x.device.type, dtype=th.bfloat16):
            for layer in hidden:
                x = layer(x)
        return last(x.float())

    def upsample(self, maps: th.Tensor) -> th.Tensor:
        """Bilinear upsampling (``align_corners=False``) of ``(batch, k, h, w)`` maps to
        ``(batch, k, S, S)``, as ``W_y @ maps @ W_x.T``."""
        w_y, w_x = self._upsample_y, self._upsample_x
        if maps.dtype != w_y.dtype:  # e.g. float64 maps of reachable_action_mask
            w_y = bilinear_matrix(self.map_size, self.image_size, maps.dtype).to(maps.device)
            w_x = w_y.T
        return w_y @ maps @ w_x

    def forward(self, image: th.Tensor, hand: th.Tensor) -> th.Tensor:
        """Q-values of every pixel action.

        :param image: ``(batch, in_channels, S, S)`` float depth images.
        :param hand: ``(batch,)`` hand states (0 empty, 1 full), any numeric dtype.
        :return: ``(batch, S*S)``; index ``y * S + x`` is pixel ``(y, x)``.
        """
        maps = self.coarse_maps(image)
        index = hand.reshape(-1).long()
        # Upsample only the selected map: half the work of upsampling both.
        selected = maps[th.arange(maps.shape[0], device=maps.device), index].unsqueeze(1)
        return self.upsample(selected).flatten(start_dim=1)


def _hand_index(hand: th.Tensor, batch: int) -> th.Tensor:
    """Hand state as ``(batch,)`` indices from an index tensor or SB3's one-hot encoding."""
    if hand.dim() >= 2 and hand.shape[-1] == 2:
        return hand.reshape(batch, 2).argmax(dim=1)
    return hand.reshape(batch).long()


def _check_spaces(observation_space: spaces.Space, action_space: spaces.Space) -> tuple[int, int]:
    """Validate the pucks world spaces; return (image size, image channels)."""
    if not (
        isinstance(observation_space, spaces.Dict)
        and isinstance(observation_space.spaces.get("image"), spaces.Box)
        and isinstance(observation_space.spaces.get("hand"), spaces.Discrete)
    ):
        raise ValueError(
            "observation_space must be Dict({'image': Box((C, S, S)), 'hand': Discrete(2)}), "
            f"got {observation_space!r}"
        )
    image, hand = observation_space["image"], observation_space["hand"]
    if len(image.shape) != 3 or image.shape[1] != image.shape[2]:
        raise ValueError(f"observation_space['image'] must have shape (C, S, S), got {image.shape}")
    if int(hand.n) != 2:
        raise ValueError(f"observation_space['hand'] must be Discrete(2), got Discrete({hand.n})")
    size = int(image.shape[1])
    if not isinstance(action_space, spaces.Discrete) or int(action_space.n) != size * size:
        raise ValueError(f"action_space must be Discrete({size * size}) (one action per pixel), got {action_space!r}")
    return size, int(image.shape[0])


class FCNQValues(BasePolicy):
    """SB3 side of :class:`FCNQNetwork`: takes SB3 observation tensors, gives Q-values.

    Used as both ``q_net`` and ``q_net_target`` of :class:`FCNDQNPolicy`. Greedy actions
    break ties between equal Q-values uniformly at random (SPEC 2), with torch's global
    generator, so SB3's ``seed`` makes them reproducible.

    :param observation_space: ``Dict({"image": Box((C, S, S)), "hand": Discrete(2)})``.
    :param action_space: ``Discrete(S*S)``.
    :param conv_layers: see :class:`FCNQNetwork`.
    :param normalize_images: kept for SB3's interface; a float depth image is never divided
        by 255 (SB3 only normalises uint8 image spaces).
    :param precision: see :class:`FCNQNetwork`.
    """

    action_space: spaces.Discrete

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Discrete,
        conv_layers: Sequence[Sequence[int]] = PAPER_CONV_LAYERS,
        normalize_images: bool = False,
        precision: str = "float32",
    ) -> None:
        size, channels = _check_spaces(observation_space, action_space)
        super().__init__(observation_space, action_space, normalize_images=normalize_images)
        self.fcn = FCNQNetwork(size, conv_layers, in_channels=channels, precision=precision)

    def forward(self, obs: PyTorchObs) -> th.Tensor:
        """Q-values ``(batch, S*S)`` of a batch of SB3 observations."""
        assert isinstance(obs, dict)
        image_space = self.observation_space["image"]  # type: ignore[index]
        image = preprocess_obs(obs["image"], image_space, normalize_images=self.normalize_images)
        # The hand index as it is (SB3's one-hot encoding of it is undone at once anyway).
        return self.fcn(image, _hand_index(obs["hand"], image.shape[0]))

    def _predict(self, observation: PyTorchObs, deterministic: bool = True) -> th.Tensor:
        q_values = self(observation)
        is_best = q_values >= q_values.max(dim=1, keepdim=True).values
        # Random scores on the tied maxima only: a uniform choice among equal Q-values.
        scores = th.rand(q_values.shape, device=q_values.device).masked_fill(~is_best, -1.0)
        return scores.argmax(dim=1).reshape(-1)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(conv_layers=self.fcn.conv_layers, precision=self.fcn.precision)
        return data


#: Optimizers that :class:`FCNDQNPolicy` runs with ``fused=True`` unless told otherwise.
_FOREACH_OPTIMIZERS: tuple[type[th.optim.Optimizer], ...] = (th.optim.Adam, th.optim.SGD)


class FCNDQNPolicy(DQNPolicy):
    """DQN policy whose online and target networks are :class:`FCNQValues`.

    Use it as ``DQN(FCNDQNPolicy, env, policy_kwargs=dict(conv_layers=...))``; SB3 picks its
    ``DictReplayBuffer`` for the Dict observation.

    :param observation_space: ``Dict({"image": Box((C, S, S)), "hand": Discrete(2)})``.
    :param action_space: ``Discrete(S*S)``.
    :param lr_schedule: learning rate schedule (SB3 passes it).
    :param conv_layers: (filters, kernel, stride) per layer, default the paper's
        (:data:`PAPER_CONV_LAYERS`); see :func:`conv_layers_with_output_stride`.
    :param normalize_images: see :class:`FCNQValues`.
    :param optimizer_class: the optimizer (the paper: ``torch.optim.SGD`` with momentum 0.9).
    :param optimizer_kwargs: its keyword arguments besides the learning rate.
    :param precision: the networks' number format, see :class:`FCNQNetwork`.
    """

    q_net: FCNQValues
    q_net_target: FCNQValues

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Discrete,
        lr_schedule: Schedule,
        conv_layers: Sequence[Sequence[int]] = PAPER_CONV_LAYERS,
        normalize_images: bool = False,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        precision: str = "float32",
    ) -> None:
        _check_spaces(observation_space, action_space)
        # Set before DQNPolicy.__init__, which builds the networks through make_q_net().
        self.conv_layers = validate_conv_layers(conv_layers)
        self.precision = precision
        if optimizer_class in _FOREACH_OPTIMIZERS:
            # One fused kernel for all parameters instead of a few ops per parameter: the same update.
            optimizer_kwargs = {"fused": True, **(optimizer_kwargs or {})}
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=[],
            normalize_images=normalize_images,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
        )

    def make_q_net(self) -> FCNQValues:
        """A fresh :class:`FCNQValues` on the policy's device."""
        return FCNQValues(
            self.observation_space,
            self.action_space,
            conv_layers=self.conv_layers,
            normalize_images=self.normalize_images,
            precision=self.precision,
        ).to(self.device)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return dict(
            observation_space=self.observation_space,
            action_space=self.action_space,
            lr_schedule=self._dummy_schedule,
            conv_layers=self.conv_layers,
            normalize_images=self.normalize_images,
            optimizer_class=self.optimizer_class,
            optimizer_kwargs=self.optimizer_kwargs,
            precision=self.precision,
        )


def _upsampling_matrix(network: FCNQNetwork) -> np.ndarray:
    """Linear map coarse map -> upsampled map, ``(S*S, h*w)``, read off the network itself."""
    h = network.map_size
    basis = th.eye(h * h, dtype=th.float64).reshape(h * h, 1, h, h)
    with th.no_grad():
        columns = network.upsample(basis).reshape(h * h, -1)
    return columns.T.numpy()


def _vertex_rows(rows: np.ndarray) -> np.ndarray:
    """Rows that are a vertex of the convex hull of all rows; duplicates share the verdict."""
    rounded = np.round(rows, 9)
    unique, inverse = np.unique(rounded, axis=0, return_inverse=True)
    is_vertex = np.ones(len(unique), dtype=bool)
    for k in range(len(unique)):
        others = np.delete(unique, k, axis=0)
        if len(others) == 0:
            continue
        # Feasible lambda >= 0, sum 1, lambda @ others == row  <=>  not a vertex.
        a_eq = np.vstack([others.T, np.ones((1, len(others)))])
        b_eq = np.concatenate([unique[k], [1.0]])
        result = linprog(np.zeros(len(others)), A_eq=a_eq, b_eq=b_eq, bounds=(0, None), method="highs")
        is_vertex[k] = result.status == 2  # 2: infeasible
    return is_vertex[inverse.reshape(-1)]


def reachable_action_mask(network: FCNQNetwork) -> np.ndarray:
    """Pixels that can be a greedy action for some coarse Q-map.

    The upsampled Q-values are ``u = W m`` for the coarse map ``m``. A pixel is the strict
    argmax for some ``m`` exactly when its row of ``W`` is a vertex of the convex hull of all
    rows; pixels whose rows are identical (the clamped border) always tie, and the random tie
    break makes each of them reachable. Bilinear upsampling is separable, ``W = W_y (x) W_x``,
    and a Kronecker row is a vertex exactly when both factors are (interpolation weights are
    non-negative and sum to one), so two small 1-D tests decide every pixel.

    This is an upper bound for the trained network: it assumes the last layer can produce any
    coarse map.

    :param network: the Q-network whose upsampling to check.
    :return: ``(S, S)`` bool, True where pixel ``(y, x)`` can be a greedy action.
    """
    size, h = network.image_size, network.map_size
    w4 = _upsampling_matrix(network).reshape(size, size, h, h)
    # Rows of the 1-D factors: sum out the other axis (its weights sum to 1).
    w_y = w4[:, 0].sum(axis=2)
    w_x = w4[0, :].sum(axis=1)
    if not np.allclose(w4, np.einsum("yi,xj->yxij", w_y, w_x), atol=1e-9):
        raise ValueError("the network's upsampling is not separable; reachable_action_mask needs a separable one")
    return np.outer(_vertex_rows(w_y), _vertex_rows(w_x))


def pucks_hit(mask: np.ndarray, centers: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Which pucks contain at least one pixel of ``mask``.

    A pixel ``(y, x)`` is inside a puck when ``(y - cy)^2 + (x - cx)^2 < r^2`` (SPEC 1.1).

    :param mask: ``(S, S)`` bool, e.g. from :func:`reachable_action_mask`.
    :param centers: ``(n, 2)`` puck centres as (y, x) in pixel coordinates.
    :param radii: ``(n,)`` puck radii in pixels.
    :return: ``(n,)`` bool, True where some masked pixel lies inside the puck.
    """
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 2)
    radii = np.asarray(radii, dtype=np.float64).reshape(-1)
    if len(centers) != len(radii):
        raise ValueError(f"centers and radii must have the same length, got {len(centers)} and {len(radii)}")
    ys, xs = np.nonzero(np.asarray(mask, dtype=bool))
    d2 = (ys[None, :] - centers[:, :1]) ** 2 + (xs[None, :] - centers[:, 1:]) ** 2
    return (d2 < radii[:, None] ** 2).any(axis=1)
