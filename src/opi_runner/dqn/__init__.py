"""The paper's fully convolutional DQN (Section 5.1) on stable-baselines3, and the DQN collector.

:mod:`opi_runner.dqn.policy` holds the Q-network and its SB3 policy,
:mod:`opi_runner.dqn.collect` trains it and returns the OPI dataset (SPEC 2).
"""

from opi_runner.dqn.collect import DQNConfig, collect_with_dqn, make_dqn
from opi_runner.dqn.policy import (
    PAPER_CONV_LAYERS,
    FCNDQNPolicy,
    FCNQNetwork,
    FCNQValues,
    conv_layers_with_output_stride,
    pucks_hit,
    reachable_action_mask,
)

__all__ = [
    "PAPER_CONV_LAYERS",
    "DQNConfig",
    "FCNDQNPolicy",
    "FCNQNetwork",
    "FCNQValues",
    "collect_with_dqn",
    "conv_layers_with_output_stride",
    "make_dqn",
    "pucks_hit",
    "reachable_action_mask",
]
