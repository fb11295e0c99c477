"""State-action classifiers for OPI: the interface, tabular models and the DRN.

Every classifier is imported on first attribute access (PEP 562): tabular runs never import
torch, and validating a config (which needs only :class:`DRNConfig`) imports neither torch
nor scikit-learn.
"""

from __future__ import annotations

from opi_runner.classifiers.base import StateActionClassifier
from opi_runner.classifiers.drn_config import DRNConfig
from opi_runner.lazy import lazy_getattr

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


__getattr__ = lazy_getattr(__name__, _LAZY)
