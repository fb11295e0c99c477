"""A classifier whose ``fit`` is looked up in the stage cache first.

OPI retrains its classifier on every iteration (Algorithm 2), and the jobs of a T_a x T_c grid
(Figure 5) train on the same dataset with the same labels and seeds until their thresholds make
the partitions differ (the first iteration's labels are always the reward split). Caching the
fit lets such a grid train each distinct DRN once.
"""

from __future__ import annotations

import hashlib
import pickle
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from opi_runner.classifiers.base import StateActionClassifier
from opi_runner.pipeline.cache import StageCache, stage_key
from opi_runner.spaces_util import Observations


class CachedFitClassifier(StateActionClassifier):
    """Wraps a fresh classifier; ``fit`` is loaded from the cache when the same fit was made before.

    The key is the classifier's settings, the dataset's key, the labels, the actions, the number
    of blocks and the seed, so a cached fit is the fit this job would have made. Prediction is
    the fitted inner classifier's. It pickles with its inner classifier, so a stored partition
    needs no unwrapping.
    """

    def __init__(
        self, inner: StateActionClassifier, cache: StageCache, settings: Mapping[str, Any], dataset_key: str
    ) -> None:
        self.inner = inner
        self.cache = cache
        self.settings = dict(settings)
        self.dataset_key = dataset_key

    @property
    def num_actions(self) -> int:
        return self.inner.num_actions

    def fit_key(self, actions: np.ndarray, labels: np.ndarray, num_blocks: int, seed: int) -> str:
        """The cache key of one fit (the states are the dataset's: its key stands for them)."""
        digest = hashlib.sha256()
        for array in (actions, labels):
            array = np.ascontiguousarray(array)
            digest.update(f"{array.dtype}{array.shape}".encode())
            digest.update(array.tobytes())
        spec = {
            "settings": self.settings,
            "num_blocks": int(num_blocks),
            "seed": int(seed),
            "pairs": digest.hexdigest(),
        }
        return stage_key("fit", spec, {"collect": self.dataset_key})

    def fit(
        self, states: Observations, actions: np.ndarray, labels: np.ndarray, num_blocks: int, *, seed: int
    ) -> dict[str, float]:
        def compute(out: Path) -> None:
            metrics = self.inner.fit(states, actions, labels, num_blocks, seed=seed)
            with open(out / "classifier.pkl", "wb") as fh:
                pickle.dump((self.inner, metrics), fh)

        path, _ = self.cache.get_or_compute(self.fit_key(actions, labels, num_blocks, seed), compute)
        with open(path / "classifier.pkl", "rb") as fh:
            self.inner, metrics = pickle.load(fh)
        return metrics

    def predict_proba(self, states: Observations, actions: np.ndarray) -> np.ndarray:
        return self.inner.predict_proba(states, actions)

    def predict_all_actions(self, states: Observations) -> tuple[np.ndarray, np.ndarray]:
        return self.inner.predict_all_actions(states)
