"""Dilated Residual Network classifier ``g`` for the pucks world (SPEC 3, paper Section 5.1).

A fully convolutional DRN-C-26-shaped network with its filters capped (the paper caps them
at 32; a 16-filter variant is as accurate and faster). For a depth image it predicts ``2K``
logit maps (K blocks x 2 hand states); the hand state selects K of them and bilinear
upsampling gives one K-vector of logits per pixel, i.e. per action. One forward pass thus
scores every action of a state, which is what State Projection needs.

Training follows the paper: Momentum SGD, a learning rate divided by 10 at 1/3 and 2/3 of
the schedule, minority blocks oversampled to the size of the largest, a 20% stratified
held-out split that picks the weights with the best balanced accuracy and calibrates the
softmax with temperature scaling (Guo et al., 2017).
"""

from __future__ import annotations

import copy
import dataclasses
import time
import warnings
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import minimize_scalar
from sklearn.metrics import balanced_accuracy_score
from sklearn.model_selection import train_test_split
from torch import nn

from opi_runner.arguments import check_int
from opi_runner.classifiers.base import StateActionClassifier
from opi_runner.classifiers.drn_config import DRNConfig
from opi_runner.memory_format import memory_format_for_channels
from opi_runner.spaces_util import Observations

__all__ = [
    "DilatedResidualNetwork",
    "DRNBlockClassifier",
    "fit_temperature",
    "memory_format_for",
    "oversample_indices",
    "step_learning_rate",
    "stratified_split",
]

# DRN-C-26 as laid out in SPEC 3: 10 residual blocks, downsampling only twice.
BLOCK_STRIDES: tuple[int, ...] = (1, 2, 2, 1, 1, 1, 1, 1, 1, 1)
BLOCK_DILATIONS: tuple[int, ...] = (1, 1, 1, 1, 1, 1, 2, 2, 4, 4)
HEAD_DILATIONS: tuple[int, ...] = (2, 2, 1, 1)
# Masked (absent) blocks get this logit: finite, so bilinear upsampling never makes NaNs.
_MASKED_LOGIT = -1e4


class _ResidualBlock(nn.Module):
    """Two 3x3 convolutions with batch norm and a skip connection (ResNet basic block)."""

    def __init__(self, in_channels: int, out_channels: int, stride: int, dilation: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(
            in_channels, out_channels, 3, stride=stride, padding=dilation, dilation=dilation, bias=False
        )
        self.bn1 = nn.BatchNorm2d(out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, padding=dilation, dilation=dilation, bias=False)
        self.bn2 = nn.BatchNorm2d(out_channels)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or in_channels != out_channels:
            self.shortcut = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False),
                nn.BatchNorm2d(out_channels),
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return F.relu(out + self.shortcut(x))


class DilatedResidualNetwork(nn.Module):
    """Fully convolutional DRN-C-26 shape producing per-pixel block logits.

    :param num_blocks: number of state-action blocks K.
    :param filters: filter cap. The pre-convolution and the first residual block use
        ``min(16, filters)`` filters, every later layer ``filters`` (paper: 32).
    :param in_channels: channels of the input image (1: depth).
    """

    def __init__(self, num_blocks: int, filters: int = 32, in_channels: int = 1) -> None:
        super().__init__()
        if num_blocks < 1:
            raise ValueError(f"num_blocks must be >= 1, got {num_blocks}")
        if filters < 1:
            raise ValueError(f"filters must be >= 1, got {filters}")
        self.num_blocks = int(num_blocks)
        first = min(16, filters)
        self.pre = nn.Sequential(
            nn.Conv2d(in_channels, first, 7, padding=3, bias=False),
            nn.BatchNorm2d(first),
            nn.ReLU(inplace=True),
        )
        widths = [first] + [filters] * (len(BLOCK_STRIDES) - 1)
        blocks: list[nn.Module] = []
        channels = first
        for width, stride, dilation in zip(widths, BLOCK_STRIDES, BLOCK_DILATIONS):
            blocks.append(_ResidualBlock(channels, width, stride, dilation))
            channels = width
        self.blocks = nn.Sequential(*blocks)
        head: list[nn.Module] = []
        for dilation in HEAD_DILATIONS:
            head += [
                nn.Conv2d(channels, filters, 3, padding=dilation, dilation=dilation, bias=False),
                nn.BatchNorm2d(filters),
                nn.ReLU(inplace=True),
            ]
            channels = filters
        self.head = nn.Sequential(*head)
        # Channels [0, K) are the hand-empty maps, [K, 2K) the hand-full maps.
        self.logits = nn.Conv2d(channels, 2 * self.num_blocks, 1)

    def low_res_logits(self, image: torch.Tensor) -> torch.Tensor:
        """``(n, 2, K, h, w)`` logit maps for both hand states at the network's resolution."""
        out = self.logits(self.head(self.blocks(self.pre(image))))
        n, _, h, w = out.shape
        return out.view(n, 2, self.num_blocks, h, w)

    def forward(self, image: torch.Tensor, hand: torch.Tensor) -> torch.Tensor:
        """``(n, K, H, W)`` logits of every pixel action for the given hand states.

        The hand state picks its K maps before upsampling (upsampling is linear per channel,
        so selecting first gives the same values at half the cost).
        """
        low = self.low_res_logits(image)
        selected = low[torch.arange(low.shape[0], device=low.device), hand.long()]
        return F.interpolate(selected, size=image.shape[-2:], mode="bilinear", align_corners=False)


def stratified_split(labels: np.ndarray, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices of a stratified train / held-out split.

    Blocks with a single example cannot be stratified: that example stays in training.
    The held-out set holds at least one example of every other block.

    :return: ``(train_idx, val_idx)``, sorted int64 arrays; ``val_idx`` is empty when
        ``val_fraction`` is 0 or no block has two examples.
    """
    labels = np.asarray(labels)
    index = np.arange(len(labels))
    if val_fraction <= 0:
        return index, np.zeros(0, dtype=np.int64)
    classes, counts = np.unique(labels, return_counts=True)
    splittable = np.isin(labels, classes[counts >= 2])
    pool = index[splittable]
    if len(pool) == 0:
        return index, np.zeros(0, dtype=np.int64)
    num_classes = int(np.sum(counts >= 2))
    # Each splittable class has >= 2 examples, so len(pool) >= 2 * num_classes and both
    # sides can hold one of each.
    test_size = min(max(int(round(val_fraction * len(pool))), num_classes), len(pool) - num_classes)
    train_part, val_idx = train_test_split(pool, test_size=test_size, stratify=labels[pool], random_state=seed)
    train_idx = np.concatenate([index[~splittable], train_part])
    return np.sort(train_idx).astype(np.int64), np.sort(val_idx).astype(np.int64)


def oversample_indices(labels: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Indices where every class is drawn up to the size of the largest one.

    Every original index appears once; minority classes get extra indices drawn with
    replacement from their own members (Buda et al., 2018, as the paper does).
    """
    labels = np.asarray(labels)
    classes, counts = np.unique(labels, return_counts=True)
    largest = int(counts.max()) if len(counts) else 0
    parts = [np.arange(len(labels))]
    for cls, count in zip(classes, counts):
        if count < largest:
            members = np.flatnonzero(labels == cls)
            parts.append(rng.choice(members, size=largest - int(count), replace=True))
    return np.concatenate(parts).astype(np.int64)


def step_learning_rate(step: int, steps: int, base: float) -> float:
    """Learning rate of training step ``step`` (1-based) of ``steps``: ``base``, divided by 10
    after 1/3 and again after 2/3 of the schedule (paper: 0.1 / 0.01 / 0.001, 500 / 1000 of 1500)."""
    boundaries = (round(steps / 3), round(2 * steps / 3))
    return base * 0.1 ** sum(step > b for b in boundaries)


def _nll(logits: np.ndarray, labels: np.ndarray, temperature: float) -> float:
    scaled = logits / temperature
    shifted = scaled - scaled.max(axis=1, keepdims=True)
    log_norm = np.log(np.exp(shifted).sum(axis=1))
    return float(np.mean(log_norm - shifted[np.arange(len(labels)), labels]))


def fit_temperature(
    logits: np.ndarray, labels: np.ndarray, bounds: tuple[float, float] = (0.05, 20.0)
) -> tuple[float, float, float]:
    """Temperature scaling (Guo et al., 2017): the T minimising held-out NLL of softmax(z / T).

    :param logits: ``(n, K)`` held-out logits.
    :param labels: ``(n,)`` their true classes.
    :param bounds: search range of T.
    :return: ``(T, nll at T = 1, nll at T)``.
    """
    logits = np.asarray(logits, dtype=np.float64)
    labels = np.asarray(labels, dtype=np.int64)
    if len(labels) == 0:
        return 1.0, float("nan"), float("nan")
    before = _nll(logits, labels, 1.0)
    # Searching log T keeps the one-dimensional problem well scaled on both sides of 1.
    result = minimize_scalar(
        lambda log_t: _nll(logits, labels, float(np.exp(log_t))),
        bounds=(np.log(bounds[0]), np.log(bounds[1])),
        method="bounded",
        options={"xatol": 1e-4},
    )
    temperature = float(np.exp(result.x))
    after = _nll(logits, labels, temperature)
    if after > before:  # the bounded search can miss; never calibrate worse than T = 1
        return 1.0, before, before
    return temperature, before, after


class DRNBlockClassifier(StateActionClassifier):
    """State-action block classifier for the pucks world, a DRN over the depth image.

    States are dicts ``{"image": (n, 1, S, S) float32, "hand": (n,) int64}``; action ``a``
    is the pixel ``divmod(a, S)``. A fresh network is built on every ``fit``; on a CPU the
    same seed gives the same model (CUDA convolution kernels need not be deterministic).

    :param settings: training settings (:class:`DRNConfig`, the schema of ``classifier.drn``);
        keyword arguments override single fields of it (``filters=16``).
    :param predict_batch_size: states per forward pass when predicting.
    :param device: ``"auto"`` (CUDA when available, else CPU) or a torch device string.
    :param verbose: print progress of every evaluation.
    """

    def __init__(
        self,
        settings: DRNConfig | None = None,
        *,
        predict_batch_size: int = 64,
        device: str = "auto",
        verbose: bool = False,
        **overrides: Any,
    ) -> None:
        # DRNConfig checks every training setting (one place for the library and the config).
        self.settings = dataclasses.replace(settings or DRNConfig(), **overrides)
        check_int("predict_batch_size", predict_batch_size, 1)
        self.predict_batch_size = predict_batch_size
        self.device = _resolve_device(device)
        self.memory_format = memory_format_for(self.settings.filters)
        self.verbose = verbose

        self.network_: DilatedResidualNetwork | None = None
        self.temperature_: float = 1.0
        self.num_blocks_: int = 0
        self.image_size_: int = 0
        self.present_: np.ndarray = np.zeros(0, dtype=bool)
        self.metrics_: dict[str, float] = {}
        self._logit_offset: torch.Tensor | None = None

    # ------------------------------------------------------------------ interface
    @property
    def num_actions(self) -> int:
        """``S * S`` pixel actions of the images seen by ``fit``."""
        if self.network_ is None:
            raise RuntimeError("DRNBlockClassifier.num_actions is known only after fit")
        return self.image_size_ * self.image_size_

    def fit(
        self,
        states: Observations,
        actions: np.ndarray,
        labels: np.ndarray,
        num_blocks: int,
        *,
        seed: int,
    ) -> dict[str, float]:
        """Train a fresh network; see :class:`StateActionClassifier.fit`.

        :return: ``accuracy`` (on up to ``train_eval_samples`` training examples),
            ``val_balanced_accuracy``, ``val_accuracy``, ``temperature``, ``val_nll``
            (before calibration), ``val_nll_calibrated``, ``best_step``, ``seconds``.
        """
        s = self.settings
        start = time.perf_counter()
        images, hand = self._check_states(states)
        size = images.shape[-1]
        actions = np.asarray(actions, dtype=np.int64).reshape(-1)
        labels = np.asarray(labels, dtype=np.int64).reshape(-1)
        n = len(images)
        if len(actions) != n or len(labels) != n:
            raise ValueError(
                f"states, actions and labels must have one row each, got {n}, {len(actions)}, {len(labels)}"
            )
        if n == 0:
            raise ValueError("fit needs at least one example")
        if num_blocks < 1:
            raise ValueError(f"num_blocks must be >= 1, got {num_blocks}")
        if actions.min() < 0 or actions.max() >= size * size:
            raise ValueError(f"actions must be in [0, {size * size}), got [{actions.min()}, {actions.max()}]")
        if labels.min() < 0 or labels.max() >= num_blocks:
            raise ValueError(f"labels must be in [0, {num_blocks}), got [{labels.min()}, {labels.max()}]")

        rng = np.random.default_rng(seed)
        self.num_blocks_ = int(num_blocks)
        self.image_size_ = int(size)
        self.present_ = np.bincount(labels, minlength=num_blocks) > 0
        # Blocks without a training example never get predicted (their column is 0).
        offset = np.where(self.present_, 0.0, _MASKED_LOGIT).astype(np.float32)
        self._logit_offset = torch.from_numpy(offset).to(self.device).view(1, -1, 1, 1)
        self.temperature_ = 1.0

        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            network = DilatedResidualNetwork(num_blocks, s.filters, images.shape[1])
        network.to(self.device, memory_format=self.memory_format)
        self.network_ = network

        train_idx, val_idx = stratified_split(labels, s.val_fraction, seed)
        order_pool = train_idx[oversample_indices(labels[train_idx], rng)] if s.oversample else train_idx

        optimizer = torch.optim.SGD(
            network.parameters(), lr=s.learning_rate, momentum=s.momentum, weight_decay=s.weight_decay
        )
        best_score, best_step, best_state = -np.inf, 0, None
        order = rng.permutation(order_pool)
        cursor = 0
        for step in range(1, s.steps + 1):
            lr = step_learning_rate(step, s.steps, s.learning_rate)
            for group in optimizer.param_groups:
                group["lr"] = lr
            if cursor + s.batch_size > len(order):
                order, cursor = rng.permutation(order_pool), 0
            batch = order[cursor : cursor + s.batch_size]
            cursor += s.batch_size

            network.train()
            logits = self._logits_at(images[batch], hand[batch], actions[batch])
            loss = F.cross_entropy(logits, torch.from_numpy(labels[batch]).to(self.device))
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()

            if len(val_idx) and (step % s.eval_every == 0 or step == s.steps):
                val_logits = self._eval_logits(images, hand, actions, val_idx)
                score = _balanced_accuracy(labels[val_idx], val_logits.argmax(axis=1))
                if self.verbose:
                    print(f"[drn] step {step}/{s.steps} lr {lr:g} loss {loss.item():.4f} val bacc {score:.4f}")
                if score >= best_score:  # ties: prefer the later, lower-learning-rate weights
                    best_score, best_step = score, step
                    best_state = copy.deepcopy(network.state_dict())
        if best_state is not None:
            network.load_state_dict(best_state)
        else:
            best_step = s.steps
        network.eval()

        metrics: dict[str, float] = {"best_step": float(best_step)}
        if len(val_idx):
            val_logits = self._eval_logits(images, hand, actions, val_idx)
            val_labels = labels[val_idx]
            metrics["val_balanced_accuracy"] = _balanced_accuracy(val_labels, val_logits.argmax(axis=1))
            metrics["val_accuracy"] = float(np.mean(val_logits.argmax(axis=1) == val_labels))
            if s.calibrate:
                temperature, before, after = fit_temperature(val_logits, val_labels)
            else:
                temperature, before = 1.0, _nll(val_logits, val_labels, 1.0)
                after = before
            self.temperature_ = temperature
            metrics.update(temperature=temperature, val_nll=before, val_nll_calibrated=after)
        else:
            metrics["temperature"] = 1.0

        subset = train_idx
        if s.train_eval_samples is not None and len(subset) > s.train_eval_samples:
            subset = np.sort(rng.choice(train_idx, s.train_eval_samples, replace=False))
        train_logits = self._eval_logits(images, hand, actions, subset)
        metrics["accuracy"] = float(np.mean(train_logits.argmax(axis=1) == labels[subset]))
        metrics["seconds"] = time.perf_counter() - start
        self.metrics_ = metrics
        return dict(metrics)

    def predict_proba(self, states: Observations, actions: np.ndarray) -> np.ndarray:
        """``(n, K)`` float32 calibrated probabilities of each ``(states[i], actions[i])``."""
        network = self._require_fitted()
        images, hand = self._check_states(states)
        actions = np.asarray(actions, dtype=np.int64).reshape(-1)
        if len(actions) != len(images):
            raise ValueError(f"states and actions must have one row each, got {len(images)}, {len(actions)}")
        network.eval()
        out = np.empty((len(images), self.num_blocks_), dtype=np.float32)
        with torch.inference_mode():
            for lo in range(0, len(images), self.predict_batch_size):
                hi = lo + self.predict_batch_size
                logits = self._logits_at(images[lo:hi], hand[lo:hi], actions[lo:hi]) / self.temperature_
                out[lo:hi] = torch.softmax(logits, dim=1).cpu().numpy()
        return out

    def predict_all_actions(self, states: Observations) -> tuple[np.ndarray, np.ndarray]:
        """Most probable block of every pixel action and its calibrated probability.

        One forward pass per batch of ``predict_batch_size`` states; argmax and max are taken
        on the device and only ``int16`` blocks and ``float32`` confidences are transferred.

        :return: ``(blocks, confidence)``, ``(n, S * S)`` int64 and float32.
        """
        network = self._require_fitted()
        images, hand = self._check_states(states)
        n, area = len(images), self.image_size_ * self.image_size_
        blocks = np.empty((n, area), dtype=np.int64)
        confidence = np.empty((n, area), dtype=np.float32)
        network.eval()
        inv_t = 1.0 / self.temperature_
        with torch.inference_mode():
            for lo in range(0, n, self.predict_batch_size):
                hi = min(lo + self.predict_batch_size, n)
                maps = self._maps(images[lo:hi], hand[lo:hi])
                top, arg = maps.max(dim=1)
                # max softmax probability = 1 / sum_k exp((z_k - z_max) / T)
                norm = torch.exp((maps - top.unsqueeze(1)).mul_(inv_t)).sum(dim=1)
                confidence[lo:hi] = norm.reciprocal_().reshape(hi - lo, area).cpu().numpy()
                blocks[lo:hi] = arg.to(torch.int16).reshape(hi - lo, area).cpu().numpy()
        return blocks, confidence

    # ------------------------------------------------------------------ helpers
    def _require_fitted(self) -> DilatedResidualNetwork:
        if self.network_ is None:
            raise RuntimeError("DRNBlockClassifier must be fitted before predicting")
        return self.network_

    def _check_states(self, states: Observations) -> tuple[np.ndarray, np.ndarray]:
        if not isinstance(states, dict) or "image" not in states or "hand" not in states:
            raise ValueError('states must be a dict with "image" (n, C, S, S) and "hand" (n,) arrays')
        images = np.ascontiguousarray(states["image"], dtype=np.float32)
        hand = np.asarray(states["hand"], dtype=np.int64).reshape(-1)
        if images.ndim != 4 or images.shape[-1] != images.shape[-2]:
            raise ValueError(f'states["image"] must have shape (n, C, S, S), got {images.shape}')
        if len(hand) != len(images):
            raise ValueError(f'states["hand"] must have one entry per image, got {len(hand)} for {len(images)}')
        if len(hand) and (hand.min() < 0 or hand.max() > 1):
            raise ValueError(f'states["hand"] must be 0 or 1, got values in [{hand.min()}, {hand.max()}]')
        if self.network_ is not None and images.shape[-1] != self.image_size_:
            raise ValueError(f"images must be {self.image_size_}x{self.image_size_} as in fit, got {images.shape[-1]}")
        return images, hand

    def _maps(self, images: np.ndarray, hand: np.ndarray) -> torch.Tensor:
        """``(b, K, S, S)`` logits (uncalibrated, absent blocks masked) of a batch."""
        assert self.network_ is not None and self._logit_offset is not None
        x = torch.from_numpy(images).to(self.device, non_blocking=True)
        x = x.contiguous(memory_format=self.memory_format)
        h = torch.from_numpy(hand).to(self.device, non_blocking=True)
        return self.network_(x, h) + self._logit_offset

    def _logits_at(self, images: np.ndarray, hand: np.ndarray, actions: np.ndarray) -> torch.Tensor:
        """``(b, K)`` logits at each example's action pixel."""
        maps = self._maps(images, hand)
        a = torch.from_numpy(actions).to(self.device)
        flat = maps.flatten(2)  # (b, K, S*S)
        return flat.gather(2, a.view(-1, 1, 1).expand(-1, flat.shape[1], 1)).squeeze(2)

    def _eval_logits(self, images: np.ndarray, hand: np.ndarray, actions: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """``(len(idx), K)`` eval-mode logits of the selected examples, uncalibrated."""
        assert self.network_ is not None
        self.network_.eval()
        out = np.empty((len(idx), self.num_blocks_), dtype=np.float32)
        with torch.inference_mode():
            for lo in range(0, len(idx), self.predict_batch_size):
                part = idx[lo : lo + self.predict_batch_size]
                out[lo : lo + len(part)] = self._logits_at(images[part], hand[part], actions[part]).cpu().numpy()
        return out


def memory_format_for(filters: int, in_channels: int = 1) -> torch.memory_format:
    """The memory format the DRN trains and predicts in (see :mod:`opi_runner.memory_format`):
    channels_last for ``filters >= 16``, where every layer has >= 16 channels."""
    return memory_format_for_channels((in_channels, min(16, filters), filters))


def _balanced_accuracy(y_true: np.ndarray, y_pred: np.ndarray) -> float:
    with warnings.catch_warnings():
        # Predicting a block absent from the held-out labels is a legitimate error, not a bug.
        warnings.simplefilter("ignore")
        return float(balanced_accuracy_score(y_true, y_pred))


def _resolve_device(device: str) -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        resolved = torch.device(device)
    except (RuntimeError, TypeError) as error:
        raise ValueError(
            f'device must be "auto", "cpu" or a torch device string like "cuda:0", got {device!r}'
        ) from error
    if resolved.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} requested but CUDA is not available")
    return resolved
