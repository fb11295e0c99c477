"""Lazily grown transition tables shared by the small discrete worlds (blocks world, grid pucks),
and :class:`TableWorldEnv`, the env scaffolding both worlds share.

Stepping such a world is then a table lookup: a state gets an index (and whatever a subclass
derives from it) when first met, and its row of next states and its successful-action mask when
first left. Tables grow lazily because the number of states explodes with the world's
parameters; for the paper's worlds they are complete after an episode or two.
"""

from __future__ import annotations

import threading
from collections.abc import Hashable
from typing import Any, Generic, TypeVar

import gymnasium as gym
import numpy as np

from opi_runner.arguments import check_int, check_probability

State = TypeVar("State", bound=Hashable)


def read_only(array: np.ndarray) -> np.ndarray:
    """Mark ``array`` read-only (shared table entries must never be mutated) and return it."""
    array.flags.writeable = False
    return array


class LazyTransitionTable(Generic[State]):
    """States met so far, the next state of every action and the actions that change the state.

    Subclasses implement :meth:`successors` and may extend :meth:`_register` to store per-state
    data. Growth is guarded by a lock; lookups of complete entries need none, since an index is
    published only after everything else about its state.
    """

    def __init__(self) -> None:
        self.states: list[State] = []
        self.index: dict[State, int] = {}
        self.next: list[list[int] | None] = []
        self.masks: list[np.ndarray | None] = []
        self._lock = threading.RLock()

    def successors(self, state: State) -> list[State]:
        """The next state of every action from ``state`` (in action order)."""
        raise NotImplementedError

    def _register(self, state: State) -> None:
        """Store what a subclass derives from a new state (called under the lock)."""

    def add(self, state: State) -> int:
        """Index of a state, registering it when new."""
        s = self.index.get(state)
        if s is not None:
            return s
        with self._lock:
            s = self.index.get(state)
            if s is None:
                self._register(state)
                self.states.append(state)
                self.next.append(None)
                self.masks.append(None)
                s = len(self.states) - 1
                self.index[state] = s  # last: a reader that finds the index finds the rest
            return s

    def expand(self, s: int) -> list[int]:
        """The next state's index for every action from state ``s``."""
        with self._lock:
            row = self.next[s]
            if row is None:
                row = [self.add(nxt) for nxt in self.successors(self.states[s])]
                self.masks[s] = read_only(np.array([nxt != s for nxt in row]))
                self.next[s] = row
            return row

    def mask(self, s: int) -> np.ndarray:
        """Read-only bool per action: the actions that change state ``s``."""
        mask = self.masks[s]
        if mask is None:
            self.expand(s)
            mask = self.masks[s]
        return mask


class SharedTableViews:
    """Env mixin: attributes that view a process-wide shared table (named in ``_TABLE_VIEWS``)
    are left out of pickles and copies and re-bound by ``_bind_tables`` after, so a copy steps
    on the receiving process's shared table."""

    _TABLE_VIEWS: tuple[str, ...] = ()

    def _bind_tables(self) -> None:
        raise NotImplementedError

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        for name in self._TABLE_VIEWS:
            state.pop(name, None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._bind_tables()


class TableWorldEnv(SharedTableViews, gym.Env):
    """What blocks world and grid pucks share: render-mode and argument checks, action parsing,
    stepping through a shared :class:`LazyTransitionTable` with optional action failures (a
    failed action is a no-op, after Wolfe & Barto), ``render`` and the successful-action mask.

    A subclass calls :meth:`_init_world`, binds ``_next`` (the table's ``next`` list) in its
    ``_bind_tables`` and implements ``_render``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def _init_world(
        self,
        table: LazyTransitionTable,
        num_actions: int,
        failure_probability: float,
        max_steps: int,
        render_mode: str | None,
    ) -> None:
        self.failure_probability = check_probability("failure_probability", failure_probability)
        self.max_steps = check_int("max_steps", max_steps, 1)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.render_mode = render_mode
        self.action_space = gym.spaces.Discrete(num_actions)
        self._num_actions = int(num_actions)
        self._table = table
        self._fails = self.failure_probability > 0
        self._elapsed = 0

    def _advance(self, action: Any) -> int:
        """Apply ``action`` to the current state (unless it fails) and count the step; returns the new state."""
        if action.__class__ is not int or not 0 <= action < self._num_actions:
            action = self._action_index(action)
        # Draw only when failures are on, so that p = 0 leaves the random stream untouched.
        if not (self._fails and self.np_random.random() < self.failure_probability):
            row = self._next[self._state]
            if row is None:
                row = self._table.expand(self._state)
            self._state = row[action]
        self._elapsed += 1
        return self._state

    def _action_index(self, action: Any) -> int:
        """``action`` as an int, or ValueError (the slow path of ``step``)."""
        if isinstance(action, np.integer) and 0 <= action < self._num_actions:
            return int(action)
        if self.action_space.contains(action):
            return int(action)
        raise ValueError(f"action must be an integer in [0, {self._num_actions}), got {action!r}")

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return self._render()

    def _render(self) -> np.ndarray:
        raise NotImplementedError

    def successful_action_mask(self) -> np.ndarray:
        """``(num_actions,)`` bool: the actions that change the current state (ignoring failures).

        The array is a shared read-only table row: copy it before modifying it.
        """
        return self._table.mask(self._state)
