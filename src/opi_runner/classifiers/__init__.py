"""State-action classifiers for OPI: the interface, tabular models and (lazily) the DRN.

The tabular classifiers import only scikit-learn. Neural classifiers are imported on first
attribute access so that tabular runs never import torch.
"""

from __future__ import annotations

import importlib
from typing import Any

from opi_runner.classifiers.base import StateActionClassifier
from opi_runner.classifiers.tabular import (
    DecisionTreeBlockClassifier,
    NearestNeighbourBlockClassifier,
    TabularBlockClassifier,
)

# name -> module holding it, imported on first access (PEP 562). Neural classifiers go here.
_LAZY: dict[str, str] = {
    "DRNBlockClassifier": "opi_runner.classifiers.drn",
}

__all__ = [
    "StateActionClassifier",
    "TabularBlockClassifier",
    "DecisionTreeBlockClassifier",
    "NearestNeighbourBlockClassifier",
    *_LAZY,
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
