"""Continuous pucks world (Section 5.1 of the paper; SPEC 1.1): pick and place discs on a depth image.

The state is a square depth image of ``size = num_cells * cell_size`` pixels (paper: 4 x 28 =
112) plus the hand state. Every pixel is an action; the hand state selects its meaning: with an
empty hand pixel ``(y, x) = divmod(a, size)`` picks, with a full hand it places there.

Rules (SPEC 1.1), with the choices the SPEC leaves open:

* Pucks are discs with an integer centre pixel and an integer radius; a pixel ``p`` is inside a
  puck when ``|p - c|^2 < r^2``. Two pucks *touch* when their centre distance is ``< r1 + r2``
  (then their pixel footprints can share a pixel; at ``>= r1 + r2`` they never do).
* A disc is *inside the image* when its whole pixel footprint is: ``r - 1 <= y, x <= size - r``.
  Every placement (ground or stack) must be inside the image.
* Pick at a pixel takes the puck visible there (the highest layer covering it) and succeeds only
  when that puck is the top of its stack, so a lower puck seen beside its top is not picked.
* Place at a pixel that shows no puck is a ground placement: it succeeds when the disc is inside
  the image and touches no puck (of any layer). Place at a pixel that shows a puck is a stack
  placement onto that puck's stack: it succeeds when the shown puck is the stack's top (the pixel
  is inside it by construction) and the pixel is also inside the stack's bottom puck.
* Rejected actions are no-ops that still cost a step. Reward 10 and termination when the goal
  holds after a successful action; truncation after ``max_steps`` (the env does it itself).
* Pucks of different stacks may overlap in the image when a top overhangs its bottom (the SPEC
  does not forbid it); then the higher layer is drawn, and within one layer the higher puck id.
* Start: radii uniform in ``radius_range`` (inclusive), then positions uniform over all
  non-touching in-bounds configurations (joint rejection sampling; if that keeps failing, as in a
  crowded world, one puck per random grid cell); a start satisfying the goal is redrawn.
* Size-dependent defaults scale with ``size / 112``, rounded half up: radius range (7, 11) ->
  (4, 6) at 56 px, link slack 8 -> 4 at 56 px.
* Observations: ``{"image": (1, size, size) float32, "hand": 0/1}``; the image is a fresh copy
  at every call, so an observation a caller keeps is never mutated and Gymnasium's data-reuse
  check stays quiet (cost: about 3 us per step at 112 px, a third of a rejected random step).
* Height noise: when ``height_noise > 0`` every observation gets fresh Gaussian noise of that std
  on the puck pixels only (background stays exactly 0), clipped to the observation bounds. The
  noise is sensor noise: it is drawn again at every step, rejected ones included.

Ground truth (``label_all_actions``). For ``stack`` N it is the reference's hand-coded labelling:
"do nothing" (every rejected action), "pick a ground puck", "pick the top of a stack of height
k" (2 <= k < N), "place on the ground", "place on a stack of height k" (1 <= k < N; k = N - 1 is
the placement that reaches the goal, so the reward already has its own label). For
``two_stacks`` the same action types exist with heights up to 4, but "place on a stack of height
1" has two rewards: it reaches the goal exactly when another stack of height 2 exists. That
placement gets its own label ("place on a stack of height 1 completing two stacks of height 2"),
so the labelling is reward-respecting. For ``component`` and ``stairs`` no faithful labelling can
be written down as a function of action types: whether a placement links pucks, and whether the
remaining pucks can still be bridged in a given number of steps, depends on the continuous
centre distances and radii of every puck, so the blocks of a reward-respecting SSP partition are
not a finite list of named actions (and the reference has none); ``label_all_actions`` raises
``NotImplementedError`` there and the per-step ``info["action_label"]`` is -1 (unknown).
States that satisfy the goal are terminal and take no actions: their labels are -1.
Note that the action-type labelling is reward-respecting but not itself stable (SSP): e.g. for
stack 3, "pick a ground puck" leads from three ground pucks to a state offering "place on a stack
of height 1" and from a 2-stack plus a ground puck to one offering "place on a stack of height 2".
A partition OPI refines further can therefore still be right.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

TASKS = ("stack", "two_stacks", "component", "stairs")
REFERENCE_SIZE = 112
REFERENCE_RADIUS_RANGE = (7, 11)
REFERENCE_LINK_SLACK = 8.0
GOAL_REWARD = 10.0
UNKNOWN_LABEL = -1

DO_NOTHING = "do nothing"
PICK_GROUND = "pick a ground puck"
PICK_TOP = "pick the top of a stack of height {k}"
PLACE_GROUND = "place on the ground"
PLACE_STACK = "place on a stack of height {k}"
PLACE_COMPLETING_TWO_STACKS = "place on a stack of height 1 completing two stacks of height 2"

# Tasks whose ground truth cannot be written down (see the module docstring).
UNLABELLED_TASKS = ("component", "stairs")
_UNLABELLED_REASON = (
    "no faithful ground-truth labelling exists for task {task!r}: whether an action links pucks "
    "(and how many steps the goal still needs) depends on continuous distances and radii, not on "
    "a finite set of action types; see the module docstring of opi_runner.envs.pucks_world"
)

Puck = tuple[int, int, int]  # (y, x, radius)


def _scaled(value: float, size: int) -> int:
    """``value * size / 112`` rounded half up (the paper's numbers are for 112x112)."""
    return int(math.floor(value * size / REFERENCE_SIZE + 0.5))


def default_radius_range(size: int) -> tuple[int, int]:
    """The paper's radius range (7, 11) scaled to ``size`` (56 -> (4, 6)), at least 1."""
    return (max(1, _scaled(REFERENCE_RADIUS_RANGE[0], size)), max(1, _scaled(REFERENCE_RADIUS_RANGE[1], size)))


def default_link_slack(size: int) -> float:
    """The paper's link slack of 8 px scaled to ``size`` (56 -> 4)."""
    return float(_scaled(REFERENCE_LINK_SLACK, size))


def label_names(task: str, goal_size: int) -> tuple[str, ...]:
    """Ground-truth label names of a task; label ``i`` of ``label_all_actions`` is ``names[i]``.

    :param task: ``"stack"`` or ``"two_stacks"`` (the others have no ground truth).
    :param goal_size: the stack height N for ``stack``; 4 (the number of pucks) for ``two_stacks``.
    """
    if task == "stack":
        max_height = goal_size - 1  # a stack of height N is the goal: terminal
        extra: tuple[str, ...] = ()
    elif task == "two_stacks":
        max_height = goal_size  # all pucks in one stack is a live state
        extra = (PLACE_COMPLETING_TWO_STACKS,)
    elif task in UNLABELLED_TASKS:
        raise NotImplementedError(_UNLABELLED_REASON.format(task=task))
    else:
        raise ValueError(f"task must be one of {TASKS}, got {task!r}")
    picks = tuple(PICK_TOP.format(k=k) for k in range(2, max_height + 1))
    places = tuple(PLACE_STACK.format(k=k) for k in range(1, min(max_height, goal_size - 1) + 1))
    return (DO_NOTHING, PICK_GROUND, *picks, PLACE_GROUND, *places, *extra)


# Label names of the registered labelled tasks, keyed by (task, goal size).
LABEL_NAMES: dict[tuple[str, int], tuple[str, ...]] = {
    ("stack", 2): label_names("stack", 2),
    ("stack", 3): label_names("stack", 3),
    ("two_stacks", 4): label_names("two_stacks", 4),
}


@dataclass(frozen=True)
class PucksLayout:
    """A configuration of the pucks world.

    :param stacks: each stack bottom first, each puck ``(y, x, radius)`` (centre pixel, radius).
    :param held: radius of the puck in the hand, or ``None`` for an empty hand.
    """

    stacks: tuple[tuple[Puck, ...], ...]
    held: int | None = None

    @property
    def heights(self) -> tuple[int, ...]:
        """Stack heights, in stack order."""
        return tuple(len(s) for s in self.stacks)


def _disc_stamp(radius: int) -> np.ndarray:
    """Boolean footprint of a disc of ``radius`` centred in a ``(2r-1, 2r-1)`` box."""
    d = np.arange(-(radius - 1), radius)
    return d[:, None] ** 2 + d[None, :] ** 2 < radius * radius


class PucksWorldEnv(gym.Env):
    """The continuous pucks world of SPEC 1.1 (see the module docstring for the exact rules).

    :param task: ``"stack"``, ``"two_stacks"``, ``"component"`` or ``"stairs"``.
    :param num_pucks: number of pucks (two_stacks needs 4, stairs 3).
    :param num_cells: cells per side; ``size = num_cells * cell_size`` (paper 4 -> 112 px).
    :param cell_size: pixels per cell (paper 28); a puck must fit in a cell: ``2 * r_max <= cell_size``.
    :param radius_range: inclusive integer radius range; default (7, 11) scaled by ``size / 112``.
    :param height_noise: std of Gaussian noise on puck pixels of every observation (0 = none).
    :param max_steps: the episode is truncated after this many steps (paper 20).
    :param link_slack: extra centre distance of a link (component, stairs); default 8 scaled by ``size / 112``.
    :param goal_size: N of ``stack`` N / ``component`` N; default ``num_pucks``; not for other tasks.
    :param render_mode: ``None`` or ``"rgb_array"``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(
        self,
        task: str = "stack",
        num_pucks: int = 2,
        num_cells: int = 4,
        cell_size: int = 28,
        radius_range: tuple[int, int] | None = None,
        height_noise: float = 0.0,
        max_steps: int = 20,
        link_slack: float | None = None,
        goal_size: int | None = None,
        render_mode: str | None = None,
    ) -> None:
        super().__init__()
        if task not in TASKS:
            raise ValueError(f"task must be one of {TASKS}, got {task!r}")
        for name, value in (("num_cells", num_cells), ("cell_size", cell_size), ("max_steps", max_steps)):
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        size = int(num_cells) * int(cell_size)
        if radius_range is None:
            radius_range = default_radius_range(size)
        pair = tuple(radius_range) if isinstance(radius_range, (tuple, list, np.ndarray)) else ()
        if len(pair) != 2 or not all(isinstance(r, (int, np.integer)) and not isinstance(r, bool) for r in pair):
            raise ValueError(f"radius_range must be two integers (r_min, r_max), got {radius_range!r}")
        r_min, r_max = (int(r) for r in pair)
        if not 1 <= r_min <= r_max:
            raise ValueError(f"radius_range must satisfy 1 <= r_min <= r_max, got {radius_range!r}")
        if 2 * r_max > cell_size:
            raise ValueError(
                f"radius_range: a puck must fit in a cell, 2 * r_max <= cell_size = {cell_size}, got r_max = {r_max}"
                " (the default (7, 11) scales with size / 112)"
            )
        max_pucks = int(num_cells) ** 2
        if not isinstance(num_pucks, (int, np.integer)) or not 1 <= num_pucks <= max_pucks:
            raise ValueError(f"num_pucks must be an integer in [1, num_cells**2 = {max_pucks}], got {num_pucks!r}")
        num_pucks = int(num_pucks)
        if task in ("stack", "component"):
            goal_size = num_pucks if goal_size is None else goal_size
            if not isinstance(goal_size, (int, np.integer)) or not 2 <= goal_size <= num_pucks:
                raise ValueError(
                    f"goal_size of task {task!r} must be an integer in [2, num_pucks = {num_pucks}], got {goal_size!r}"
                )
            goal_size = int(goal_size)
        else:
            needed = 4 if task == "two_stacks" else 3
            if num_pucks != needed:
                raise ValueError(f"num_pucks of task {task!r} must be {needed}, got {num_pucks}")
            if goal_size is not None and goal_size != needed:
                raise ValueError(f"goal_size of task {task!r} must be None or {needed}, got {goal_size!r}")
            goal_size = needed
        if not (
            isinstance(height_noise, (int, float, np.floating)) and math.isfinite(height_noise) and height_noise >= 0
        ):
            raise ValueError(f"height_noise must be a finite number >= 0, got {height_noise!r}")
        if link_slack is None:
            link_slack = default_link_slack(size)
        if not (isinstance(link_slack, (int, float, np.floating)) and math.isfinite(link_slack) and link_slack >= 0):
            raise ValueError(f"link_slack must be a finite number >= 0, got {link_slack!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")

        self.task = task
        self.num_pucks = num_pucks
        self.num_cells = int(num_cells)
        self.cell_size = int(cell_size)
        self.size = size
        self.radius_range = (r_min, r_max)
        self.height_noise = float(height_noise)
        self.max_steps = int(max_steps)
        self.link_slack = float(link_slack)
        self.goal_size = goal_size
        self.render_mode = render_mode

        self.max_depth = float(num_pucks)
        self.observation_space = spaces.Dict(
            {
                "image": spaces.Box(0.0, self.max_depth, (1, size, size), np.float32),
                "hand": spaces.Discrete(2),
            }
        )
        self.action_space = spaces.Discrete(size * size)

        self.label_names: tuple[str, ...] | None = None if task in UNLABELLED_TASKS else label_names(task, goal_size)
        # Label ids by stack height: pick from a stack of height h, place onto height h (0 = ground).
        self._pick_label: list[int] = [UNKNOWN_LABEL] * (num_pucks + 2)
        self._place_label: list[int] = [UNKNOWN_LABEL] * (num_pucks + 2)
        self._completing_label = UNKNOWN_LABEL
        if self.label_names is not None:
            index = {name: i for i, name in enumerate(self.label_names)}
            for h in range(1, num_pucks + 1):
                self._pick_label[h] = index.get(PICK_GROUND if h == 1 else PICK_TOP.format(k=h), UNKNOWN_LABEL)
                self._place_label[h] = index.get(PLACE_STACK.format(k=h), UNKNOWN_LABEL)
            self._place_label[0] = index[PLACE_GROUND]
            self._completing_label = index.get(PLACE_COMPLETING_TWO_STACKS, UNKNOWN_LABEL)

        self._stamps: dict[int, np.ndarray] = {}
        self._antistamps: dict[int, np.ndarray] = {}
        self._offset_cache: dict[int, np.ndarray] = {}
        self._inbounds: dict[int, np.ndarray] = {}
        self._hand_obs = (np.int64(0), np.int64(1))
        # Mutable state; filled by reset / set_layout.
        self._depth = np.zeros((1, size, size), np.float32)
        self._image = self._depth[0]
        self._vis = np.zeros((size, size), np.int32)  # visible puck id + 1 (0 = background)
        self._vis_flat = self._vis.reshape(-1)
        self._py: list[int] = []
        self._px: list[int] = []
        self._pr: list[int] = []
        self._layer: list[int] = []
        self._stack_of: list[list[int] | None] = []
        self._stacks: list[list[int]] = []
        self._held = -1
        self._steps = 0
        self._pieces: tuple[np.ndarray | None, list] | None = None
        self._noise_pixels: np.ndarray | None = None
        self._has_state = False

    # ------------------------------------------------------------------ gymnasium API

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start an episode; ``options={"layout": PucksLayout}`` starts from a given non-goal layout."""
        super().reset(seed=seed)
        layout = None if options is None else options.get("layout")
        if layout is not None:
            self._load_layout(layout)
            if self.goal_holds():
                raise ValueError("options['layout'] satisfies the goal; a start must not")
        else:
            for _ in range(10_000):
                self._sample_start()
                if not self.goal_holds():
                    break
            else:  # e.g. a link slack so large that every start is a component
                raise RuntimeError(f"every sampled start satisfies the {self.task!r} goal; check link_slack")
        self._steps = 0
        return self._observation(), {
            "action_label": UNKNOWN_LABEL,
            "action_succeeded": False,
            "layout": self.layout_rows(),
        }

    def step(self, action: int):
        """Pick (empty hand) or place (full hand) at pixel ``divmod(action, size)``.

        ``info["action_label"]`` is the ground-truth label of the (state, action) pair just taken
        (-1 for tasks without ground truth), ``info["action_succeeded"]`` whether it changed the
        state, ``info["layout"]`` the new configuration (:meth:`layout_rows`).
        """
        a = int(action)
        size = self.size
        if not self._has_state:
            raise RuntimeError("call reset() before step()")
        if not 0 <= a < size * size:
            raise ValueError(f"action must be in [0, {size * size}), got {action!r}")
        self._steps += 1
        label = UNKNOWN_LABEL if self.label_names is None else 0
        succeeded = False
        v = self._vis_flat.item(a) - 1
        if self._held < 0:
            if v >= 0:
                stack = self._stack_of[v]
                if stack[-1] == v:
                    if self.label_names is not None:
                        label = self._pick_label[len(stack)]
                    self._pick(v, stack)
                    succeeded = True
        else:
            y, x = divmod(a, size)
            h = self._held
            r = self._pr[h]
            if r - 1 <= y <= size - r and r - 1 <= x <= size - r:
                py, px, pr = self._py, self._px, self._pr
                if v >= 0:
                    stack = self._stack_of[v]
                    b = stack[0]
                    if stack[-1] == v and (y - py[b]) ** 2 + (x - px[b]) ** 2 < pr[b] * pr[b]:
                        if self.label_names is not None:
                            label = self._place_label[len(stack)]
                            if (
                                self._completing_label >= 0
                                and len(stack) == 1
                                and any(len(s) == 2 for s in self._stacks)
                            ):
                                label = self._completing_label
                        self._place(h, y, x, stack)
                        succeeded = True
                else:
                    for i, s in enumerate(self._stack_of):
                        if s is not None and (y - py[i]) ** 2 + (x - px[i]) ** 2 < (r + pr[i]) ** 2:
                            break
                    else:
                        if self.label_names is not None:
                            label = self._place_label[0]
                        self._place(h, y, x, None)
                        succeeded = True
        terminated = succeeded and self.goal_holds()
        truncated = not terminated and self._steps >= self.max_steps
        return (
            self._observation(),
            GOAL_REWARD if terminated else 0.0,
            terminated,
            truncated,
            {"action_label": label, "action_succeeded": succeeded, "layout": self.layout_rows()},
        )

    def render(self) -> np.ndarray | None:
        """An upscaled RGB picture (uint8, (H, W, 3)) when ``render_mode == "rgb_array"``."""
        if self.render_mode != "rgb_array":
            return None
        return render_rgb(self.get_layout(), self.size)

    # ------------------------------------------------------------------ hooks for tests and experts

    def set_layout(self, stacks: Sequence[Sequence[Puck]], held: int | None = None) -> dict[str, Any]:
        """Replace the configuration (the step counter is kept) and return the observation.

        :param stacks: each stack bottom first, each puck ``(y, x, radius)``.
        :param held: radius of the held puck, or ``None``.
        :raises ValueError: wrong puck count, a puck outside the image, touching ground pucks,
            an unstable stack (a centre outside its lower or bottom puck), or a bad radius.
        """
        self._load_layout(PucksLayout(tuple(tuple(tuple(int(v) for v in p) for p in s) for s in stacks), held))
        return self._observation()

    def layout_rows(self) -> np.ndarray:
        """``(num_pucks, 5)`` int16 exact configuration, one row ``(stack, level, y, x, radius)``
        per puck (stack index and level bottom first, in the order of ``get_layout``); the held
        puck's row is ``(-1, -1, -1, -1, radius)``. Every step's ``info["layout"]``, so that a
        dataset can be labelled after collection (:mod:`opi_runner.envs.pucks_abstraction`)."""
        self._require_state()
        rows = np.full((len(self._pr), 5), -1, np.int16)
        for s_idx, stack in enumerate(self._stacks):
            for level, i in enumerate(stack):
                rows[i] = (s_idx, level, self._py[i], self._px[i], self._pr[i])
        if self._held >= 0:
            rows[self._held, 4] = self._pr[self._held]
        return rows

    def get_layout(self) -> PucksLayout:
        """The current configuration (stacks in internal order, pucks bottom first)."""
        self._require_state()
        stacks = tuple(tuple((self._py[i], self._px[i], self._pr[i]) for i in s) for s in self._stacks)
        return PucksLayout(stacks, None if self._held < 0 else self._pr[self._held])

    @property
    def elapsed_steps(self) -> int:
        """Steps taken since the last reset."""
        return self._steps

    def goal_holds(self) -> bool:
        """Whether the current configuration satisfies the task's goal."""
        stacks = self._stacks
        if self.task == "stack":
            return max(map(len, stacks), default=0) >= self.goal_size
        if self.task == "two_stacks":
            return self._held < 0 and sum(len(s) == 2 for s in stacks) == 2 and len(stacks) == 2
        py, px, pr, slack = self._py, self._px, self._pr, self.link_slack
        if self.task == "stairs":
            if sum(len(s) == 2 for s in stacks) != 1 or any(len(s) > 2 for s in stacks):
                return False
            (top,) = [s[1] for s in stacks if len(s) == 2]
            for s in stacks:
                g = s[0]
                if len(s) == 1 and (py[g] - py[top]) ** 2 + (px[g] - px[top]) ** 2 <= (pr[g] + pr[top] + slack) ** 2:
                    return True
            return False
        # component: union-find over the ground (layer 0) pucks
        ground = [s[0] for s in stacks]
        if len(ground) < self.goal_size:
            return False
        parent = list(range(len(ground)))

        def find(i: int) -> int:
            while parent[i] != i:
                parent[i] = parent[parent[i]]
                i = parent[i]
            return i

        for i in range(len(ground)):
            a = ground[i]
            for j in range(i + 1, len(ground)):
                b = ground[j]
                if (py[a] - py[b]) ** 2 + (px[a] - px[b]) ** 2 <= (pr[a] + pr[b] + slack) ** 2:
                    parent[find(i)] = find(j)
        roots = [find(i) for i in range(len(ground))]
        return max(roots.count(r) for r in set(roots)) >= self.goal_size

    def successful_action_mask(self) -> np.ndarray:
        """``(A,)`` bool: the actions that would change the state (succeed) in the current state."""
        free, pieces = self._action_pieces()
        mask = np.zeros((self.size, self.size), bool) if free is None else free.copy()
        for _, y0, y1, x0, x1, m in pieces:
            mask[y0:y1, x0:x1] |= m
        return mask.reshape(-1)

    def label_all_actions(self) -> np.ndarray:
        """``(A,)`` int64 ground-truth label of every action in the current state (names: ``label_names``).

        Goal states are terminal and get -1 everywhere.

        :raises NotImplementedError: for ``component`` and ``stairs`` (see the module docstring).
        """
        if self.label_names is None:
            raise NotImplementedError(_UNLABELLED_REASON.format(task=self.task))
        if self.goal_holds():
            return np.full(self.size * self.size, UNKNOWN_LABEL, np.int64)
        targets = self.action_targets()
        n_stacks = len(self._stacks)
        table = np.zeros(n_stacks + 2, np.int64)  # index target + 1; 0 -> rejected -> "do nothing"
        if self._held < 0:
            for s_idx, s in enumerate(self._stacks):
                table[s_idx + 1] = self._pick_label[len(s)]
        else:
            has_two = any(len(s) == 2 for s in self._stacks)
            for s_idx, s in enumerate(self._stacks):
                label = self._place_label[len(s)]
                if self._completing_label >= 0 and len(s) == 1 and has_two:
                    label = self._completing_label
                table[s_idx + 1] = label
            table[n_stacks + 1] = self._place_label[0]
        return np.take(table, targets + 1)

    # ------------------------------------------------------------------ internals

    def _require_state(self) -> None:
        if not self._has_state:
            raise RuntimeError("call reset() or set_layout() first")

    def _stamp(self, radius: int) -> np.ndarray:
        stamp = self._stamps.get(radius)
        if stamp is None:
            stamp = self._stamps[radius] = _disc_stamp(radius)
        return stamp

    def _offsets(self, radius: int) -> np.ndarray:
        """Flat-index offsets of a disc's footprint from its centre pixel (fancy stores beat masks)."""
        offsets = self._offset_cache.get(radius)
        if offsets is None:
            dy, dx = np.nonzero(self._stamp(radius))
            offsets = self._offset_cache[radius] = (dy - (radius - 1)) * self.size + (dx - (radius - 1))
        return offsets

    def _antistamp(self, radius: int) -> np.ndarray:
        stamp = self._antistamps.get(radius)
        if stamp is None:
            stamp = self._antistamps[radius] = ~self._stamp(radius)
        return stamp

    def _observation(self) -> dict[str, Any]:
        # A fresh copy every call (about 2 us at 112x112): callers keep observations (replay
        # buffers), so the env never hands out an array it will mutate or hand out again.
        image = self._depth.copy()
        if self.height_noise > 0.0:
            if self._noise_pixels is None:
                self._noise_pixels = np.flatnonzero(self._depth)
            flat = image.reshape(-1)
            idx = self._noise_pixels
            noisy = flat[idx] + self.np_random.normal(0.0, self.height_noise, idx.size).astype(np.float32)
            flat[idx] = np.clip(noisy, 0.0, self.max_depth)
        return {"image": image, "hand": self._hand_obs[self._held >= 0]}

    def _changed(self) -> None:
        self._pieces = None
        self._noise_pixels = None

    def _draw_region(self, y0: int, y1: int, x0: int, x1: int) -> None:
        """Redraw the pixels [y0, y1) x [x0, x1) from the pucks on the board (layer order)."""
        size = self.size
        if y1 - y0 == size and x1 - x0 == size:
            # whole image (reset, set_layout): every footprint is inside, so flat indices work
            self._image.fill(0.0)
            self._vis.fill(0)
            flat_image, flat_vis = self._depth.reshape(-1), self._vis_flat
            order = sorted((self._layer[i], i) for i, s in enumerate(self._stack_of) if s is not None)
            for lay, i in order:
                idx = self._offsets(self._pr[i]) + (self._py[i] * size + self._px[i])
                flat_image[idx] = lay + 1
                flat_vis[idx] = i + 1
            return
        else:
            self._image[y0:y1, x0:x1] = 0.0
            self._vis[y0:y1, x0:x1] = 0
        py, px, pr, layer = self._py, self._px, self._pr, self._layer
        hits = []
        for i, s in enumerate(self._stack_of):
            if s is None:
                continue
            r = pr[i]
            if py[i] - r < y1 - 1 and py[i] + r > y0 and px[i] - r < x1 - 1 and px[i] + r > x0:
                hits.append((layer[i], i))
        hits.sort()
        for lay, i in hits:
            r = pr[i]
            # footprint rows py-r+1 .. py+r-1, clipped to the region
            ay0, ay1 = max(py[i] - r + 1, y0), min(py[i] + r, y1)
            ax0, ax1 = max(px[i] - r + 1, x0), min(px[i] + r, x1)
            if ay0 >= ay1 or ax0 >= ax1:
                continue
            sy, sx = py[i] - r + 1, px[i] - r + 1
            mask = self._stamp(r)[ay0 - sy : ay1 - sy, ax0 - sx : ax1 - sx]
            self._image[ay0:ay1, ax0:ax1][mask] = lay + 1
            self._vis[ay0:ay1, ax0:ax1][mask] = i + 1

    def _draw_puck_region(self, i: int) -> None:
        r = self._pr[i]
        self._draw_region(self._py[i] - r + 1, self._py[i] + r, self._px[i] - r + 1, self._px[i] + r)

    def _pick(self, v: int, stack: list[int]) -> None:
        stack.pop()
        if not stack:
            self._stacks.remove(stack)
        self._stack_of[v] = None
        self._held = v
        self._draw_puck_region(v)
        self._changed()

    def _place(self, h: int, y: int, x: int, stack: list[int] | None) -> None:
        self._py[h], self._px[h] = y, x
        if stack is None:
            stack = [h]
            self._stacks.append(stack)
        else:
            stack.append(h)
        lay = self._layer[h] = len(stack) - 1
        self._stack_of[h] = stack
        self._held = -1
        r = self._pr[h]
        py, px, pr, layer = self._py, self._px, self._pr, self._layer
        for j, s in enumerate(self._stack_of):
            # a puck drawn after h (higher layer, or same layer and higher id) overlapping h's box
            if s is not None and (layer[j] > lay or (layer[j] == lay and j > h)):
                if abs(py[j] - y) < pr[j] + r - 1 and abs(px[j] - x) < pr[j] + r - 1:
                    self._draw_puck_region(h)
                    break
        else:  # h is the highest puck on each of its pixels: stamp it
            idx = self._offsets(r) + (y * self.size + x)
            self._depth.reshape(-1)[idx] = lay + 1
            self._vis_flat[idx] = h + 1
        self._changed()

    def _set_state(self, ys: list[int], xs: list[int], rs: list[int], stacks: list[list[int]], held: int) -> None:
        """Install a configuration given per-puck lists and stacks of ids; full redraw."""
        self._py, self._px, self._pr = ys, xs, rs
        self._layer = [0] * len(rs)
        self._stack_of = [None] * len(rs)
        for s in stacks:
            for k, i in enumerate(s):
                self._layer[i] = k
                self._stack_of[i] = s
        self._stacks = stacks
        self._held = held
        self._has_state = True
        self._draw_region(0, self.size, 0, self.size)
        self._changed()

    def _sample_start(self) -> None:
        # Pure Python over a few bulk uniform draws: numpy's per-call overhead (Generator.integers
        # costs several microseconds) would dominate a 3-puck reset.
        rng = self.np_random
        n, size = self.num_pucks, self.size
        r_min, r_max = self.radius_range
        batch = 8  # candidate configurations per draw
        u = rng.random(n + 2 * n * batch).tolist()
        radii = [r_min + int(v * (r_max - r_min + 1)) for v in u[:n]]
        lows = [r - 1 for r in radii]
        spans = [size - 2 * r + 2 for r in radii]  # in-bounds centre values per axis
        u = u[n:]
        for _ in range(32):
            for c in range(batch):
                base = 2 * n * c
                ys: list[int] = []
                xs: list[int] = []
                for i in range(n):
                    y = lows[i] + int(u[base + 2 * i] * spans[i])
                    x = lows[i] + int(u[base + 2 * i + 1] * spans[i])
                    ri = radii[i]
                    for j in range(i):
                        dy, dx, rr = y - ys[j], x - xs[j], ri + radii[j]
                        if dy * dy + dx * dx < rr * rr:
                            break
                    else:
                        ys.append(y)
                        xs.append(x)
                        continue
                    break
                if len(ys) == n:
                    self._set_state(ys, xs, radii, [[i] for i in range(n)], -1)
                    return
            u = rng.random(2 * n * batch).tolist()
        # Crowded world: one puck per random cell, each disc inside its cell (so never touching).
        cells = rng.permutation(self.num_cells**2)[:n].tolist()
        c = self.cell_size
        ys, xs = [], []
        for cell, r in zip(cells, radii):
            oy, ox = (int(v * (c - 2 * r + 1)) + r for v in rng.random(2).tolist())
            ys.append((cell // self.num_cells) * c + oy)
            xs.append((cell % self.num_cells) * c + ox)
        self._set_state(ys, xs, radii, [[i] for i in range(n)], -1)

    def _load_layout(self, layout: PucksLayout | dict[str, Any]) -> None:
        if isinstance(layout, dict):
            layout = PucksLayout(
                tuple(tuple(tuple(int(v) for v in p) for p in s) for s in layout["stacks"]), layout.get("held")
            )
        if not isinstance(layout, PucksLayout):
            raise ValueError(f"layout must be a PucksLayout or a dict with 'stacks' and 'held', got {type(layout)}")
        size, max_r = self.size, self.cell_size // 2
        total = sum(len(s) for s in layout.stacks) + (layout.held is not None)
        if total != self.num_pucks:
            raise ValueError(f"layout must hold num_pucks = {self.num_pucks} pucks (held one included), got {total}")
        ys: list[int] = []
        xs: list[int] = []
        rs: list[int] = []
        stacks: list[list[int]] = []
        for s in layout.stacks:
            if len(s) == 0:
                raise ValueError("layout stacks must not be empty")
            ids = []
            for k, puck in enumerate(s):
                if len(puck) != 3:
                    raise ValueError(f"layout pucks must be (y, x, radius), got {puck!r}")
                y, x, r = (int(v) for v in puck)
                if not 1 <= r <= max_r:
                    raise ValueError(f"layout radius must be in [1, cell_size // 2 = {max_r}], got {r}")
                if not (r - 1 <= y <= size - r and r - 1 <= x <= size - r):
                    raise ValueError(f"layout puck {puck!r} is not inside the {size}x{size} image")
                if k > 0:
                    for j in (ids[-1], ids[0]):
                        if (y - ys[j]) ** 2 + (x - xs[j]) ** 2 >= rs[j] ** 2:
                            raise ValueError(
                                f"layout puck {puck!r} is unstable: centre outside the top or bottom below it"
                            )
                ids.append(len(rs))
                ys.append(y)
                xs.append(x)
                rs.append(r)
            stacks.append(ids)
        bottoms = [s[0] for s in stacks]
        for a_i, a in enumerate(bottoms):
            for b in bottoms[a_i + 1 :]:
                if (ys[a] - ys[b]) ** 2 + (xs[a] - xs[b]) ** 2 < (rs[a] + rs[b]) ** 2:
                    raise ValueError("layout ground pucks must not touch (centre distance >= r1 + r2)")
        held = -1
        if layout.held is not None:
            r = int(layout.held)
            if not 1 <= r <= max_r:
                raise ValueError(f"layout held radius must be in [1, cell_size // 2 = {max_r}], got {r}")
            held = len(rs)
            ys.append(0)
            xs.append(0)
            rs.append(r)
        self._set_state(ys, xs, rs, stacks, held)

    def _inbounds_mask(self, radius: int) -> np.ndarray:
        """``(size, size)`` bool: centres where a disc of ``radius`` lies inside the image."""
        m = self._inbounds.get(radius)
        if m is None:
            m = np.zeros((self.size, self.size), bool)
            m[radius - 1 : self.size - radius + 1, radius - 1 : self.size - radius + 1] = True
            self._inbounds[radius] = m
        return m

    def _action_pieces(self) -> tuple[np.ndarray | None, list[tuple[int, int, int, int, int, np.ndarray]]]:
        """The succeeding actions of the current state, cached: ``(free, pieces)``.

        ``free`` is the ``(size, size)`` map of succeeding ground placements (``None`` with an
        empty hand); each piece ``(stack index, y0, y1, x0, x1, mask)`` marks the pixels of a box
        whose action picks the top of / places onto that stack.
        """
        self._require_state()
        if self._pieces is not None:
            return self._pieces
        size = self.size
        py, px, pr, vis = self._py, self._px, self._pr, self._vis
        pieces = []
        free = None
        if self._held < 0:
            for s_idx, s in enumerate(self._stacks):
                # the top's visible pixels lie in its own footprint box
                t = s[-1]
                y0, y1, x0, x1 = py[t] - pr[t] + 1, py[t] + pr[t], px[t] - pr[t] + 1, px[t] + pr[t]
                pieces.append((s_idx, y0, y1, x0, x1, vis[y0:y1, x0:x1] == t + 1))
        else:
            r = pr[self._held]
            inb = self._inbounds_mask(r)
            free = inb.copy()
            for i, s in enumerate(self._stack_of):
                if s is None:
                    continue
                big = r + pr[i]
                y0, y1 = max(py[i] - big + 1, 0), min(py[i] + big, size)
                x0, x1 = max(px[i] - big + 1, 0), min(px[i] + big, size)
                sy, sx = py[i] - big + 1, px[i] - big + 1
                free[y0:y1, x0:x1] &= self._antistamp(big)[y0 - sy : y1 - sy, x0 - sx : x1 - sx]
            for s_idx, s in enumerate(self._stacks):
                # stable pixels: visible top of s, inside the bottom's footprint, disc in bounds
                t, b = s[-1], s[0]
                rt, rb = pr[t], pr[b]
                y0, y1 = max(py[t] - rt, py[b] - rb) + 1, min(py[t] + rt, py[b] + rb)
                x0, x1 = max(px[t] - rt, px[b] - rb) + 1, min(px[t] + rt, px[b] + rb)
                sy, sx = py[b] - rb + 1, px[b] - rb + 1
                m = vis[y0:y1, x0:x1] == t + 1
                m &= self._stamp(rb)[y0 - sy : y1 - sy, x0 - sx : x1 - sx]
                m &= inb[y0:y1, x0:x1]
                pieces.append((s_idx, y0, y1, x0, x1, m))
        self._pieces = (free, pieces)
        return self._pieces

    def action_targets(self) -> np.ndarray:
        """``(A,)`` int16 outcome of every action: with an empty hand the index of the stack whose
        top is picked, with a full hand the index of the stack placed onto or ``len(stacks)`` for
        the ground; -1 for a rejected action."""
        free, pieces = self._action_pieces()
        size = self.size
        if free is None:
            out = np.full((size, size), -1, np.int16)
        else:
            # arithmetic, not out[free] = ...: a masked store over the whole image is ~10x slower
            out = free.astype(np.int16)
            out *= len(self._stacks) + 1
            out -= 1
        for s_idx, y0, y1, x0, x1, m in pieces:
            out[y0:y1, x0:x1][m] = s_idx
        return out.reshape(-1)


# ---------------------------------------------------------------------- rendering for people

# 3x5 bitmaps of the digits, to print stack heights on the pucks.
_DIGITS = {
    "0": "111101101101111",
    "1": "010110010010111",
    "2": "111001111100111",
    "3": "111001111001111",
    "4": "101101111001001",
    "5": "111100111001111",
    "6": "111100111101111",
    "7": "111001001001001",
    "8": "111101111101111",
    "9": "111101111001111",
}
# Fill colour by layer (ground first): a ramp from blue through orange to red and purple.
_LAYER_COLOURS = np.array(
    [(80, 140, 230), (245, 165, 40), (215, 50, 50), (150, 70, 200), (40, 170, 90), (120, 120, 120)], np.uint8
)


def _draw_text(canvas: np.ndarray, text: str, cy: int, cx: int, scale: int, colour: tuple[int, int, int]) -> None:
    """Write ``text`` in 3x5 digits centred at (cy, cx), clipped to the canvas."""
    width = (4 * len(text) - 1) * scale
    y0, x0 = cy - (5 * scale) // 2, cx - width // 2
    for k, ch in enumerate(text):
        bits = np.array([int(b) for b in _DIGITS[ch]], bool).reshape(5, 3)
        glyph = np.kron(bits, np.ones((scale, scale), bool))
        gy, gx = y0, x0 + 4 * k * scale
        ys, xs = np.nonzero(glyph)
        ys, xs = ys + gy, xs + gx
        keep = (ys >= 0) & (ys < canvas.shape[0]) & (xs >= 0) & (xs < canvas.shape[1])
        canvas[ys[keep], xs[keep]] = colour


def render_rgb(layout: PucksLayout, size: int, target_pixels: int = 448) -> np.ndarray:
    """Picture of a layout: pucks coloured by layer, each stack's height written on its top,
    a dark outline per puck (so lower pucks show under an overhanging top), and a side panel with
    the hand: an orange frame and the held puck at scale when holding, a grey frame when empty.

    :return: uint8 ``(H, W, 3)``, about ``target_pixels`` high.
    """
    f = max(1, int(round(target_pixels / size)))
    side = size * f
    panel = max(side // 4, 8)
    canvas = np.full((side, side + panel, 3), 235, np.uint8)
    canvas[:, side:] = 250
    yy = (np.arange(side) + 0.5) / f - 0.5  # upscaled pixel centres in world pixel coordinates
    line = 0.45  # outline width in world pixels

    def disc(cy: float, cx: float, r: float, colour, x_off: int = 0, width: int = side) -> None:
        xs = (np.arange(width) + 0.5) / f - 0.5
        d = np.sqrt((yy[:, None] - cy) ** 2 + (xs[None, :] - cx) ** 2)
        edge = r - 0.5  # the footprint d^2 < r^2 on integer pixels reaches about r - 0.5
        region = canvas[:, x_off : x_off + width]
        region[d < edge] = colour
        region[(d < edge) & (d >= edge - line)] = (30, 30, 30)

    for layer in range(max((len(s) for s in layout.stacks), default=0)):
        for s in layout.stacks:
            if layer < len(s):
                y, x, r = s[layer]
                disc(y, x, r, _LAYER_COLOURS[min(layer, len(_LAYER_COLOURS) - 1)])
    for s in layout.stacks:
        y, x, r = s[-1]
        scale = max(1, int(r * f * 0.9) // 5)
        _draw_text(canvas, str(len(s)), int((y + 0.5) * f), int((x + 0.5) * f), scale, (255, 255, 255))
    # hand panel
    frame = max(2, f)
    holding = layout.held is not None
    colour = (255, 140, 0) if holding else (170, 170, 170)
    canvas[:frame, side:] = colour
    canvas[-frame:, side:] = colour
    canvas[:, side : side + frame] = colour
    canvas[:, -frame:] = colour
    if holding:
        centre_x = (panel / 2) / f - 0.5
        disc((side / 2) / f - 0.5, centre_x, layout.held, (255, 215, 160), x_off=side, width=panel)
    return canvas
