"""The discrete blocks world of Section 5.2 of the paper (SPEC 1.3), its features and exact model.

``num_blocks`` blocks sit in stacks on ``num_positions`` positions. Action ``a`` moves the
top block of position ``a // num_positions`` onto the top of position ``a % num_positions``;
``from == to`` or an empty source is a no-op that still costs a step. Block 0 is the focus
block; a task is a goal ``(goal_position, goal_height)`` for it (4 x 3 = 12 tasks for the
paper's 3 blocks on 4 positions), height 0 being the ground.

Rewards follow the paper: -1 for every step that does not reach the goal and exactly +100
(not 99) for the step that does, which also terminates the episode. The episode is truncated
after ``max_steps`` steps (TimeLimit semantics: ``truncated`` is also set when the last
allowed step reaches the goal).

The observation is the paper's feature vector (``Box(0, 1, (F,), float32)``):

* one-hot focus position (``num_positions``),
* one-hot focus height (``num_blocks``),
* the position x height occupancy grid, entry ``p * num_blocks + h`` (``num_positions * num_blocks``),
* when ``num_distractor_colors > 0``: a one-hot colour of every block, block 0 first
  (``num_blocks * num_distractor_colors``). Colours are re-drawn at each reset and never
  change within an episode; they are irrelevant to the task, which is their point.

The non-focus blocks are indistinguishable in these features, so for 3 blocks on 4 positions
there are ``4 * 5 * 6 / 2 = 60`` observed configurations. SPEC 1.3 calls them "60 non-terminal
states", but that count includes the goal configurations. Per task, 10 (goal height 0), 4
(height 1) or 1 (height 2) configurations put the focus block at the goal, leaving 50, 56 or
59 non-terminal states (all of them start states). Only the goal configurations with the
focus block on top of its stack can be entered (the episode ends there, so nothing is ever
put on it): 6, 3 or 1 of them. The exact model therefore has 56, 59 or 60 states.
"""

from __future__ import annotations

import colorsys
import functools
import itertools
import math
from collections import deque
from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces

from opi_runner.arguments import check_int, check_probability
from opi_runner.envs.exact_model import ExactModel, with_failures
from opi_runner.envs.tables import LazyTransitionTable, TableWorldEnv, read_only

STEP_REWARD = -1.0
GOAL_REWARD = 100.0
FOCUS_BLOCK = 0
CELL_PIXELS = 28

Stacks = tuple[tuple[int, ...], ...]  # one bottom-to-top tuple of block ids per position

_BACKGROUND = np.array([235, 235, 235], dtype=np.uint8)
_GROUND = np.array([120, 90, 60], dtype=np.uint8)
_GOAL = np.array([40, 170, 40], dtype=np.uint8)
_FOCUS = np.array([210, 40, 40], dtype=np.uint8)
_OTHER = np.array([140, 140, 140], dtype=np.uint8)
_BORDER = np.array([0, 0, 0], dtype=np.uint8)


def _validate(
    goal_position: Any,
    goal_height: Any,
    num_blocks: Any,
    num_positions: Any,
    num_distractor_colors: Any = 0,
    failure_probability: Any = 0.0,
    max_steps: Any = 1,
) -> None:
    # A second position is needed for a start that is not the goal.
    num_positions = check_int("num_positions", num_positions, 2)
    num_blocks = check_int("num_blocks", num_blocks, 1)
    check_int("goal_position", goal_position, 0, num_positions - 1)
    check_int("goal_height", goal_height, 0, num_blocks - 1)
    check_int("num_distractor_colors", num_distractor_colors, 0)
    check_int("max_steps", max_steps, 1)
    check_probability("failure_probability", failure_probability)


def blocks_world_features(
    stacks: Sequence[Sequence[int]],
    num_blocks: int,
    colors: Sequence[int] | None = None,
    num_colors: int = 0,
) -> np.ndarray:
    """The observation (paper features) of a configuration; see the module docstring.

    :param stacks: one bottom-to-top sequence of block ids per position.
    :param num_blocks: blocks in the world (the height range).
    :param colors: the colour of every block, only when ``num_colors > 0``.
    :param num_colors: number of distractor colours (0: no colour features).
    """
    num_positions = len(stacks)
    focus_pos = np.zeros(num_positions, dtype=np.float32)
    focus_height = np.zeros(num_blocks, dtype=np.float32)
    occupancy = np.zeros((num_positions, num_blocks), dtype=np.float32)
    for p, stack in enumerate(stacks):
        occupancy[p, : len(stack)] = 1.0
        for h, block in enumerate(stack):
            if block == FOCUS_BLOCK:
                focus_pos[p], focus_height[h] = 1.0, 1.0
    parts = [focus_pos, focus_height, occupancy.ravel()]
    if num_colors > 0:
        color_hot = np.zeros((num_blocks, num_colors), dtype=np.float32)
        color_hot[np.arange(num_blocks), np.asarray(colors, dtype=np.int64)] = 1.0
        parts.append(color_hot.ravel())
    return np.concatenate(parts)


def _move(stacks: Stacks, action: int, num_positions: int, num_blocks: int) -> Stacks:
    """Configuration after ``action`` (unchanged for a no-op)."""
    src, dst = divmod(action, num_positions)
    if src == dst or not stacks[src] or len(stacks[dst]) >= num_blocks:
        return stacks
    out = list(stacks)
    out[dst] = stacks[dst] + (stacks[src][-1],)
    out[src] = stacks[src][:-1]
    return tuple(out)


def _focus_at(stacks: Stacks) -> tuple[int, int]:
    for p, stack in enumerate(stacks):
        if FOCUS_BLOCK in stack:
            return p, stack.index(FOCUS_BLOCK)
    raise AssertionError("no focus block")  # unreachable for a validated configuration


def _parse_stacks(state: Any, num_blocks: int, num_positions: int) -> Stacks:
    try:
        stacks = tuple(tuple(int(b) for b in stack) for stack in state)
    except (TypeError, ValueError):
        stacks = ()
    if len(stacks) != num_positions or sorted(b for s in stacks for b in s) != list(range(num_blocks)):
        raise ValueError(
            f"options['state'] must be {num_positions} bottom-to-top lists of block ids holding each of "
            f"0..{num_blocks - 1} exactly once, got {state!r}"
        )
    return stacks


# A start (or a colour assignment) is one draw from a table of all equally likely outcomes
# when there are at most this many; beyond, it is drawn block by block as the rules say.
_MAX_DRAW_TABLE = 20_000


class _World(LazyTransitionTable[Stacks]):
    """The labelled configurations of one ``(num_blocks, num_positions)`` world met so far, and their moves.

    One instance per world size is shared by every env of that size (:func:`_world`), so that
    stepping is table lookups: a configuration gets an index, its features and its focus cell
    when first met, and its row of next configurations (and its successful-action mask) when
    first left. Tables grow lazily because the number of configurations, ``num_blocks! *
    C(num_blocks + num_positions - 1, num_positions - 1)``, explodes with the parameters; for
    the paper's world (120 labelled configurations) they are complete after the first reset.
    Nothing in a table depends on the goal, so every task of a world shares it.
    """

    def __init__(self, num_blocks: int, num_positions: int) -> None:
        super().__init__()
        self.num_blocks = num_blocks
        self.num_positions = num_positions
        self.configs = self.states  # the labelled configurations, by index
        self.focus: list[int] = []  # focus_position * num_blocks + focus_height
        self.features: list[np.ndarray] = []  # read-only features without colours
        self._observations: dict[tuple[int, tuple[int, ...]], dict[int, np.ndarray]] = {}
        self._starts: dict[int, list[int] | None] = {}

    def __reduce__(self) -> tuple:
        # Copies and pickles resolve to the shared table of the receiving process.
        return _world, (self.num_blocks, self.num_positions)

    def _register(self, stacks: Stacks) -> None:
        p, h = _focus_at(stacks)
        self.focus.append(p * self.num_blocks + h)
        self.features.append(read_only(blocks_world_features(stacks, self.num_blocks)))

    def successors(self, stacks: Stacks) -> list[Stacks]:
        P, N = self.num_positions, self.num_blocks
        return [_move(stacks, a, P, N) for a in range(P * P)]

    def observations(self, num_colors: int, colors: tuple[int, ...] = ()) -> dict[int, np.ndarray]:
        """The read-only observations met so far under one colour assignment, by configuration."""
        table = self._observations.get((num_colors, colors))
        if table is None:
            with self._lock:
                table = self._observations.setdefault((num_colors, colors), {})
        return table

    def starts(self, goal_focus: int) -> list[int] | None:
        """Start configurations for a goal (as a focus code), one per equally likely
        (drop order, positions) outcome that is not a goal; None for too many outcomes."""
        with self._lock:
            if goal_focus not in self._starts:
                N, P = self.num_blocks, self.num_positions
                table: list[int] | None = None
                if math.factorial(N) * P**N <= _MAX_DRAW_TABLE:
                    table = []
                    for order in itertools.permutations(range(N)):
                        for positions in itertools.product(range(P), repeat=N):
                            stacks: list[tuple[int, ...]] = [() for _ in range(P)]
                            for block, p in zip(order, positions):
                                stacks[p] = stacks[p] + (block,)
                            s = self.add(tuple(stacks))
                            if self.focus[s] != goal_focus:
                                table.append(s)
                self._starts[goal_focus] = table
            return self._starts[goal_focus]


@functools.lru_cache(maxsize=None)
def _color_assignments(num_colors: int, num_blocks: int) -> list[tuple[int, ...]] | None:
    """Every colour assignment (one colour per block), so that one draw picks one; None for too many."""
    if num_colors**num_blocks > _MAX_DRAW_TABLE:
        return None
    return list(itertools.product(range(num_colors), repeat=num_blocks))


@functools.lru_cache(maxsize=None)
def _world(num_blocks: int, num_positions: int) -> _World:
    return _World(num_blocks, num_positions)


class BlocksWorldEnv(TableWorldEnv):
    """Move the focus block (block 0) to a goal position and height (Section 5.2 of the paper).

    :param goal_position: goal position of the focus block, in ``[0, num_positions)``.
    :param goal_height: goal height of the focus block, in ``[0, num_blocks)`` (0 = ground).
    :param num_blocks: number of blocks (paper: 3); a stack holds at most all of them.
    :param num_positions: number of positions (paper: 4); ``num_positions**2`` actions.
    :param num_distractor_colors: colours drawn per block at reset and appended to the
        features (reference: 4); 0 for none.
    :param failure_probability: probability that an action fails and is a no-op (Wolfe et
        al.: 0.2; the paper: 0, since OPI assumes determinism).
    :param max_steps: the episode is truncated after this many steps.
    :param render_mode: ``None`` or ``"rgb_array"``: one column per position with the goal
        cell framed in green, the focus block red (its distractor colour when colours are on)
        with a black border, other blocks grey (or their colour).

    Start: every block, in a uniformly random order, is dropped on a uniformly random
    position. Unlike the reference, a start that already meets the goal is re-drawn. The
    drop order is random so that every non-goal configuration can be a start state (SPEC
    1.3 does not fix it). For small worlds (at most 20 000 (order, positions) outcomes, the
    paper's has 384) one draw picks one of the equally likely non-goal outcomes, which is
    the same distribution.

    ``reset(options=...)`` can start from a given state instead, for evaluation from every
    start state: ``{"state": stacks}``, one bottom-to-top list of block ids per position
    (e.g. ``[[1, 0], [], [2], []]`` puts the focus block on block 1 at position 0), with an
    optional ``"colors"`` (one colour per block) when colours are on; or
    ``{"observation": obs}``, a feature vector as the env emits it (non-focus blocks are then
    numbered 1, 2, ... by position, bottom to top; colours are read from it). A goal state is
    refused with ValueError.

    ``info`` of a step: ``{"is_success": bool}``, whether the step reached the goal.

    Steps are lookups in tables shared by every env of the same world size and filled on
    first use; each observation returned is a fresh copy of a cached one (Gymnasium's
    ``check_env`` requires calls not to share observation objects).
    """

    def __init__(
        self,
        goal_position: int = 0,
        goal_height: int = 0,
        num_blocks: int = 3,
        num_positions: int = 4,
        num_distractor_colors: int = 0,
        failure_probability: float = 0.0,
        max_steps: int = 20,
        render_mode: str | None = None,
    ) -> None:
        _validate(
            goal_position, goal_height, num_blocks, num_positions, num_distractor_colors, failure_probability, max_steps
        )
        self.goal_position = int(goal_position)
        self.goal_height = int(goal_height)
        self.num_blocks = int(num_blocks)
        self.num_positions = int(num_positions)
        self.num_distractor_colors = int(num_distractor_colors)
        self.num_features = feature_size(self.num_blocks, self.num_positions, self.num_distractor_colors)
        self.observation_space = spaces.Box(0.0, 1.0, (self.num_features,), np.float32)
        self._world = _world(self.num_blocks, self.num_positions)
        self._init_world(self._world, self.num_positions**2, failure_probability, max_steps, render_mode)
        self._goal_focus = self.goal_position * self.num_blocks + self.goal_height
        self._state = self._world.add(self._empty_start())
        self._colors: tuple[int, ...] | None = None
        self._bind_tables()

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        colors = None
        if options and ("observation" in options or "state" in options):
            if "observation" in options:
                stacks, colors = self._decode(options["observation"])
            else:
                stacks = _parse_stacks(options["state"], self.num_blocks, self.num_positions)
                if options.get("colors") is not None:
                    colors = self._parse_colors(options["colors"])
            if _focus_at(stacks) == (self.goal_position, self.goal_height):
                raise ValueError(
                    f"options: the given state already meets the goal (the episode would be over): {options!r}"
                )
            state = self._world.add(stacks)
        else:
            state = self._random_start()
        if self.num_distractor_colors > 0:
            if colors is None:
                colors = self._random_colors()
            self._observations = self._world.observations(self.num_distractor_colors, colors)
        self._state, self._colors = state, colors
        self._elapsed = 0
        obs = self._observations.get(state)
        if obs is None:
            obs = self._observation(state)
        return obs.copy(), {}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict]:
        state = self._advance(action)
        terminated = self._focus[state] == self._goal_focus
        obs = self._observations.get(state)
        if obs is None:
            obs = self._observation(state)
        reward = GOAL_REWARD if terminated else STEP_REWARD
        return obs.copy(), reward, terminated, self._elapsed >= self.max_steps, {"is_success": terminated}

    # ------------------------------------------------------------------ helpers
    @property
    def stacks(self) -> Stacks:
        """The current configuration: one bottom-to-top tuple of block ids per position."""
        return self._world.configs[self._state]

    def exact_model(self) -> ExactModel:
        """The exact model of this env's task (see :func:`blocks_world_exact_model`)."""
        return blocks_world_exact_model(
            self.goal_position,
            self.goal_height,
            self.num_blocks,
            self.num_positions,
            num_distractor_colors=self.num_distractor_colors,
            failure_probability=self.failure_probability,
        )

    # The world's growing tables, bound to the env so that a step does no attribute chasing.
    # Copies and pickles leave them out and bind those of the shared world again.
    _TABLE_VIEWS = ("_next", "_focus", "_starts", "_color_assignments", "_observations")

    def _bind_tables(self) -> None:
        self._next = self._world.next
        self._focus = self._world.focus
        self._starts = self._world.starts(self._goal_focus)
        self._color_assignments = (
            _color_assignments(self.num_distractor_colors, self.num_blocks) if self.num_distractor_colors > 0 else None
        )
        if self._colors is None:
            self._observations = self._world.observations(0)
        else:
            self._observations = self._world.observations(self.num_distractor_colors, self._colors)

    def _empty_start(self) -> Stacks:
        # A placeholder state until the first reset: every block on position 0.
        return (tuple(range(self.num_blocks)),) + tuple(() for _ in range(self.num_positions - 1))

    def _random_start(self) -> int:
        if self._starts is not None:
            return self._starts[self.np_random.integers(len(self._starts))]
        while True:
            stacks: list[tuple[int, ...]] = [() for _ in range(self.num_positions)]
            for block in self.np_random.permutation(self.num_blocks):
                p = int(self.np_random.integers(self.num_positions))
                stacks[p] = stacks[p] + (int(block),)
            state = self._world.add(tuple(stacks))
            if self._focus[state] != self._goal_focus:
                return state

    def _random_colors(self) -> tuple[int, ...]:
        if self._color_assignments is not None:
            return self._color_assignments[self.np_random.integers(len(self._color_assignments))]
        return tuple(self.np_random.integers(self.num_distractor_colors, size=self.num_blocks).tolist())

    def _observation(self, state: int) -> np.ndarray:
        """The read-only observation of ``state`` under the current colours, cached on first use."""
        obs = self._world.features[state]
        if self.num_distractor_colors > 0:
            hot = np.zeros((self.num_blocks, self.num_distractor_colors), dtype=np.float32)
            hot[np.arange(self.num_blocks), self._colors] = 1.0
            obs = read_only(np.concatenate((obs, hot.ravel())))
        self._observations[state] = obs
        return obs

    def _parse_colors(self, colors: Any) -> tuple[int, ...]:
        arr = np.asarray(colors)
        if (
            self.num_distractor_colors == 0
            or arr.shape != (self.num_blocks,)
            or not np.issubdtype(arr.dtype, np.integer)
            or arr.min() < 0
            or arr.max() >= self.num_distractor_colors
        ):
            raise ValueError(
                f"options['colors'] must be {self.num_blocks} integers in [0, num_distractor_colors = "
                f"{self.num_distractor_colors}) (and colours must be on), got {colors!r}"
            )
        return tuple(arr.tolist())

    def _decode(self, observation: Any) -> tuple[Stacks, tuple[int, ...] | None]:
        """A configuration (and colours) that emits ``observation``; ValueError if none does."""
        obs = np.asarray(observation, dtype=np.float32)
        P, N, C = self.num_positions, self.num_blocks, self.num_distractor_colors
        if obs.shape != (self.num_features,) or not np.all((obs == 0) | (obs == 1)):
            raise ValueError(
                f"options['observation'] must be a 0/1 vector of length {self.num_features}, got {observation!r}"
            )
        grid = obs[P + N : P + N + P * N].reshape(P, N)
        heights = grid.sum(axis=1).astype(int)
        focus_p, focus_h = np.flatnonzero(obs[:P]), np.flatnonzero(obs[P : P + N])
        colors = None
        if C > 0:
            hot = obs[P + N + P * N :].reshape(N, C)
            if np.all(hot.sum(axis=1) == 1):
                colors = tuple(hot.argmax(axis=1).tolist())
        valid = (
            len(focus_p) == 1
            and len(focus_h) == 1
            and heights.sum() == N
            and all(np.all(grid[p, : heights[p]] == 1) for p in range(P))  # stacks have no gaps
            and focus_h[0] < heights[focus_p[0]]
            and (C == 0 or colors is not None)
        )
        if not valid:
            raise ValueError(f"options['observation'] is not the features of any configuration: {observation!r}")
        others = iter(range(1, N))
        stacks = tuple(
            tuple(FOCUS_BLOCK if (p, h) == (focus_p[0], focus_h[0]) else next(others) for h in range(heights[p]))
            for p in range(P)
        )
        return stacks, colors

    def _render(self) -> np.ndarray:
        P, N = self.num_positions, self.num_blocks
        height, width = N * CELL_PIXELS + 4, P * CELL_PIXELS
        image = np.empty((height, width, 3), dtype=np.uint8)
        image[:] = _BACKGROUND
        image[-4:] = _GROUND
        palette = _palette(self.num_distractor_colors)

        def cell(p: int, h: int) -> tuple[slice, slice]:
            top = height - 4 - (h + 1) * CELL_PIXELS
            return slice(top, top + CELL_PIXELS), slice(p * CELL_PIXELS, (p + 1) * CELL_PIXELS)

        ys, xs = cell(self.goal_position, self.goal_height)
        image[ys, xs] = _GOAL  # a green frame around the goal cell, whatever fills it
        image[ys, xs][3:-3, 3:-3] = _BACKGROUND
        for p, stack in enumerate(self.stacks):
            for h, block in enumerate(stack):
                ys, xs = cell(p, h)
                tile = image[ys, xs]
                if self._colors is not None:
                    fill = palette[self._colors[block]]
                else:
                    fill = _FOCUS if block == FOCUS_BLOCK else _OTHER
                if block == FOCUS_BLOCK:
                    tile[3:-3, 3:-3] = _BORDER
                    tile[6:-6, 6:-6] = fill
                else:
                    tile[3:-3, 3:-3] = fill
        return image


def _palette(num_colors: int) -> np.ndarray:
    """``num_colors`` distinguishable RGB colours (evenly spaced hues)."""
    if num_colors == 0:
        return np.zeros((0, 3), dtype=np.uint8)
    return np.array(
        [[int(255 * c) for c in colorsys.hsv_to_rgb(k / num_colors, 0.6, 0.9)] for k in range(num_colors)],
        dtype=np.uint8,
    )


def feature_size(num_blocks: int, num_positions: int, num_distractor_colors: int = 0) -> int:
    """Length ``F`` of the blocks world observation."""
    return num_positions + num_blocks + num_positions * num_blocks + num_blocks * num_distractor_colors


def blocks_world_exact_model(
    goal_position: int,
    goal_height: int,
    num_blocks: int = 3,
    num_positions: int = 4,
    *,
    num_distractor_colors: int = 0,
    failure_probability: float = 0.0,
) -> ExactModel:
    """Every reachable observed state of a blocks world task, with every action's next state and reward.

    States are the observations :class:`BlocksWorldEnv` emits (so ``model.state_index(obs)``
    works on env observations), found by breadth-first search from every start state: every
    configuration whose focus block is not at the goal. Goal states are terminal (rows of -1,
    reward 0); an action is worth +100 when it enters a goal state, else -1. Goal
    configurations with a block on the focus block cannot be entered and are left out: for 3
    blocks on 4 positions the model has 56, 59 or 60 states for goal height 0, 1 or 2, of
    which 6, 3 or 1 are goals (see the module docstring).

    With distractor colours the colour of every block is part of the state and never changes,
    so the model is the task's model once per colour assignment (``num_distractor_colors **
    num_blocks`` copies: 3840 states for 4 colours) and starts from all of them.

    With ``failure_probability > 0`` the model is stochastic, as the env is: every move fails
    with that probability and leaves the configuration unchanged, reward -1 (a move into the
    goal then pays +100 with probability ``1 - failure_probability``); a no-op keeps one outcome.
    The states are the same (failures add no configuration); with failure probability 1 the
    goal is never reached, so only the start states are kept.
    """
    _validate(goal_position, goal_height, num_blocks, num_positions, num_distractor_colors, failure_probability)
    goal = (int(goal_position), int(goal_height))
    num_actions = num_positions**2
    color_sets: list[tuple[int, ...] | None] = (
        list(itertools.product(range(num_distractor_colors), repeat=num_blocks))
        if num_distractor_colors > 0
        else [None]
    )

    def obs_of(stacks: Stacks, colors: tuple[int, ...] | None) -> np.ndarray:
        return blocks_world_features(stacks, num_blocks, colors, num_distractor_colors)

    # Start configurations: every order of dropping every block on every position, not a goal.
    starts: list[Stacks] = []
    seen: set[Stacks] = set()
    for order in itertools.permutations(range(num_blocks)):
        for positions in itertools.product(range(num_positions), repeat=num_blocks):
            stacks: list[tuple[int, ...]] = [() for _ in range(num_positions)]
            for block, p in zip(order, positions):
                stacks[p] = stacks[p] + (block,)
            config = tuple(stacks)
            if config not in seen and _focus_at(config) != goal:
                seen.add(config)
                starts.append(config)

    index: dict[bytes, int] = {}
    observations: list[np.ndarray] = []
    representative: list[tuple[Stacks, tuple[int, ...] | None]] = []
    queue: deque[int] = deque()

    def add(stacks: Stacks, colors: tuple[int, ...] | None) -> int:
        obs = obs_of(stacks, colors)
        key = obs.tobytes()
        if key not in index:
            index[key] = len(observations)
            observations.append(obs)
            representative.append((stacks, colors))  # non-focus blocks are interchangeable
            queue.append(index[key])
        return index[key]

    start_states = sorted({add(config, colors) for colors in color_sets for config in starts})
    rows: dict[int, list[int]] = {}
    while queue:
        s = queue.popleft()
        stacks, colors = representative[s]
        if _focus_at(stacks) == goal:
            continue
        rows[s] = [add(_move(stacks, a, num_positions, num_blocks), colors) for a in range(num_actions)]

    num_states = len(observations)
    next_state = np.full((num_states, num_actions), -1, dtype=np.int64)
    reward = np.zeros((num_states, num_actions))
    terminal = np.ones(num_states, dtype=bool)
    for s, nexts in rows.items():
        next_state[s] = nexts
        terminal[s] = False
    is_goal = np.array([_focus_at(stacks) == goal for stacks, _ in representative])
    live = ~terminal
    reward[live] = np.where(is_goal[next_state[live]], GOAL_REWARD, STEP_REWARD)
    model = ExactModel(
        observations=np.stack(observations),
        next_state=next_state,
        reward=reward,
        terminal=terminal,
        start_states=np.array(start_states, dtype=np.int64),
    )
    model = with_failures(model, float(failure_probability), STEP_REWARD)
    return model.restricted(model.reachable()) if failure_probability == 1 else model
