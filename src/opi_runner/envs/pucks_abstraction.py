"""The minimal MDP homomorphism of the pucks tasks: the ground truth OPI's partitions are scored
against (``partition/ari``) and the labels of the planning ceiling.

The continuous pucks world has no finite state set, but each task has a finite abstract
structure: what matters for the goal is the *state type* (hand empty or holding, the stack
heights and, for component and stairs, which pucks are linked) and the type an action leads
to. :func:`state_type` reads the type off an exact layout (``PucksWorldEnv.layout_rows``, kept
in every pucks dataset as ``next_layouts``); :func:`successors` lists, for a type, every
``(reward, next type)`` an action can reach, derived from the task's rules; and
:func:`minimal_homomorphism` refines the types into the coarsest reward-respecting stable
partition (bisimulation on the deterministic abstract MDP): a state-action block is a pair
``(reward, class of the next state)``, and two types are one abstract state when they offer
the same blocks. Rejected actions ("do nothing") lead back to the state's own type, so they
join the block of every action that leads to that class.

Stack 3, for example, has 4 live classes (hand empty with three ground pucks or with a 2-stack
and a ground puck; holding with two ground pucks or with a 2-stack) and 5 blocks: one per live
class an action leads to, plus the goal placement.

What is idealised: for component and stairs the successors of a type assume that every
combinatorially possible placement exists, for example that a held puck can always be placed so
that it links two unlinked pucks. In a given layout that placement may not fit (the two pucks
are too far apart), so such a state really offers fewer blocks; the labels of its transitions are
still right, only its set of blocks is smaller than its class's. Stack 2 and 3 and two stacks
have no such case (a ground placement and every stack placement always fit at the sizes used).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from functools import cached_property
from itertools import combinations

import numpy as np

from opi_runner.envs.pucks_world import GOAL_REWARD, TASKS, PucksWorldEnv

__all__ = [
    "PucksHomomorphism",
    "PucksTask",
    "StateType",
    "label_transitions",
    "layout_stacks",
    "DatasetTruth",
    "dataset_truth",
    "task_of",
    "minimal_homomorphism",
    "offered_blocks",
    "offered_blocks_of",
    "state_type",
    "successors",
]

# A ground puck's component (component task): the heights of the stacks whose bottoms it links,
# sorted high to low. A state's components are sorted too, so isomorphic layouts share a type.
Component = tuple[int, ...]


@dataclass(frozen=True, order=True)
class StateType:
    """The abstract type of a pucks state.

    :ivar holding: a puck is in the hand.
    :ivar heights: heights of the stacks on the table, high to low.
    :ivar links: the task's link structure: ``component``: the components of linked ground
        pucks, each the heights of its stacks (high to low), sorted; ``stairs``: ``(1,)`` when a
        ground puck is linked to the top of a 2-stack, else ``()``; other tasks ``()``.
    """

    holding: bool
    heights: tuple[int, ...]
    links: tuple = ()

    def describe(self) -> str:
        """A short readable name (``holding, 2+1, linked``)."""
        hand = "holding" if self.holding else "empty hand"
        text = f"{hand}, {'+'.join(map(str, self.heights)) or 'no puck'}"
        if self.links and isinstance(self.links[0], tuple):
            linked = [c for c in self.links if len(c) > 1]
            text += ", linked " + " ".join("-".join(map(str, c)) for c in linked) if linked else ", unlinked"
        elif self.links:
            text += ", stair"
        return text


@dataclass(frozen=True)
class PucksTask:
    """A pucks task whose minimal homomorphism :func:`minimal_homomorphism` derives.

    :param task: ``"stack"``, ``"two_stacks"``, ``"component"`` or ``"stairs"``.
    :param num_pucks: pucks in the world.
    :param goal_size: N of stack N / component N (default ``num_pucks``).
    """

    task: str
    num_pucks: int
    goal_size: int | None = None

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise ValueError(f"task must be one of {TASKS}, got {self.task!r}")
        if self.goal_size is None:
            object.__setattr__(self, "goal_size", self.num_pucks)
        # Link structures of more pucks are not determined by component sizes and stack heights
        # (a 3-puck component can be a path or a triangle, and removing a puck splits only one).
        if self.task in ("component", "stairs") and self.num_pucks > 3:
            raise NotImplementedError(
                f"the {self.task} ground truth is derived for up to 3 pucks, got {self.num_pucks}"
            )
        if self.task == "two_stacks" and self.num_pucks != 4:
            raise ValueError(f"two_stacks has 4 pucks, got {self.num_pucks}")

    def is_goal(self, t: StateType) -> bool:
        """The task's goal on a type (the env's ``goal_holds``)."""
        if self.task == "stack":
            return max(t.heights, default=0) >= self.goal_size
        if self.task == "two_stacks":
            return not t.holding and t.heights == (2, 2)
        if self.task == "component":
            return max((len(c) for c in t.links), default=0) >= self.goal_size
        return t.heights.count(2) == 1 and max(t.heights) == 2 and bool(t.links)  # stairs

    def starts(self) -> list[StateType]:
        """Every type a start can have: all pucks on the ground, hand empty, goal not met."""
        ones = (1,) * self.num_pucks
        if self.task != "component":
            types = [StateType(False, ones, ())]
        else:
            types = [StateType(False, ones, _canonical(parts)) for parts in _groupings(list(ones))]
        return [t for t in types if not self.is_goal(t)]


def _canonical(components: Iterable[Iterable[int]]) -> tuple[Component, ...]:
    return tuple(sorted((tuple(sorted(c, reverse=True)) for c in components), reverse=True))


def _groupings(items: list[int]) -> list[list[list[int]]]:
    """Every way to split ``items`` into groups (set partitions; duplicates are fine)."""
    if not items:
        return [[]]
    first, rest = items[0], items[1:]
    out = []
    for grouping in _groupings(rest):
        out.append([[first], *grouping])
        for i in range(len(grouping)):
            out.append([*grouping[:i], [first, *grouping[i]], *grouping[i + 1 :]])
    return out


def _sorted_heights(heights: Iterable[int]) -> tuple[int, ...]:
    return tuple(sorted((h for h in heights if h > 0), reverse=True))


def successors(task: PucksTask, t: StateType) -> set[tuple[float, StateType]]:
    """Every ``(reward, next type)`` that an action of a state of type ``t`` can reach, the
    rejected actions' ``(0, t)`` included; empty for a goal type (terminal)."""
    if task.is_goal(t):
        return set()
    nexts: set[StateType] = {t}
    heights = list(t.heights)
    if task.task == "component":
        nexts |= _component_successors(t)
    elif not t.holding:  # pick the top of a stack of each height
        for h in set(heights):
            rest = list(heights)
            rest[rest.index(h)] = h - 1
            nexts.add(StateType(True, _sorted_heights(rest), ()))
    else:  # place on the ground or on a stack of each height
        options = [[*heights, 1]]
        for h in set(heights):
            grown = list(heights)
            grown[grown.index(h)] = h + 1
            options.append(grown)
        for option in options:
            after = _sorted_heights(option)
            nexts.add(StateType(False, after, ()))
            # stairs: a new single or a new 2-stack top can be placed linked to the other part
            if task.task == "stairs" and after.count(2) == 1 and 1 in after and max(after) == 2:
                nexts.add(StateType(False, after, (1,)))
    return {(GOAL_REWARD if task.is_goal(n) else 0.0, n) for n in nexts}


def _component_successors(t: StateType) -> set[StateType]:
    components = [list(c) for c in t.links]
    out: set[StateType] = set()
    if not t.holding:
        for ci, comp in enumerate(components):
            for h in set(comp):
                rest = [list(c) for c in components]
                if h > 1:  # the bottom stays: the links too
                    rest[ci][rest[ci].index(h)] = h - 1
                else:  # a ground puck leaves; a component of <= 2 stays connected (3 pucks at most)
                    rest[ci].remove(1)
                    rest = [c for c in rest if c]
                after = _canonical(rest)
                out.add(StateType(True, _sorted_heights(h for c in after for h in c), after))
        return out
    # Place on a stack: its bottom's links do not change.
    for ci, comp in enumerate(components):
        for h in set(comp):
            grown = [list(c) for c in components]
            grown[ci][grown[ci].index(h)] = h + 1
            after = _canonical(grown)
            out.add(StateType(False, _sorted_heights(h for c in after for h in c), after))
    # Place on the ground, linked to any set of the components (idealised: every set fits).
    for k in range(len(components) + 1):
        for chosen in combinations(range(len(components)), k):
            merged = [1] + [h for i in chosen for h in components[i]]
            after = _canonical([merged] + [components[i] for i in range(len(components)) if i not in chosen])
            out.add(StateType(False, _sorted_heights(h for c in after for h in c), after))
    return out


@dataclass(frozen=True)
class PucksHomomorphism:
    """The minimal homomorphism of a task on its abstract types.

    :ivar task: the task.
    :ivar types: every reachable type, sorted.
    :ivar state_class: class (abstract state) of every type; goal types share one class.
    :ivar goal_class: the class of the goal types.
    :ivar blocks: block ``b`` is the pair ``blocks[b] = (reward, next class)``.
    :ivar class_blocks: ``(num_classes, num_blocks)`` bool, the blocks a state of each class
        offers (its key); the goal class offers none.
    """

    task: PucksTask
    types: tuple[StateType, ...]
    state_class: dict[StateType, int]
    goal_class: int
    blocks: tuple[tuple[float, int], ...]
    class_blocks: np.ndarray

    @property
    def num_blocks(self) -> int:
        return len(self.blocks)

    @property
    def num_classes(self) -> int:
        return int(self.class_blocks.shape[0])

    def block_of(self, reward: float, next_type: StateType) -> int:
        """The block of an action that pays ``reward`` and leads to a state of ``next_type``."""
        return self._block_index[(float(reward), self.state_class[next_type])]

    @cached_property
    def _block_index(self) -> dict[tuple[float, int], int]:
        return {pair: b for b, pair in enumerate(self.blocks)}

    def block_names(self) -> list[str]:
        """A readable name per block: where it leads (the types of its next class)."""
        names = []
        for reward, cls in self.blocks:
            members = [t.describe() for t in self.types if self.state_class[t] == cls]
            names.append(
                "goal"
                if cls == self.goal_class
                else f"-> {' or '.join(members)}" + (f" (r {reward:g})" if reward else "")
            )
        return names


def minimal_homomorphism(task: PucksTask) -> PucksHomomorphism:
    """Refine the task's reachable types into the coarsest stable reward-respecting partition."""
    seen: set[StateType] = set()
    frontier = task.starts()
    while frontier:
        t = frontier.pop()
        if t in seen:
            continue
        seen.add(t)
        frontier.extend(n for _, n in successors(task, t) if n not in seen)
    types = tuple(sorted(seen))
    succ = {t: successors(task, t) for t in types}
    # Classes: start with goal vs live, split by the set of (reward, next class) until stable.
    cls = {t: int(task.is_goal(t)) for t in types}
    while True:
        signature = {t: (task.is_goal(t), frozenset((r, cls[n]) for r, n in succ[t])) for t in types}
        ids: dict = {}
        new = {t: ids.setdefault(signature[t], len(ids)) for t in types}
        if len(ids) == len(set(cls.values())):
            break
        cls = new
    # Stable ids: classes numbered by their smallest type, blocks sorted by (reward, class).
    order = sorted(set(cls.values()), key=lambda c: min(t for t in types if cls[t] == c))
    renumber = {c: i for i, c in enumerate(order)}
    state_class = {t: renumber[cls[t]] for t in types}
    goal_types = [t for t in types if task.is_goal(t)]
    goal_class = state_class[goal_types[0]] if goal_types else -1
    blocks = tuple(sorted({(r, state_class[n]) for t in types for r, n in succ[t]}))
    index = {pair: b for b, pair in enumerate(blocks)}
    class_blocks = np.zeros((len(order), len(blocks)), dtype=bool)
    for t in types:
        for r, n in succ[t]:
            class_blocks[state_class[t], index[(r, state_class[n])]] = True
    return PucksHomomorphism(task, types, state_class, goal_class, blocks, class_blocks)


def state_type(task: PucksTask, rows: np.ndarray, link_slack: float) -> StateType:
    """The type of a layout, ``rows`` as :meth:`PucksWorldEnv.layout_rows` gives them
    (``(stack, level, y, x, radius)`` per puck, the held puck's stack -1)."""
    rows = np.asarray(rows, dtype=np.int64)
    on_table = rows[rows[:, 0] >= 0]
    holding = bool((rows[:, 0] < 0).any())
    stack_ids = np.unique(on_table[:, 0])
    heights = {int(s): int((on_table[:, 0] == s).sum()) for s in stack_ids}
    sorted_heights = _sorted_heights(heights.values())
    if task.task == "component":
        bottoms = on_table[on_table[:, 1] == 0]
        parent = list(range(len(bottoms)))

        def find(i: int) -> int:
            while parent[i] != i:
                i = parent[i]
            return i

        for i, j in combinations(range(len(bottoms)), 2):
            if _linked(bottoms[i], bottoms[j], link_slack):
                parent[find(i)] = find(j)
        groups: dict[int, list[int]] = {}
        for i, bottom in enumerate(bottoms):
            groups.setdefault(find(i), []).append(heights[int(bottom[0])])
        return StateType(holding, sorted_heights, _canonical(groups.values()))
    if task.task == "stairs":
        tops = [on_table[(on_table[:, 0] == s) & (on_table[:, 1] == 1)][0] for s, h in heights.items() if h == 2]
        singles = [on_table[on_table[:, 0] == s][0] for s, h in heights.items() if h == 1]
        stair = any(_linked(top, single, link_slack) for top in tops for single in singles)
        return StateType(holding, sorted_heights, (1,) if stair else ())
    return StateType(holding, sorted_heights, ())


def _linked(a: np.ndarray, b: np.ndarray, slack: float) -> bool:
    """The env's link: centre distance <= r_a + r_b + slack (rows ``(stack, level, y, x, r)``)."""
    return bool((a[2] - b[2]) ** 2 + (a[3] - b[3]) ** 2 <= (a[4] + b[4] + slack) ** 2)


def label_transitions(
    homomorphism: PucksHomomorphism, next_layouts: np.ndarray, rewards: np.ndarray, link_slack: float
) -> tuple[np.ndarray, np.ndarray]:
    """Ground truth of a dataset: the block of every transition and the class of its next state.

    :param next_layouts: ``(n, num_pucks, 5)`` layouts of the next states (``next_layouts``).
    :param rewards: ``(n,)`` rewards.
    :return: ``(blocks, next_classes)``, ``(n,)`` int64 each.
    """
    task = homomorphism.task
    cache: dict[bytes, int] = {}
    next_classes = np.empty(len(next_layouts), dtype=np.int64)
    for i, rows in enumerate(np.asarray(next_layouts)):
        key = rows.tobytes()
        if key not in cache:
            cache[key] = homomorphism.state_class[state_type(task, rows, link_slack)]
        next_classes[i] = cache[key]
    index = homomorphism._block_index
    blocks = np.array([index[(float(r), int(c))] for r, c in zip(rewards, next_classes)], dtype=np.int64)
    return blocks, next_classes


def layout_stacks(rows: np.ndarray) -> tuple[list[list[tuple[int, int, int]]], int | None]:
    """``(stacks, held)`` of layout rows, as :meth:`PucksWorldEnv.set_layout` takes them."""
    rows = np.asarray(rows, dtype=np.int64)
    stacks = []
    for s in np.unique(rows[rows[:, 0] >= 0, 0]):
        members = rows[rows[:, 0] == s]
        stacks.append([(int(y), int(x), int(r)) for _, _, y, x, r in members[np.argsort(members[:, 1])]])
    held = rows[rows[:, 0] < 0]
    return stacks, (int(held[0, 4]) if len(held) else None)


def offered_blocks(homomorphism: PucksHomomorphism, env: PucksWorldEnv, rows: np.ndarray) -> np.ndarray:
    """``(num_blocks,)`` bool: the blocks that the actions of this very layout reach, the key a
    perfect classifier gives it. A subset of its class's ``class_blocks``: here a placement the
    class allows may not fit (module docstring). ``env`` is a pucks env of the dataset's size and
    link slack; its state is replaced.

    Every pixel's next state is one of few layouts: a pick takes a stack's top; a placement's
    outcome depends on the stack (or ground) it lands on and on which pucks it links, so the
    pixels are grouped by (target, links to every puck) and one pixel of each group is played.
    """
    task = homomorphism.task
    stacks, held = layout_stacks(rows)
    env.set_layout(stacks, held)
    own = state_type(task, rows, env.link_slack)
    offered = np.zeros(homomorphism.num_blocks, dtype=bool)
    if task.is_goal(own):
        return offered
    index = homomorphism._block_index
    offered[index[(0.0, homomorphism.state_class[own])]] = True  # "do nothing" is always there
    targets = env.action_targets()
    size = env.size
    if held is None:
        groups = targets
    else:
        yy, xx = np.divmod(np.arange(size * size), size)
        links = np.zeros(size * size, dtype=np.int64)
        table = [p for stack in stacks for p in stack]
        for bit, (y, x, r) in enumerate(table):
            near = (yy - y) ** 2 + (xx - x) ** 2 <= (held + r + env.link_slack) ** 2
            links |= near.astype(np.int64) << bit
        groups = (targets.astype(np.int64) + 1) << len(table) | links
        groups[targets < 0] = -1
    for group in np.unique(groups[groups >= 0]):
        pixel = int(np.flatnonzero(groups == group)[0])
        env.set_layout(stacks, held)
        _, reward, _, _, info = env.step(pixel)
        offered[index[(float(reward), homomorphism.state_class[state_type(task, info["layout"], env.link_slack)])]] = (
            True
        )
    return offered


def offered_blocks_of(homomorphism: PucksHomomorphism, env: PucksWorldEnv, layouts: np.ndarray) -> np.ndarray:
    """:func:`offered_blocks` of every layout in ``layouts`` (``(n, num_pucks, 5)``), each
    distinct layout played once: ``(n, num_blocks)`` bool."""
    layouts = np.asarray(layouts)
    flat = layouts.reshape(len(layouts), -1)
    distinct, inverse = np.unique(flat, axis=0, return_inverse=True)
    keys = np.stack([offered_blocks(homomorphism, env, row.reshape(layouts.shape[1:])) for row in distinct])
    return keys[inverse.reshape(-1)]


@dataclass(frozen=True)
class DatasetTruth:
    """The ground truth of a pucks dataset (:func:`dataset_truth`).

    :ivar homomorphism: the task's minimal homomorphism.
    :ivar blocks: ``(n,)`` block of every transition (``partition/ari`` is scored against it).
    :ivar next_classes: ``(n,)`` abstract state of every next state.
    :ivar next_offered: ``(n, num_blocks)`` bool, the blocks every next state really offers
        (:func:`offered_blocks`; all False for the goal): the keys a perfect classifier projects.
    """

    homomorphism: PucksHomomorphism
    blocks: np.ndarray
    next_classes: np.ndarray
    next_offered: np.ndarray


def task_of(env: object) -> PucksTask | None:
    """The :class:`PucksTask` of a pucks env whose minimal homomorphism is derived, else None."""
    base = getattr(env, "unwrapped", env)
    if not isinstance(base, PucksWorldEnv):
        return None
    try:
        return PucksTask(base.task, base.num_pucks, base.goal_size)
    except (NotImplementedError, ValueError):
        return None


def dataset_truth(
    env: PucksWorldEnv, next_layouts: np.ndarray, rewards: np.ndarray, offered: bool = True
) -> DatasetTruth:
    """Label a dataset of ``env``'s task from its next layouts.

    :param offered: also play every distinct next layout's actions (``next_offered``; about
        1.5 ms a layout at 56 px), else ``next_offered`` is its class's blocks.
    :raises NotImplementedError: a task whose ground truth is not derived (component with 4 pucks).
    """
    task = task_of(env)
    if task is None:
        raise NotImplementedError(
            f"no minimal homomorphism is derived for the pucks task {env.task!r} of {env.num_pucks}"
        )
    homomorphism = minimal_homomorphism(task)
    blocks, next_classes = label_transitions(homomorphism, next_layouts, rewards, env.link_slack)
    if offered:
        probe = PucksWorldEnv(
            task=env.task,
            num_pucks=env.num_pucks,
            num_cells=env.num_cells,
            cell_size=env.cell_size,
            radius_range=env.radius_range,
            link_slack=env.link_slack,
            goal_size=env.goal_size,
        )
        next_offered = offered_blocks_of(homomorphism, probe, next_layouts)
    else:
        next_offered = homomorphism.class_blocks[next_classes]
    return DatasetTruth(homomorphism, blocks, next_classes, next_offered)


def describe(task: PucksTask) -> str:
    """The homomorphism as markdown: its abstract states (their types) and blocks."""
    hom = minimal_homomorphism(task)
    lines = [
        f"{task.task} with {task.num_pucks} pucks: {hom.num_classes} abstract states (goal included), "
        f"{hom.num_blocks} blocks",
        "",
        "| block | reward | leads to |",
        "|---|---|---|",
    ]
    for b, ((reward, _), name) in enumerate(zip(hom.blocks, hom.block_names())):
        lines.append(f"| {b} | {reward:g} | {name.removeprefix('-> ').split(' (r')[0]} |")
    return "\n".join(lines)


if __name__ == "__main__":  # python -m opi_runner.envs.pucks_abstraction stack 3
    import sys

    print(describe(PucksTask(sys.argv[1], int(sys.argv[2]))))
