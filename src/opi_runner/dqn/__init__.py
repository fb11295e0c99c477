"""The paper's fully convolutional DQN (Section 5.1) on stable-baselines3, and the DQN collector.

:mod:`opi_runner.dqn.config` holds its settings and :mod:`opi_runner.dqn.layers` the network's
layer settings (no torch: config validation uses them), :mod:`opi_runner.dqn.policy` the
Q-network and its SB3 policy, :mod:`opi_runner.dqn.collect` trains it and returns the OPI
dataset (SPEC 2). The last two import torch and stable-baselines3, so they are imported on
first attribute access: a job without a network (blocks world, tabular classifiers) never
pays for torch.
"""

from __future__ import annotations

from opi_runner.dqn.config import DQNConfig
from opi_runner.dqn.layers import PAPER_CONV_LAYERS, conv_layers_with_output_stride, validate_conv_layers
from opi_runner.lazy import lazy_getattr

# name -> module holding it, imported on first access (PEP 562).
_LAZY: dict[str, str] = {
    "collect_with_dqn": "opi_runner.dqn.collect",
    "greedy_success_rate": "opi_runner.dqn.collect",
    "make_dqn": "opi_runner.dqn.collect",
    "FCNDQNPolicy": "opi_runner.dqn.policy",
    "FCNQNetwork": "opi_runner.dqn.policy",
    "FCNQValues": "opi_runner.dqn.policy",
    "pucks_hit": "opi_runner.dqn.policy",
    "reachable_action_mask": "opi_runner.dqn.policy",
}

__all__ = ["PAPER_CONV_LAYERS", "DQNConfig", "conv_layers_with_output_stride", "validate_conv_layers", *_LAZY]


__getattr__ = lazy_getattr(__name__, _LAZY)
