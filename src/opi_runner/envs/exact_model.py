"""A fully enumerated finite MDP, deterministic or stochastic: the input of exact minimal homomorphisms."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from opi_runner.spaces_util import Observations, obs_len, obs_rows, obs_take


@dataclass(frozen=True)
class ExactModel:
    """Every state, the outcomes of every action, and which states terminate.

    Deterministic model (``probability is None``): ``next_state`` and ``reward`` are ``(S, A)``,
    one next state and reward per action. Stochastic model: ``next_state``, ``reward`` and
    ``probability`` are ``(S, A, B)``: outcome ``b`` of action ``a`` in state ``s`` leads to
    ``next_state[s, a, b]`` with reward ``reward[s, a, b]`` (rewards may depend on the outcome,
    as in blocks world with failures: a move into the goal pays +100, its failure -1) and
    probability ``probability[s, a, b]``; unused outcome slots hold next state -1 and
    probability 0. The outcome view (:attr:`outcome_states`, ...) is ``(S, A, B)`` for both kinds
    (``B = 1`` for a deterministic model), so algorithms need one code path.

    ``next_state`` is -1 throughout the rows of terminal states, which take no action.
    Entering a terminal state ends the episode (``terminated`` in Gymnasium's sense).
    """

    observations: Observations
    next_state: np.ndarray
    reward: np.ndarray
    terminal: np.ndarray
    start_states: np.ndarray
    probability: np.ndarray | None = None
    _index: dict[bytes, int] = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        n = obs_len(self.observations)
        if self.next_state.shape[0] != n or self.reward.shape != self.next_state.shape:
            raise ValueError("ExactModel: observations, next_state and reward disagree in size")
        expected_ndim = 2 if self.probability is None else 3
        if self.next_state.ndim != expected_ndim:
            raise ValueError(
                f"ExactModel: next_state must be (S, A) without probability and (S, A, B) with it, "
                f"got shape {self.next_state.shape}"
            )
        if self.probability is not None:
            if self.probability.shape != self.next_state.shape:
                raise ValueError("ExactModel: probability and next_state disagree in size")
            live = ~np.asarray(self.terminal, dtype=bool)
            if np.any(self.probability[self.next_state < 0] != 0) or not np.allclose(
                self.probability[live].sum(axis=-1), 1.0
            ):
                raise ValueError("ExactModel: the outcome probabilities of every action must sum to 1")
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

    @property
    def is_deterministic(self) -> bool:
        """True when every action has one outcome (held as ``(S, A)`` arrays)."""
        return self.probability is None

    @property
    def outcome_states(self) -> np.ndarray:
        """``(S, A, B)`` int64 next state of every outcome (-1: no outcome)."""
        return self.next_state[..., None] if self.probability is None else self.next_state

    @property
    def outcome_rewards(self) -> np.ndarray:
        """``(S, A, B)`` float64 reward of every outcome."""
        return self.reward[..., None] if self.probability is None else self.reward

    @property
    def outcome_probabilities(self) -> np.ndarray:
        """``(S, A, B)`` float64 probability of every outcome (0 for unused slots)."""
        if self.probability is None:
            return (self.next_state >= 0).astype(np.float64)[..., None]
        return self.probability

    @property
    def expected_reward(self) -> np.ndarray:
        """``(S, A)`` expected reward of every action."""
        return (self.outcome_probabilities * self.outcome_rewards).sum(axis=-1)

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

    def optimal_q(self, gamma: float = 1.0, tol: float = 1e-9, max_iter: int = 10_000) -> np.ndarray:
        """``(S, A)`` optimal undiscounted (default) action values, by value iteration (-inf in
        terminal rows). Terminal states are worth 0: their reward is collected on the transition
        into them."""
        values = np.zeros(self.num_states)
        nxt = self.outcome_states
        safe = np.where(nxt >= 0, nxt, 0)
        p, r = self.outcome_probabilities, self.outcome_rewards
        live = ~self.terminal
        continues = ~self.terminal[safe] & (nxt >= 0)
        q = np.zeros(self.next_state.shape[:2])
        for _ in range(max_iter):
            q = (p * (r + gamma * np.where(continues, values[safe], 0.0))).sum(axis=-1)
            new = np.where(live, q.max(axis=1, initial=-np.inf, where=live[:, None]), 0.0)
            if np.max(np.abs(new - values)) < tol:
                values = new
                break
            values = new
        return np.where(live[:, None], q, -np.inf)

    def optimal_values(self, gamma: float = 1.0, tol: float = 1e-9, max_iter: int = 10_000) -> np.ndarray:
        """Optimal undiscounted (default) return from each state, by value iteration (0 for terminal states)."""
        q = self.optimal_q(gamma, tol, max_iter)
        return np.where(self.terminal, 0.0, q.max(axis=1, initial=-np.inf, where=~self.terminal[:, None]))

    def policy_values(
        self,
        action_probabilities: np.ndarray,
        horizon: int | None = None,
        gamma: float = 1.0,
        tol: float = 1e-9,
        rewards: np.ndarray | float | None = None,
    ) -> np.ndarray:
        """Expected return of a stationary policy from each state (0 for terminal states).

        :param action_probabilities: ``(S, A)`` probability of each action in each state
            (terminal rows are ignored).
        :param horizon: return over at most this many steps (an env's time limit), exactly;
            None: iterate to convergence (``tol``), for policies that end episodes surely.
        :param rewards: other rewards per outcome (broadcast to ``(S, A, B)``) instead of the
            model's: ``rewards=1.0`` gives the expected episode length (Figure 3's optimal reward
            per step under failures is E[return] / E[length] of the optimal policy).
        """
        pi = np.asarray(action_probabilities, dtype=np.float64)
        if pi.shape != self.next_state.shape[:2]:
            raise ValueError(f"action_probabilities must have shape {self.next_state.shape[:2]}, got {pi.shape}")
        nxt = self.outcome_states
        safe = np.where(nxt >= 0, nxt, 0)
        p = self.outcome_probabilities
        r = self.outcome_rewards if rewards is None else np.broadcast_to(np.asarray(rewards, dtype=np.float64), p.shape)
        continues = ~self.terminal[safe] & (nxt >= 0)
        live = ~self.terminal
        values = np.zeros(self.num_states)
        for _ in range(horizon if horizon is not None else 100_000):
            q = (p * (r + gamma * np.where(continues, values[safe], 0.0))).sum(axis=-1)
            new = np.where(live, (pi * q).sum(axis=1), 0.0)
            done = horizon is None and np.max(np.abs(new - values)) < tol
            values = new
            if done:
                break
        return values

    def reachable(self) -> np.ndarray:
        """``(S,)`` bool: the states reachable from the start states by outcomes of positive probability."""
        seen = np.zeros(self.num_states, dtype=bool)
        seen[self.start_states] = True
        queue = deque(self.start_states.tolist())
        nxt, p = self.outcome_states, self.outcome_probabilities
        while queue:
            s = queue.popleft()
            for t in np.unique(nxt[s][(p[s] > 0) & (nxt[s] >= 0)]):
                if not seen[t]:
                    seen[t] = True
                    queue.append(int(t))
        return seen

    def restricted(self, keep: np.ndarray) -> ExactModel:
        """The model on the states ``keep`` (a bool mask closed under transitions, e.g.
        :meth:`reachable`), renumbered in their order; observations are kept, so
        :meth:`state_index` of an env observation still works."""
        keep = np.asarray(keep, dtype=bool)
        kept = np.flatnonzero(keep)
        new_id = np.full(self.num_states, -1, dtype=np.int64)
        new_id[kept] = np.arange(len(kept))
        nxt = self.next_state[kept]
        if np.any((nxt >= 0) & (new_id[np.where(nxt >= 0, nxt, 0)] < 0)):
            raise ValueError("ExactModel.restricted: the kept states are not closed under transitions")
        if not keep[self.start_states].all():
            raise ValueError("ExactModel.restricted: every start state must be kept")
        return ExactModel(
            observations=obs_take(self.observations, kept),
            next_state=np.where(nxt >= 0, new_id[np.where(nxt >= 0, nxt, 0)], -1),
            reward=self.reward[kept],
            terminal=self.terminal[kept],
            start_states=new_id[self.start_states],
            probability=None if self.probability is None else self.probability[kept],
        )


def stochastic_model(
    observations: Observations,
    outcomes: list[list[list[tuple[float, int, float]]] | None],
    num_actions: int,
    start_states: np.ndarray,
) -> ExactModel:
    """An :class:`ExactModel` from per-state lists of ``(probability, next state, reward)``
    outcomes of every action (``None`` for a terminal state).

    Outcomes with the same next state and reward are merged (their probabilities add up);
    when every action then has one outcome the model is deterministic (``(S, A)`` arrays), so
    a stochastic env with no noise gives the same model as a deterministic one.
    """
    num_states = len(outcomes)
    merged: list[list[list[tuple[float, int, float]]] | None] = []
    width = 1
    for rows in outcomes:
        if rows is None:
            merged.append(None)
            continue
        state_rows = []
        for row in rows:
            totals: dict[tuple[int, float], float] = {}
            for p, s_next, r in row:
                if p > 0:
                    totals[int(s_next), float(r)] = totals.get((int(s_next), float(r)), 0.0) + float(p)
            state_rows.append([(p, s, r) for (s, r), p in totals.items()])
            width = max(width, len(totals))
        merged.append(state_rows)
    terminal = np.array([rows is None for rows in merged], dtype=bool)
    shape = (num_states, num_actions, width)
    next_state = np.full(shape, -1, dtype=np.int64)
    reward = np.zeros(shape)
    probability = np.zeros(shape)
    for s, rows in enumerate(merged):
        for a, row in enumerate(rows or []):
            for b, (p, s_next, r) in enumerate(row):
                next_state[s, a, b], reward[s, a, b], probability[s, a, b] = s_next, r, p
    start_states = np.asarray(start_states, dtype=np.int64)
    if width == 1:
        return ExactModel(observations, next_state[..., 0], reward[..., 0], terminal, start_states)
    return ExactModel(observations, next_state, reward, terminal, start_states, probability)


def with_failures(model: ExactModel, failure_probability: float, failure_reward: float) -> ExactModel:
    """``model`` where every action fails with probability ``failure_probability`` and then
    leaves the state unchanged with reward ``failure_reward`` (blocks world and grid pucks,
    after Wolfe & Barto). ``failure_probability == 0`` returns ``model`` itself."""
    if failure_probability == 0:
        return model
    if not model.is_deterministic:
        raise ValueError("with_failures: the model must be deterministic")
    live = ~model.terminal
    outcomes: list[list[list[tuple[float, int, float]]] | None] = []
    for s in range(model.num_states):
        if not live[s]:
            outcomes.append(None)
            continue
        outcomes.append(
            [
                [
                    (1.0 - failure_probability, int(model.next_state[s, a]), float(model.reward[s, a])),
                    (failure_probability, s, failure_reward),
                ]
                for a in range(model.num_actions)
            ]
        )
    return stochastic_model(model.observations, outcomes, model.num_actions, model.start_states)


def from_toy_text(env: Any, reachable_only: bool = True) -> ExactModel:
    """ExactModel of a Gymnasium toy-text env (FrozenLake, CliffWalking, Taxi) from its ``P``.

    A stochastic ``P`` (FrozenLake with ``is_slippery=True``) gives a stochastic model. A state
    is terminal when some transition into it terminates. With ``reachable_only`` (default) the
    model keeps only the states reachable from the start distribution, so partitions are scored
    over states an episode can meet (Taxi lists 500 states, of which 404 are reachable: 400
    live ones and the 4 delivered states, as blocks world leaves out its unreachable goals).
    """
    base = env.unwrapped
    table = base.P
    num_states, num_actions = len(table), len(table[0])
    terminal = np.zeros(num_states, dtype=bool)
    for s in range(num_states):
        for a in range(num_actions):
            for p, s_next, _, done in table[s][a]:
                if p > 0:
                    terminal[s_next] |= bool(done)
    outcomes = [
        None if terminal[s] else [[(p, s_next, r) for p, s_next, r, _ in table[s][a]] for a in range(num_actions)]
        for s in range(num_states)
    ]
    if hasattr(base, "initial_state_distrib"):
        start_states = np.flatnonzero(np.asarray(base.initial_state_distrib) > 0)
    else:
        start_states = np.array([int(base.reset()[0])])
    observations = np.arange(num_states, dtype=np.int64)
    model = stochastic_model(observations, outcomes, num_actions, start_states)
    return model.restricted(model.reachable()) if reachable_only else model
