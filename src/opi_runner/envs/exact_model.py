"""A fully enumerated deterministic MDP, the input of exact minimal homomorphisms."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from opi_runner.spaces_util import Observations, obs_len, obs_rows


@dataclass(frozen=True)
class ExactModel:
    """Every state, the next state and reward of every action, and which states terminate.

    ``next_state[s, a] == -1`` only in the rows of terminal states, which take no action.
    Entering a terminal state ends the episode (``terminated`` in Gymnasium's sense).
    """

    observations: Observations
    next_state: np.ndarray
    reward: np.ndarray
    terminal: np.ndarray
    start_states: np.ndarray
    _index: dict[bytes, int] = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        n = obs_len(self.observations)
        if self.next_state.shape[0] != n or self.reward.shape != self.next_state.shape:
            raise ValueError("ExactModel: observations, next_state and reward disagree in size")
        if self.terminal.shape != (n,):
            raise ValueError("ExactModel: terminal must have one entry per state")
        rows = obs_rows(self.observations)
        for i, row in enumerate(rows):
            self._index.setdefault(row.tobytes(), i)
        if len(self._index) != n:
            raise ValueError("ExactModel: two states share one observation")

    @property
    def num_states(self) -> int:
        return int(self.next_state.shape[0])

    @property
    def num_actions(self) -> int:
        return int(self.next_state.shape[1])

    def state_indices(self, observations: Observations) -> np.ndarray:
        """State index of each observation in a batch; KeyError for one the model lacks."""
        return np.array([self._index[row.tobytes()] for row in obs_rows(observations)], dtype=np.int64)

    def state_index(self, observation: Any) -> int:
        """State index of a single observation."""
        if isinstance(observation, dict):
            batch = {k: np.asarray(v)[None] for k, v in observation.items()}
        else:
            batch = np.asarray(observation)[None]
        return int(self.state_indices(batch)[0])

    def optimal_values(self, gamma: float = 1.0, tol: float = 1e-9, max_iter: int = 10_000) -> np.ndarray:
        """Optimal undiscounted (default) return from each state, by value iteration.

        Terminal states are worth 0: their reward is collected on the transition into them.
        """
        values = np.zeros(self.num_states)
        live = ~self.terminal
        for _ in range(max_iter):
            nxt = np.where(self.next_state >= 0, self.next_state, 0)
            q = self.reward + gamma * np.where(self.terminal[nxt], 0.0, values[nxt])
            new = np.where(live, q.max(axis=1, initial=-np.inf, where=self.next_state >= 0), 0.0)
            if np.max(np.abs(new - values)) < tol:
                return new
            values = new
        return values


def from_toy_text(env: Any) -> ExactModel:
    """ExactModel of a Gymnasium toy-text env (FrozenLake, CliffWalking, Taxi) from its ``P``.

    Raises ``ValueError`` for a stochastic ``P`` (OPI assumes deterministic transitions).
    A state is terminal when some transition into it terminates.
    """
    base = env.unwrapped
    table = base.P
    num_states, num_actions = len(table), len(table[0])
    next_state = np.empty((num_states, num_actions), dtype=np.int64)
    reward = np.empty((num_states, num_actions))
    terminal = np.zeros(num_states, dtype=bool)
    for s in range(num_states):
        for a in range(num_actions):
            outcomes = [o for o in table[s][a] if o[0] > 0]
            if len(outcomes) != 1:
                raise ValueError(
                    f"from_toy_text: state {s} action {a} has {len(outcomes)} outcomes; "
                    "only deterministic envs are supported (e.g. FrozenLake is_slippery=False)"
                )
            _, s_next, r, done = outcomes[0]
            next_state[s, a], reward[s, a] = s_next, r
            terminal[s_next] |= bool(done)
    next_state[terminal] = -1
    reward[terminal] = 0.0
    if hasattr(base, "initial_state_distrib"):
        start_states = np.flatnonzero(np.asarray(base.initial_state_distrib) > 0)
    else:
        start_states = np.array([int(base.reset()[0])])
    observations = np.arange(num_states, dtype=np.int64)
    return ExactModel(observations, next_state, reward, terminal, start_states.astype(np.int64))
