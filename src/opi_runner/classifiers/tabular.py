"""Tabular state-action classifiers: the decision tree of the blocks world (Section 5.2) and
the 1-nearest-neighbour classifier of the correctness proof (Lemma 2).

A pair's features are the flattened observation (a one-hot for an integer state of a
``Discrete`` observation space, such as FrozenLake's) followed by a one-hot of the action.
"""

from __future__ import annotations

import warnings
from typing import Any

import gymnasium as gym
import numpy as np
from sklearn.base import ClassifierMixin
from sklearn.neighbors import KNeighborsClassifier
from sklearn.tree import DecisionTreeClassifier

from opi_runner.arrays import unique_rows
from opi_runner.classifiers.base import StateActionClassifier
from opi_runner.spaces_util import Observations, obs_len, obs_rows


class TabularBlockClassifier(StateActionClassifier):
    """A scikit-learn classifier over ``[state features, one-hot action]`` rows.

    :param num_actions: number of discrete actions.
    :param observation_space: the env's observation space; a ``Discrete`` one makes the
        state feature a one-hot of the state index.
    :param num_states: one-hot the (integer) observation over this many states, as a
        ``Discrete`` observation space does; overrides ``observation_space``.
    """

    def __init__(
        self,
        num_actions: int,
        *,
        observation_space: gym.Space | None = None,
        num_states: int | None = None,
    ) -> None:
        if num_actions < 1:
            raise ValueError(f"num_actions must be >= 1, got {num_actions}")
        if num_states is None and isinstance(observation_space, gym.spaces.Discrete):
            num_states = int(observation_space.n)
            self._state_offset = int(observation_space.start)
        else:
            self._state_offset = 0
        if num_states is not None and num_states < 1:
            raise ValueError(f"num_states must be >= 1, got {num_states}")
        self._num_actions = int(num_actions)
        self._num_states = num_states
        self._model: ClassifierMixin | None = None
        self._columns: np.ndarray | None = None  # block id of each column of predict_proba
        self._num_blocks = 0

    # ----------------------------------------------------------------- features
    @property
    def num_actions(self) -> int:
        return self._num_actions

    def _state_keys(self, states: Observations) -> np.ndarray:
        """``(n, F')`` float32 compact rows that identify states: the observation rows, or the
        state index (one column) for one-hot features (deduplicating these is cheap)."""
        if self._num_states is None:
            return obs_rows(states)
        index = np.asarray(states).reshape(-1).astype(np.int64) - self._state_offset
        if index.size and (index.min() < 0 or index.max() >= self._num_states):
            raise ValueError(f"state index outside [0, {self._num_states}) in the one-hot features")
        return index.astype(np.float32)[:, None]

    def _key_features(self, keys: np.ndarray) -> np.ndarray:
        """State features of :meth:`_state_keys` rows."""
        if self._num_states is None:
            return keys
        features = np.zeros((len(keys), self._num_states), dtype=np.float32)
        features[np.arange(len(keys)), keys[:, 0].astype(np.int64)] = 1.0
        return features

    def state_features(self, states: Observations) -> np.ndarray:
        """``(n, F)`` float32 features of a batch of states."""
        return self._key_features(self._state_keys(states))

    def _checked_actions(self, states: Observations, actions: np.ndarray) -> np.ndarray:
        actions = np.asarray(actions, dtype=np.int64).reshape(-1)
        if obs_len(states) != len(actions):
            raise ValueError(f"{obs_len(states)} states but {len(actions)} actions")
        if actions.size and (actions.min() < 0 or actions.max() >= self._num_actions):
            raise ValueError(f"action outside [0, {self._num_actions})")
        return actions

    def _features(self, state_features: np.ndarray, actions: np.ndarray) -> np.ndarray:
        one_hot = np.zeros((len(actions), self._num_actions), dtype=np.float32)
        one_hot[np.arange(len(actions)), actions] = 1.0
        return np.concatenate([state_features, one_hot], axis=1)

    def pair_features(self, states: Observations, actions: np.ndarray) -> np.ndarray:
        """``(n, F + A)`` float32 features of ``(states[i], actions[i])``."""
        actions = self._checked_actions(states, actions)
        return self._features(self.state_features(states), actions)

    # ----------------------------------------------------------------- model
    _weighted_fit = False  # fit distinct rows with counts as sample weights (estimators that take them)

    def _make_model(self, seed: int) -> ClassifierMixin:
        raise NotImplementedError

    def fit(
        self,
        states: Observations,
        actions: np.ndarray,
        labels: np.ndarray,
        num_blocks: int,
        *,
        seed: int,
    ) -> dict[str, float]:
        """Fit on every pair (no validation split: the tabular models fit the data exactly)."""
        labels = np.asarray(labels, dtype=np.int64).reshape(-1)
        if len(labels) == 0:
            raise ValueError("fit: no training pairs")
        if labels.min() < 0 or labels.max() >= num_blocks:
            raise ValueError(f"fit: labels must lie in [0, num_blocks={num_blocks})")
        inverse = None
        if self._weighted_fit:
            # Tabular data repeat (pair, label) rows constantly: fit each distinct row once,
            # weighted by its count (the same impurities, so the same tree, at the cost of the
            # distinct rows: Taxi's 10^5 transitions are 2 400 pairs).
            actions = self._checked_actions(states, actions)
            keys = self._state_keys(states)
            rows = np.concatenate([keys, actions[:, None].astype(np.float32), labels[:, None].astype(np.float32)], 1)
            distinct, inverse = unique_rows(rows)
            width = keys.shape[1]
            fit_x = self._features(self._key_features(distinct[:, :width]), distinct[:, width].astype(np.int64))
            fit_y = distinct[:, -1].astype(np.int64)
            fit_kwargs = {"sample_weight": np.bincount(inverse).astype(np.float64)}
        else:
            fit_x, fit_y, fit_kwargs = self.pair_features(states, actions), labels, {}
        self._model = self._make_model(seed)  # after the checks: a refused fit leaves no half-made model
        with warnings.catch_warnings():
            # One row per pair (OPI's split test fits distinct pairs) has as many classes as
            # rows in places; scikit-learn then guesses "regression?", which it is not.
            warnings.filterwarnings("ignore", message="The number of unique classes is greater than 50%")
            self._model.fit(fit_x, fit_y, **fit_kwargs)
        self._columns = np.asarray(self._model.classes_, dtype=np.int64)
        self._num_blocks = int(num_blocks)
        predicted = self._columns[self._raw_proba(fit_x).argmax(axis=1)]
        if inverse is not None:
            predicted = predicted[inverse]
        accuracy = float(np.mean(predicted == labels))
        return {"accuracy": accuracy}

    def _proba_rows(self, x: np.ndarray) -> np.ndarray:
        if self._model is None:
            raise RuntimeError("the classifier is not fitted")
        proba = np.zeros((len(x), self._num_blocks), dtype=np.float64)
        if len(x):
            # classes_ holds only the blocks seen in training; scatter them to their ids.
            proba[:, self._columns] = self._raw_proba(x)
        return proba

    def _raw_proba(self, x: np.ndarray) -> np.ndarray:
        """The estimator's ``predict_proba`` (columns in ``classes_`` order)."""
        return self._model.predict_proba(x)

    def predict_proba(self, states: Observations, actions: np.ndarray) -> np.ndarray:
        return self._proba_rows(self.pair_features(states, actions))

    def predict_all_actions(self, states: Observations) -> tuple[np.ndarray, np.ndarray]:
        a = self._num_actions
        # Tabular datasets repeat states a lot: score each distinct state once.
        distinct, inverse = unique_rows(self._state_keys(states))
        distinct = self._key_features(distinct)
        m = len(distinct)
        # Row i * A + j is (state i, action j): all m * A pairs in one call.
        x = np.concatenate([np.repeat(distinct, a, axis=0), np.tile(np.eye(a, dtype=np.float32), (m, 1))], axis=1)
        proba = self._proba_rows(x)
        blocks = proba.argmax(axis=1)
        confidence = proba[np.arange(len(x)), blocks]
        return (
            blocks.astype(np.int64).reshape(m, a)[inverse],
            confidence.astype(np.float32).reshape(m, a)[inverse],
        )

    def sklearn_model(self) -> Any:
        """The fitted scikit-learn estimator (for benchmarks and inspection)."""
        return self._model


class DecisionTreeBlockClassifier(TabularBlockClassifier):
    """scikit-learn ``DecisionTreeClassifier`` with its defaults (no class balancing, no
    calibration), ``random_state`` from the ``fit`` seed (SPEC 3)."""

    _weighted_fit = True

    def _make_model(self, seed: int) -> ClassifierMixin:
        return DecisionTreeClassifier(random_state=int(seed) % 2**32)

    def _raw_proba(self, x: np.ndarray) -> np.ndarray:
        # Our features are already float32 rows: skipping sklearn's input validation makes a
        # one-state call (acting) several times cheaper.
        return self._model.predict_proba(np.ascontiguousarray(x, dtype=np.float32), check_input=False)


class NearestNeighbourBlockClassifier(TabularBlockClassifier):
    """1-nearest-neighbour classifier (``KNeighborsClassifier(n_neighbors=1)``), the
    classifier of the paper's convergence proof (Lemma 2)."""

    def _make_model(self, seed: int) -> ClassifierMixin:
        return KNeighborsClassifier(n_neighbors=1)
