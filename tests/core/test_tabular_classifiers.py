"""Decision tree and 1-NN block classifiers: features, block ids, vectorised projection."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from opi_runner.classifiers import (
    DecisionTreeBlockClassifier,
    NearestNeighbourBlockClassifier,
    StateActionClassifier,
)

CLASSIFIERS = [DecisionTreeBlockClassifier, NearestNeighbourBlockClassifier]


def _pairs(num_states: int = 6, num_actions: int = 3):
    """Every (state, action) pair of a toy problem whose block is (s + 2a) % 5, with two
    copies of each pair so both classifiers fit it exactly."""
    states = np.repeat(np.arange(num_states), num_actions)
    actions = np.tile(np.arange(num_actions), num_states)
    labels = (states + 2 * actions) % 5
    return np.concatenate([states, states]), np.concatenate([actions, actions]), np.concatenate([labels, labels])


@pytest.mark.parametrize("cls", CLASSIFIERS)
def test_fits_integer_states_through_one_hot(cls):
    states, actions, labels = _pairs()
    clf = cls(3, observation_space=gym.spaces.Discrete(6))
    assert isinstance(clf, StateActionClassifier) and clf.num_actions == 3
    metrics = clf.fit(states, actions, labels, 5, seed=0)
    assert metrics["accuracy"] == 1.0
    np.testing.assert_array_equal(clf.predict(states, actions), labels)
    features = clf.state_features(np.array([2, 0]))
    np.testing.assert_array_equal(features, np.eye(6, dtype=np.float32)[[2, 0]])


@pytest.mark.parametrize("cls", CLASSIFIERS)
def test_predict_all_actions_matches_pairwise_predictions(cls):
    rng = np.random.default_rng(0)
    states = rng.integers(0, 3, (200, 4)).astype(np.float32)  # Box-like rows
    actions = rng.integers(0, 5, 200)
    labels = (states[:, 0].astype(int) + actions) % 4
    clf = cls(5)
    clf.fit(states, actions, labels, 4, seed=0)
    query = rng.integers(0, 3, (30, 4)).astype(np.float32)
    blocks, confidence = clf.predict_all_actions(query)
    assert blocks.shape == (30, 5) and blocks.dtype == np.int64
    assert confidence.shape == (30, 5) and confidence.dtype == np.float32
    for a in range(5):
        proba = clf.predict_proba(query, np.full(30, a))
        np.testing.assert_array_equal(blocks[:, a], proba.argmax(axis=1))
        np.testing.assert_allclose(confidence[:, a], proba.max(axis=1), rtol=1e-6)


@pytest.mark.parametrize("cls", CLASSIFIERS)
def test_blocks_absent_from_training_keep_their_ids(cls):
    states, actions, _ = _pairs()
    labels = np.where(actions == 0, 1, 4)  # blocks 0, 2, 3 never occur
    clf = cls(3, num_states=6)
    clf.fit(states, actions, labels, 5, seed=0)
    proba = clf.predict_proba(states, actions)
    assert proba.shape == (len(states), 5)
    np.testing.assert_array_equal(proba[:, [0, 2, 3]], 0.0)
    blocks, _ = clf.predict_all_actions(np.arange(6))
    np.testing.assert_array_equal(blocks, np.tile([1, 4, 4], (6, 1)))


def test_dict_observations_are_flattened():
    rng = np.random.default_rng(1)
    obs = {"image": rng.random((10, 1, 3, 3), dtype=np.float32), "hand": rng.integers(0, 2, 10)}
    train = {key: np.repeat(value, 9, axis=0) for key, value in obs.items()}  # every action of every state
    actions = np.tile(np.arange(9), 10)
    labels = train["hand"] * 2 + (actions > 4)
    clf = DecisionTreeBlockClassifier(9)
    clf.fit(train, actions, labels, 4, seed=0)
    blocks, _ = clf.predict_all_actions(obs)
    np.testing.assert_array_equal(blocks, obs["hand"][:, None] * 2 + (np.arange(9) > 4)[None, :])


def test_tree_seed_is_used():
    states, actions, labels = _pairs()
    a = DecisionTreeBlockClassifier(3, num_states=6)
    a.fit(states, actions, labels, 5, seed=7)
    assert a.sklearn_model().random_state == 7


def test_bad_input():
    with pytest.raises(ValueError, match="num_actions must be >= 1"):
        DecisionTreeBlockClassifier(0)
    clf = DecisionTreeBlockClassifier(3, num_states=6)
    states, actions, labels = _pairs()
    with pytest.raises(ValueError, match="labels must lie in"):
        clf.fit(states, actions, labels, 4, seed=0)
    with pytest.raises(ValueError, match="action outside"):
        clf.fit(states, actions + 1, labels, 5, seed=0)
    with pytest.raises(ValueError, match="state index outside"):
        clf.fit(states + 1, actions, labels, 5, seed=0)
    with pytest.raises(RuntimeError, match="not fitted"):
        clf.predict_all_actions(np.arange(3))
