"""State-action classifiers for OPI: the interface, tabular models and the DRN.

Every classifier is imported on first attribute access (PEP 562): tabular runs never import
torch, and validating a config (which needs only :class:`DRNConfig`) imports neither torch
nor scikit-learn.
"""

from __future__ import annotations

import importlib
from typing import Any

from opi_runner.classifiers.base import StateActionClassifier
from opi_runner.classifiers.drn_config import DRNConfig

# name -> module holding it, imported on first access (PEP 562).
_LAZY: dict[str, str] = {
    "TabularBlockClassifier": "opi_runner.classifiers.tabular",
    "DecisionTreeBlockClassifier": "opi_runner.classifiers.tabular",
    "NearestNeighbourBlockClassifier": "opi_runner.classifiers.tabular",
    "DRNBlockClassifier": "opi_runner.classifiers.drn",
}

__all__ = [
    "StateActionClassifier",
    "DRNConfig",
    *_LAZY,
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
