"""The interface every OPI classifier ``g: (state, action) -> block`` implements (Algorithm 2)."""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from opi_runner.spaces_util import Observations


class StateActionClassifier(ABC):
    """Predicts the state-action block of ``(state, action)`` pairs.

    OPI trains a fresh instance on every iteration (``fit``) and then uses it for State
    Projection (``predict_all_actions``): the set of blocks predicted for a state over all
    of its actions is that state's key (its abstract state).

    Block ids are ``0 .. num_blocks - 1``, where ``num_blocks`` is given to ``fit``; the
    probability columns of ``predict_proba`` follow these ids even when some block has no
    training example (its column is then 0).
    """

    @property
    @abstractmethod
    def num_actions(self) -> int:
        """Number of (discrete) actions of the environment: the width of ``predict_all_actions``."""

    @abstractmethod
    def fit(
        self,
        states: Observations,
        actions: np.ndarray,
        labels: np.ndarray,
        num_blocks: int,
        *,
        seed: int,
    ) -> dict[str, float]:
        """Train on ``(states[i], actions[i]) -> labels[i]``.

        :param states: batch of observations, ``(n, ...)`` array or dict of such arrays.
        :param actions: ``(n,)`` int64 action indices.
        :param labels: ``(n,)`` int64 block ids in ``[0, num_blocks)``.
        :param num_blocks: number of blocks K (fixes the width of ``predict_proba``).
        :param seed: seed of every random choice made while training.
        :return: training metrics, at least ``"accuracy"`` (training-set accuracy); a
            classifier that holds out a validation split also reports
            ``"val_balanced_accuracy"``.
        """

    @abstractmethod
    def predict_proba(self, states: Observations, actions: np.ndarray) -> np.ndarray:
        """``(n, num_blocks)`` float probability of each block for each ``(states[i], actions[i])``."""

    @abstractmethod
    def predict_all_actions(self, states: Observations) -> tuple[np.ndarray, np.ndarray]:
        """Block of every action of every state, and its probability (State Projection).

        Implementations score all ``n * num_actions`` pairs at once, never looping over
        actions in Python.

        :return: ``(blocks, confidence)``: ``(n, num_actions)`` int64 most probable block
            per action, and ``(n, num_actions)`` float32 probability of that block.
        """

    def predict(self, states: Observations, actions: np.ndarray) -> np.ndarray:
        """``(n,)`` int64 most probable block of each pair."""
        return np.asarray(np.argmax(self.predict_proba(states, actions), axis=1), dtype=np.int64)
