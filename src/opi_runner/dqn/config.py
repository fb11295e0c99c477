"""Settings of the paper's DQN (SPEC 2): a plain dataclass, no torch.

Kept apart from :mod:`opi_runner.dqn.collect` and :mod:`opi_runner.dqn.policy` so that
validating a config (:mod:`opi_runner.pipeline.schema`) never imports torch.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional

from opi_runner.dqn.layers import ConvLayers, conv_layers_with_output_stride, validate_conv_layers

_OPTIMIZERS = ("momentum", "adam")
#: Number formats the Q-network may compute its convolutions in (see ``DQNConfig.precision``).
PRECISIONS = ("float32", "bfloat16")


def check_precision(precision: str) -> str:
    """``precision`` if it is one of :data:`PRECISIONS`.

    :raises ValueError: any other value, naming the allowed ones.
    """
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    return precision


@dataclass(frozen=True)
class DQNConfig:
    """Hyperparameters of the paper's DQN (SPEC 2), for collection and transfer alike.

    Also the schema of the ``collect.dqn`` config group (:mod:`opi_runner.pipeline.schema`):
    a setting added here and to ``conf/collect/dqn.yaml`` is configurable and range-checked.
    Defaults are the paper's except ``optimizer`` (SPEC 8: Adam).

    :param total_steps: env steps to train for (2-puck stacking: 40 000; 3 pucks,
        component and stairs: 800 000).
    :param buffer_size: replay buffer capacity.
    :param learning_starts: env steps of uniform random actions before the first update.
    :param batch_size: minibatch size of each update.
    :param gamma: discount factor.
    :param target_update_interval: env steps between target network copies.
    :param learning_rate: optimizer learning rate.
    :param optimizer: ``"momentum"`` (the paper: SGD with ``momentum``) or ``"adam"``
        (SPEC 8: reaches 80% success on 2-puck stacking after ~1 200 steps at 112x112).
    :param momentum: momentum of the ``"momentum"`` optimizer.
    :param train_freq: env steps (vectorised steps when ``n_envs > 1``) between updates.
    :param gradient_steps: gradient steps per update.
    :param exploration_initial_eps: epsilon at the start.
    :param exploration_final_eps: epsilon after ``exploration_steps``.
    :param exploration_steps: env steps over which epsilon is annealed linearly (independent
        of ``total_steps``: the rate per step stays the same when the budget changes).
    :param max_grad_norm: gradient norm clipping (SB3's default; the paper does not say).
    :param second_stride: stride of the second convolution: 2 is the paper's network (Q-maps
        at 1/8 of the image), 1 the finer one (1/4) that a 56x56 image needs so that every
        puck has a greedy action (SPEC 8); see
        :func:`~opi_runner.dqn.policy.conv_layers_with_output_stride`.
    :param conv_layers: the Q-network's (filters, kernel, stride) layers, replacing the paper's
        (and ``second_stride``); None keeps them. The last layer must have 2 filters.
    :param explore_succeed_prob: collection only: the probability that an exploratory action
        (warm-up or epsilon) is a random state-changing action of the env instead of a uniform
        pixel (:class:`GuidedExplorationDQN`). 0 is the paper's uniform exploration; a small
        budget on 3-puck tasks, where uniform pixels rarely build a stack, needs more.
    :param eval_episodes: collection only: greedy episodes (no exploration, fresh env seeded
        apart from training) played after training to measure how well the DQN learned its
        task (``greedy_success_rate``; a ``share_weights`` transfer starts from this DQN);
        0 skips the evaluation.
    :param precision: the number format of the Q-network's convolutions: ``"float32"`` (the
        paper's), or ``"bfloat16"``: mixed precision, the hidden layers under ``torch.autocast``
        with float32 weights, optimizer and Q-values (the last 1x1 layer and the upsampling stay
        float32). On CPUs with AVX-512 BF16 or AMX (and on GPUs) that makes an update faster
        (``bench/bench_dqn.py --precision bfloat16``); elsewhere torch emulates it, slowly.
        Not the same arithmetic as float32, nor the same learning: on 3-puck stacking its greedy
        policies succeed less often (README, "The DQN in mixed precision").
    :param n_envs: parallel envs (SB3 ``DummyVecEnv``). SB3 counts ``train_freq`` in
        vectorised steps, so with ``n_envs > 1`` there are ``gradient_steps / n_envs`` updates
        per transition, and one epsilon draw decides for all envs of a step; the target
        interval, ``learning_starts`` and the epsilon schedule stay in transitions.
    """

    total_steps: int = 40_000
    buffer_size: int = 10_000
    learning_starts: int = 60
    batch_size: int = 32
    gamma: float = 0.9
    target_update_interval: int = 100
    learning_rate: float = 1e-4
    optimizer: str = "adam"
    momentum: float = 0.9
    train_freq: int = 1
    gradient_steps: int = 1
    exploration_initial_eps: float = 1.0
    exploration_final_eps: float = 0.1
    exploration_steps: int = 40_000
    max_grad_norm: float = 10.0
    second_stride: int = 2
    # A list of [filters, kernel, stride] (YAML's form); a tuple of triples once validated.
    conv_layers: Optional[List[List[int]]] = None
    explore_succeed_prob: float = 0.0
    eval_episodes: int = 0
    precision: str = "float32"
    n_envs: int = 1

    def __post_init__(self) -> None:
        positive = {
            "total_steps": self.total_steps,
            "buffer_size": self.buffer_size,
            "batch_size": self.batch_size,
            "target_update_interval": self.target_update_interval,
            "train_freq": self.train_freq,
            "gradient_steps": self.gradient_steps,
            "exploration_steps": self.exploration_steps,
            "n_envs": self.n_envs,
        }
        for name, value in positive.items():
            if int(value) != value or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        for name in ("learning_starts", "eval_episodes"):
            value = getattr(self, name)
            if int(value) != value or value < 0:
                raise ValueError(f"{name} must be an integer >= 0, got {value!r}")
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {self.gamma!r}")
        if not self.learning_rate > 0.0:
            raise ValueError(f"learning_rate must be > 0, got {self.learning_rate!r}")
        if self.optimizer not in _OPTIMIZERS:
            raise ValueError(f"optimizer must be one of {_OPTIMIZERS}, got {self.optimizer!r}")
        check_precision(self.precision)
        if not 0.0 <= self.momentum < 1.0:
            raise ValueError(f"momentum must be in [0, 1), got {self.momentum!r}")
        for name in ("exploration_initial_eps", "exploration_final_eps", "explore_succeed_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)!r}")
        if not self.max_grad_norm > 0.0:
            raise ValueError(f"max_grad_norm must be > 0, got {self.max_grad_norm!r}")
        if self.second_stride not in (1, 2):
            raise ValueError(f"second_stride must be 1 or 2, got {self.second_stride!r}")
        if self.conv_layers is not None:
            layers = validate_conv_layers(self.conv_layers)
            object.__setattr__(self, "conv_layers", layers)

    def network_layers(self) -> ConvLayers:
        """The Q-network's (filters, kernel, stride) layers: ``conv_layers``, or the paper's
        with ``second_stride``."""
        return self.conv_layers or conv_layers_with_output_stride(4 * self.second_stride)
