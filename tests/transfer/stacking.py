"""A hand-built stacking abstraction shared by the transfer tests: a pixel-oracle classifier and
the quotient MDP it induces (empty --pick--> full --place on a stack (+10)--> goal)."""

from __future__ import annotations

import numpy as np

from opi_runner.classifiers import StateActionClassifier
from opi_runner.quotient import QuotientMDP

EMPTY, FULL, GOAL = 0, 1, 2  # abstract states
PICK, MISS, STACK, GROUND = 0, 1, 2, 3  # blocks


class PixelOracle(StateActionClassifier):
    """A stand-in for a trained classifier on the pucks world: a pixel showing a puck is
    "pick" (empty hand) or "place on a stack" (full hand), any other pixel "miss" / "place on
    the ground". Counts its calls."""

    def __init__(self, size: int) -> None:
        self.size = size
        self.calls = 0

    @property
    def num_actions(self) -> int:
        return self.size * self.size

    def fit(self, states, actions, labels, num_blocks, *, seed):
        raise NotImplementedError

    def predict_proba(self, states, actions):
        raise NotImplementedError

    def predict_all_actions(self, states):
        self.calls += 1
        on_puck = states["image"].reshape(len(states["hand"]), -1) > 0
        full = np.asarray(states["hand"]).reshape(-1, 1) == 1
        blocks = np.where(full, np.where(on_puck, STACK, GROUND), np.where(on_puck, PICK, MISS))
        return blocks.astype(np.int64), np.ones(blocks.shape, np.float32)


def stacking_quotient() -> QuotientMDP:
    """empty --pick--> full --place on a stack (+10)--> goal; miss and ground lead to empty."""
    keys = np.array([[1, 1, 0, 0], [0, 0, 1, 1], [0, 0, 0, 0]], dtype=bool)
    return QuotientMDP(
        keys, np.array([FULL, EMPTY, GOAL, EMPTY]), np.array([0.0, 0.0, 10.0, 0.0]), GOAL, np.array([EMPTY])
    )
