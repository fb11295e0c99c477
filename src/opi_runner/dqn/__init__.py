"""The paper's fully convolutional DQN (Section 5.1) on stable-baselines3, and the DQN collector.

:mod:`opi_runner.dqn.config` holds its settings (no torch: a config is validated without it),
:mod:`opi_runner.dqn.policy` the Q-network and its SB3 policy,
:mod:`opi_runner.dqn.collect` trains it and returns the OPI dataset (SPEC 2).
The torch modules are imported on first attribute access (PEP 562).
"""

from __future__ import annotations

import importlib
from typing import Any

from opi_runner.dqn.config import PAPER_CONV_LAYERS, DQNConfig, conv_layers_with_output_stride

# name -> module holding it, imported on first access: these need torch.
_LAZY: dict[str, str] = {
    "collect_with_dqn": "opi_runner.dqn.collect",
    "make_dqn": "opi_runner.dqn.collect",
    "FCNDQNPolicy": "opi_runner.dqn.policy",
    "FCNQNetwork": "opi_runner.dqn.policy",
    "FCNQValues": "opi_runner.dqn.policy",
    "pucks_hit": "opi_runner.dqn.policy",
    "reachable_action_mask": "opi_runner.dqn.policy",
}

__all__ = ["PAPER_CONV_LAYERS", "DQNConfig", "conv_layers_with_output_stride", *_LAZY]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
