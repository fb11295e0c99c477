"""Transfer with options (Section 3.4, Table 1): options from a source quotient MDP, the options
agent and the two DQN baselines, and the steps-to-80%-success metric (SPEC 5).

:mod:`opi_runner.transfer.config` declares the settings (:class:`TransferConfig`),
:mod:`opi_runner.transfer.options` holds the options and their values,
:mod:`opi_runner.transfer.train` trains a target task with one method,
:mod:`opi_runner.transfer.metrics` the Table 1 metric.

Only the settings and the metric are imported eagerly; the options (scikit-learn through the
classifiers) and training (torch, SB3) on first attribute access (PEP 562), so that a config is
validated without them.
"""

from __future__ import annotations

from opi_runner.lazy import lazy_getattr
from opi_runner.transfer.config import METHODS, TransferConfig
from opi_runner.transfer.metrics import steps_to_success_rate

# name -> module holding it, imported on first access.
_LAZY: dict[str, str] = {
    **{name: "opi_runner.transfer.options" for name in ("Option", "OptionSet", "OptionValues")},
    **{
        name: "opi_runner.transfer.train"
        for name in ("OptionsDQN", "TransferResult", "TransferSource", "load_source_weights", "train_on_target")
    },
}

__all__ = [
    "METHODS",
    "TransferConfig",
    "steps_to_success_rate",
    *_LAZY,
]


__getattr__ = lazy_getattr(__name__, _LAZY)
