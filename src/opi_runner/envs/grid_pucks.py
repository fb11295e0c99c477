"""The discrete grid pucks world of Figure 1 of the paper (SPEC 1.2), with its exact model.

Pucks lie on a ``num_cells x num_cells`` grid; a cell holds a stack of any height. The agent
has one hand and one action per cell: the hand state selects what the action does, as in the
continuous pucks world (SPEC 1.1):

* hand empty: pick the top puck of the cell; picking from an empty cell is a no-op;
* hand full: place the held puck on the cell (on the ground, or on top of its stack).

The goal is one stack holding all ``num_pucks`` pucks: reward 10 and ``terminated`` on the
step that builds it, reward 0 on every other step. The episode is truncated after
``max_steps`` steps (TimeLimit semantics: ``truncated`` is also set when the last allowed step
reaches the goal).

With 2 pucks on 4x4 cells the MDP has 152 states and its minimal quotient MDP has 3 states
(pucks apart / one puck in hand / goal) and 4 abstract actions, the diagram of Figure 1.
"""

from __future__ import annotations

import functools
from collections import deque
from itertools import combinations
from math import comb
from typing import Any

import numpy as np
from gymnasium import spaces

from opi_runner.arguments import check_int, check_probability
from opi_runner.envs.exact_model import ExactModel, with_failures
from opi_runner.envs.tables import LazyTransitionTable, TableWorldEnv, read_only

GOAL_REWARD = 10.0
CELL_PIXELS = 28  # the reference renders 4 cells as 112x112 pixels

_BACKGROUND = np.array([235, 235, 235], dtype=np.uint8)
_GRID_LINE = np.array([150, 150, 150], dtype=np.uint8)
_HAND_EMPTY = np.array([60, 160, 60], dtype=np.uint8)
_HAND_FULL = np.array([230, 120, 20], dtype=np.uint8)
_MARKER = np.array([255, 255, 255], dtype=np.uint8)


def _validate(num_cells: int, num_pucks: int, failure_probability: float = 0.0) -> None:
    num_cells = check_int("num_cells", num_cells, 2)
    # One puck would be a goal at the start; more pucks than cells cannot start apart.
    check_int("num_pucks", num_pucks, 2, num_cells**2)
    check_probability("failure_probability", failure_probability)


def _is_goal(counts: np.ndarray, num_pucks: int) -> bool:
    return bool(counts.max() == num_pucks)


def _transition(counts: np.ndarray, hand: int, action: int) -> tuple[np.ndarray, int]:
    """Next (counts, hand) of one action; ``counts`` is not modified."""
    counts = counts.copy()
    if hand == 0:
        if counts[action] == 0:
            return counts, hand  # nothing to pick: no-op
        counts[action] -= 1
        return counts, 1
    counts[action] += 1
    return counts, 0


# Grids with more start placements than this draw a start with ``choice`` instead of by one
# lookup in a table of all of them.
_MAX_STARTS = 20_000


class _Grid(LazyTransitionTable[tuple[int, ...]]):
    """The states of one ``(num_cells, num_pucks)`` grid met so far, and their transitions.

    One instance per grid is shared by every env of that grid (:func:`_grid`), so that stepping
    is table lookups. A state is its observation as a tuple (counts, then hand); it gets an
    index, a read-only observation and its goal flag when first met, and its row of next states
    (and its successful-action mask) when first left. Tables grow lazily because the number of
    states, ``C(n+k-1, k) + C(n+k-2, k-1)`` for ``k`` pucks on ``n`` cells, explodes with the
    parameters; the paper's grid has 152.
    """

    def __init__(self, num_cells: int, num_pucks: int) -> None:
        super().__init__()
        self.num_cells = num_cells
        self.num_pucks = num_pucks
        self.num_grid = num_cells**2
        self.goal: list[bool] = []
        self.observations: list[np.ndarray] = []
        # Every start (pucks on distinct cells, hand empty), in lexicographic order of the cells.
        self.starts: list[int] | None = None
        if comb(self.num_grid, num_pucks) <= _MAX_STARTS:
            self.starts = []
            for cells in combinations(range(self.num_grid), num_pucks):
                state = [0] * (self.num_grid + 1)
                for cell in cells:
                    state[cell] = 1
                self.starts.append(self.add(tuple(state)))

    def __reduce__(self) -> tuple:
        # Copies and pickles resolve to the shared table of the receiving process.
        return _grid, (self.num_cells, self.num_pucks)

    def _register(self, state: tuple[int, ...]) -> None:
        self.goal.append(max(state[:-1]) == self.num_pucks)
        self.observations.append(read_only(np.array(state, dtype=np.int64)))

    def successors(self, state: tuple[int, ...]) -> list[tuple[int, ...]]:
        counts, hand = np.array(state[:-1], dtype=np.int64), state[-1]
        rows = []
        for action in range(self.num_grid):
            next_counts, next_hand = _transition(counts, hand, action)
            rows.append((*next_counts.tolist(), next_hand))
        return rows


@functools.lru_cache(maxsize=None)
def _grid(num_cells: int, num_pucks: int) -> _Grid:
    return _Grid(num_cells, num_pucks)


class GridPucksEnv(TableWorldEnv):
    """Stack all pucks on one cell of a grid (Figure 1 of the paper).

    :param num_cells: grid side; the grid has ``num_cells**2`` cells and as many actions.
    :param num_pucks: number of pucks (at least 2); the goal is a stack of all of them.
    :param failure_probability: probability that an action fails and is a no-op (as in blocks
        world; 0, the paper's setting, by default).
    :param max_steps: the episode is truncated after this many steps.
    :param render_mode: ``None`` or ``"rgb_array"`` (a ``(28*num_cells, 28*num_cells, 3)``
        uint8 picture: one grey disc per non-empty cell, darker when higher, with one white
        mark per puck in the stack (up to 5); a green frame when the hand is empty, an orange
        one when it holds a puck).

    ``info`` of a step: ``{"is_success": bool}``, whether the step reached the goal.

    Observation: ``Box(0, num_pucks, (num_cells**2 + 1,), int64)``, the puck count of every
    cell in row-major order, then the hand (0 empty, 1 holding). Action: ``Discrete(num_cells**2)``,
    cell ``(row, col) = divmod(a, num_cells)``, pick or place according to the hand.

    Start: the pucks on distinct uniformly random cells, hand empty (never a goal, since at
    least 2 pucks are apart): one draw picks one of the ``C(num_cells**2, num_pucks)``
    placements (up to 20 000 of them; ``choice`` without replacement beyond).
    ``reset(options={"state": obs})`` (alias ``"observation"``) starts from a given
    observation-format state instead: a non-goal array of ``num_cells**2`` non-negative counts
    and a hand in {0, 1} that together hold ``num_pucks``.

    Steps are lookups in tables shared by every env of the same grid and filled on first use;
    each observation returned is a fresh copy of a cached one (Gymnasium's ``check_env``
    requires calls not to share observation objects).
    """

    def __init__(
        self,
        num_cells: int = 4,
        num_pucks: int = 2,
        max_steps: int = 20,
        render_mode: str | None = None,
        failure_probability: float = 0.0,
    ) -> None:
        _validate(num_cells, num_pucks, failure_probability)
        self.num_cells = int(num_cells)
        self.num_pucks = int(num_pucks)
        self.num_grid = self.num_cells**2
        self.observation_space = spaces.Box(0, self.num_pucks, (self.num_grid + 1,), np.int64)
        self._grid = _grid(self.num_cells, self.num_pucks)
        self._init_world(self._grid, self.num_grid, failure_probability, max_steps, render_mode)
        self._bind_tables()
        # A placeholder until the first reset: pucks on the first cells.
        self._state = self._grid.add((1,) * self.num_pucks + (0,) * (self.num_grid - self.num_pucks + 1))

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        state = options.get("state", options.get("observation")) if options else None
        if state is not None:
            counts, hand = self._parse_state(state)
            self._state = self._grid.add((*counts.tolist(), hand))
        elif self._starts is not None:
            self._state = self._starts[self.np_random.integers(len(self._starts))]
        else:
            cells = self.np_random.choice(self.num_grid, size=self.num_pucks, replace=False)
            counts = np.zeros(self.num_grid, dtype=np.int64)
            counts[cells] = 1
            self._state = self._grid.add((*counts.tolist(), 0))
        self._elapsed = 0
        return self._observations[self._state].copy(), {}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict]:
        state = self._advance(action)
        terminated = self._goal[state]
        reward = GOAL_REWARD if terminated else 0.0
        return (
            self._observations[state].copy(),
            reward,
            terminated,
            self._elapsed >= self.max_steps,
            {"is_success": terminated},
        )

    def _render(self) -> np.ndarray:
        state = self._grid.states[self._state]
        return render_grid(np.array(state[:-1], dtype=np.int64), state[-1], self.num_cells, self.num_pucks)

    # ------------------------------------------------------------------ helpers
    def exact_model(self) -> ExactModel:
        """The exact model of this env's MDP (see :func:`grid_pucks_exact_model`)."""
        return grid_pucks_exact_model(self.num_cells, self.num_pucks, self.failure_probability)

    # The grid's growing tables, bound to the env so that a step does no attribute chasing.
    # Copies and pickles leave them out and bind those of the shared grid again.
    _TABLE_VIEWS = ("_next", "_goal", "_observations", "_starts")

    def _bind_tables(self) -> None:
        self._next = self._grid.next
        self._goal = self._grid.goal
        self._observations = self._grid.observations
        self._starts = self._grid.starts

    def _parse_state(self, state: Any) -> tuple[np.ndarray, int]:
        arr = np.asarray(state)
        if arr.shape != (self.num_grid + 1,) or not np.all(arr == np.round(arr)):
            raise ValueError(
                f"options['state'] must be {self.num_grid + 1} integers (counts, then hand), got {state!r}"
            )
        arr = arr.astype(np.int64)
        counts, hand = arr[:-1].copy(), int(arr[-1])
        if hand not in (0, 1) or counts.min() < 0 or counts.sum() + hand != self.num_pucks:
            raise ValueError(
                f"options['state'] must hold non-negative counts and a hand in {{0, 1}} summing to "
                f"num_pucks = {self.num_pucks}, got {state!r}"
            )
        if _is_goal(counts, self.num_pucks):
            raise ValueError(f"options['state'] is a goal state (the episode would be over): {state!r}")
        return counts, hand


def render_grid(counts: np.ndarray, hand: int, num_cells: int, num_pucks: int) -> np.ndarray:
    """An RGB picture of a grid pucks state (see :class:`GridPucksEnv`)."""
    size = num_cells * CELL_PIXELS
    image = np.empty((size, size, 3), dtype=np.uint8)
    image[:] = _BACKGROUND
    yy, xx = np.mgrid[0:CELL_PIXELS, 0:CELL_PIXELS]
    centre = (CELL_PIXELS - 1) / 2
    disc = (yy - centre) ** 2 + (xx - centre) ** 2 < (0.4 * CELL_PIXELS) ** 2
    for cell, height in enumerate(np.asarray(counts)):
        if height == 0:
            continue
        row, col = divmod(cell, num_cells)
        tile = image[row * CELL_PIXELS : (row + 1) * CELL_PIXELS, col * CELL_PIXELS : (col + 1) * CELL_PIXELS]
        shade = int(200 - 150 * height / num_pucks)  # higher stacks are darker
        tile[disc] = shade
        # One 3x3 white mark per puck (at most 5, which is what fits), in a row across the disc.
        marks = min(int(height), 5)
        width = 4 * marks - 1
        start = int(round(centre - width / 2)) + 1
        for k in range(marks):
            x0 = start + 4 * k
            tile[int(centre) - 1 : int(centre) + 2, x0 : x0 + 3] = _MARKER
    for k in range(num_cells + 1):
        edge = min(k * CELL_PIXELS, size - 1)
        image[edge, :] = _GRID_LINE
        image[:, edge] = _GRID_LINE
    frame = _HAND_FULL if hand else _HAND_EMPTY
    image[:2, :], image[-2:, :], image[:, :2], image[:, -2:] = frame, frame, frame, frame
    return image


def grid_pucks_exact_model(num_cells: int = 4, num_pucks: int = 2, failure_probability: float = 0.0) -> ExactModel:
    """Every reachable state of the grid pucks MDP with the next state and reward of every action.

    States are found by breadth-first search from every start state (pucks on distinct cells,
    hand empty); their ``observations`` are exactly what :class:`GridPucksEnv` emits, so
    ``model.state_index(obs)`` works on env observations. Goal states (a stack of all pucks)
    are terminal, with rows of -1 and reward 0. The reward of an action is 10 when it enters
    a goal state, else 0. ``start_states`` are all the start states, in index order.

    With ``k`` pucks on ``n = num_cells**2`` cells every placement of the pucks is reachable:
    ``C(n+k-1, k)`` with the hand empty plus ``C(n+k-2, k-1)`` holding one (152 for 4x4, 2 pucks).

    With ``failure_probability > 0`` the model is stochastic: every action fails with that
    probability, leaving the state unchanged with reward 0 (a no-op keeps one outcome).
    """
    _validate(num_cells, num_pucks, failure_probability)
    num_grid = num_cells**2
    starts: list[np.ndarray] = []
    # Lexicographic combinations give a reproducible state order.
    for cells in combinations(range(num_grid), num_pucks):
        obs = np.zeros(num_grid + 1, dtype=np.int64)
        obs[list(cells)] = 1
        starts.append(obs)

    index: dict[bytes, int] = {}
    observations: list[np.ndarray] = []

    def add(obs: np.ndarray) -> int:
        key = obs.tobytes()
        if key not in index:
            index[key] = len(observations)
            observations.append(obs)
            queue.append(index[key])
        return index[key]

    queue: deque[int] = deque()
    start_states = [add(obs) for obs in starts]
    rows: dict[int, tuple[list[int], list[float]]] = {}
    while queue:
        s = queue.popleft()
        obs = observations[s]
        counts, hand = obs[:-1], int(obs[-1])
        if _is_goal(counts, num_pucks):
            continue
        nexts, rewards = [], []
        for action in range(num_grid):
            c2, h2 = _transition(counts, hand, action)
            nexts.append(add(np.append(c2, h2).astype(np.int64)))
            rewards.append(GOAL_REWARD if _is_goal(c2, num_pucks) else 0.0)
        rows[s] = (nexts, rewards)

    num_states = len(observations)
    next_state = np.full((num_states, num_grid), -1, dtype=np.int64)
    reward = np.zeros((num_states, num_grid))
    terminal = np.zeros(num_states, dtype=bool)
    for s in range(num_states):
        if s in rows:
            next_state[s], reward[s] = rows[s]
        else:
            terminal[s] = True
    model = ExactModel(
        observations=np.stack(observations),
        next_state=next_state,
        reward=reward,
        terminal=terminal,
        start_states=np.array(start_states, dtype=np.int64),
    )
    model = with_failures(model, float(failure_probability), 0.0)
    return model.restricted(model.reachable()) if failure_probability == 1 else model
