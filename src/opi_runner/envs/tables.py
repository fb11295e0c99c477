"""Lazily grown transition tables shared by the small discrete worlds (blocks world, grid pucks).

Stepping such a world is then a table lookup: a state gets an index (and whatever a subclass
derives from it) when first met, and its row of next states and its successful-action mask when
first left. Tables grow lazily because the number of states explodes with the world's
parameters; for the paper's worlds they are complete after an episode or two.
"""

from __future__ import annotations

import threading
from collections.abc import Hashable
from typing import Generic, TypeVar

import numpy as np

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
