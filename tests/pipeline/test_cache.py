"""The stage cache's reuse of classifier fits across jobs (CachedFitClassifier)."""

from __future__ import annotations

import numpy as np

from opi_runner.classifiers import DecisionTreeBlockClassifier
from opi_runner.classifiers.base import StateActionClassifier
from opi_runner.pipeline.cache import StageCache
from opi_runner.pipeline.cached_classifier import CachedFitClassifier


class CountingTree(DecisionTreeBlockClassifier):
    fits = 0

    def fit(self, states, actions, labels, num_blocks, *, seed):
        CountingTree.fits += 1
        return super().fit(states, actions, labels, num_blocks, seed=seed)


def test_a_fit_of_the_same_inputs_is_reused_and_predicts_the_same(tmp_path) -> None:
    rng = np.random.default_rng(0)
    states, actions = rng.integers(0, 3, (200, 4)).astype(np.float32), rng.integers(0, 5, 200)
    labels = (states[:, 0] + actions) % 3
    cache, settings = StageCache(tmp_path), {"classifier": "tree"}

    def fitted(labels, seed=0, dataset="collect-a", settings=settings):
        classifier = CachedFitClassifier(CountingTree(5), cache, settings, dataset)
        metrics = classifier.fit(states, actions, labels, 3, seed=seed)
        return classifier, metrics

    CountingTree.fits = 0
    first, metrics = fitted(labels)
    assert isinstance(first, StateActionClassifier)  # a classifier: nothing unwraps it
    again, metrics_again = fitted(labels)
    assert CountingTree.fits == 1 and metrics_again == metrics
    assert again.inner is not first.inner  # loaded from the cache, not shared in memory
    np.testing.assert_array_equal(again.predict_all_actions(states)[0], first.predict_all_actions(states)[0])
    assert again.num_actions == 5
    # Any input that can change the fit changes the key.
    fitted((labels + 1) % 3)
    fitted(labels, seed=1)
    fitted(labels, dataset="collect-b")
    fitted(labels, settings={"classifier": "other"})
    assert CountingTree.fits == 5
