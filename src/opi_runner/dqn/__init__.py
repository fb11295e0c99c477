"""The paper's fully convolutional DQN (Section 5.1) on stable-baselines3, and the DQN collector.

:mod:`opi_runner.dqn.layers` holds the network's layer settings (no torch: config validation
uses them), :mod:`opi_runner.dqn.policy` the Q-network and its SB3 policy,
:mod:`opi_runner.dqn.collect` trains it and returns the OPI dataset (SPEC 2). The last two
import torch and stable-baselines3, so they are imported on first attribute access: a job
without a network (blocks world, tabular classifiers) never pays for torch.
"""

from __future__ import annotations

import importlib
from typing import Any

from opi_runner.dqn.layers import PAPER_CONV_LAYERS, conv_layers_with_output_stride, validate_conv_layers

# name -> module holding it, imported on first access (PEP 562).
_LAZY: dict[str, str] = {
    "DQNConfig": "opi_runner.dqn.collect",
    "collect_with_dqn": "opi_runner.dqn.collect",
    "make_dqn": "opi_runner.dqn.collect",
    "FCNDQNPolicy": "opi_runner.dqn.policy",
    "FCNQNetwork": "opi_runner.dqn.policy",
    "FCNQValues": "opi_runner.dqn.policy",
    "pucks_hit": "opi_runner.dqn.policy",
    "reachable_action_mask": "opi_runner.dqn.policy",
}

__all__ = ["PAPER_CONV_LAYERS", "conv_layers_with_output_stride", "validate_conv_layers", *_LAZY]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
