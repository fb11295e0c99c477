"""Transfer with options (Section 3.4, Table 1): options from a source quotient MDP, the options
agent and the two DQN baselines, and the steps-to-80%-success metric (SPEC 5).

:mod:`opi_runner.transfer.options` holds the options and their values,
:mod:`opi_runner.transfer.train` trains a target task with one method,
:mod:`opi_runner.transfer.metrics` the Table 1 metric.
"""

from opi_runner.transfer.metrics import steps_to_success_rate
from opi_runner.transfer.options import Option, OptionSet, OptionValues
from opi_runner.transfer.train import (
    METHODS,
    OptionsDQN,
    TransferConfig,
    TransferResult,
    load_source_weights,
    train_on_target,
)

__all__ = [
    "METHODS",
    "Option",
    "OptionSet",
    "OptionValues",
    "OptionsDQN",
    "TransferConfig",
    "TransferResult",
    "load_source_weights",
    "steps_to_success_rate",
    "train_on_target",
]
