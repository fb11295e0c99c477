"""Online Partition Iteration (Algorithms 2-4 of the paper).

The partition is a block id per transition. Starting from one block per distinct reward
(SplitRewards), each iteration trains a fresh classifier ``g`` on ``(state, action) -> block``,
projects every transition's next state to its key (the set of blocks ``g`` predicts for it
over all actions, Algorithm 3; a terminated next state gets the goal key), and splits every
block by "next state in state block c" for every state block c (Algorithms 2 and 4).

A key is a row of a boolean membership matrix over the blocks plus one goal column, so any
number of blocks works (no bit masks); ``np.unique`` over key rows gives the state blocks.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from opi_runner.classifiers.base import StateActionClassifier
from opi_runner.experience import TransitionStore
from opi_runner.progress import progress_bar
from opi_runner.spaces_util import Observations, obs_len, obs_take

TaCounts = Literal["all", "confident"]


@dataclass(frozen=True)
class OPIConfig:
    """Parameters of Online Partition Iteration.

    :param ta: block size threshold T_a: a split is accepted only when both new blocks hold
        more than ``ta`` transitions.
    :param tc: confidence threshold T_c in [0, 1]: predictions with a lower confidence are
        left out of a state's key (a state none of whose predictions pass keeps them all).
    :param max_blocks: block cap (paper: 10 for the pucks world, 100 for blocks world).
    :param max_iterations: cap on the number of split rounds; a final classifier is trained
        on the last partition, so up to ``max_iterations + 1`` classifiers are trained.
    :param ta_counts: ``"all"`` counts every transition towards ``ta`` (the paper's
        wording); ``"confident"`` counts only transitions whose next-state confidence (the
        minimum over actions of the max class probability) is >= ``tc`` (the reference).
    :param projection_batch_size: states per ``predict_all_actions`` call.
    """

    ta: int = 0
    tc: float = 0.0
    max_blocks: int = 10
    max_iterations: int = 50
    ta_counts: TaCounts = "all"
    projection_batch_size: int = 256

    def __post_init__(self) -> None:
        if isinstance(self.ta, bool) or not isinstance(self.ta, (int, np.integer)) or self.ta < 0:
            raise ValueError(f"ta must be an integer >= 0, got {self.ta!r}")
        if not 0.0 <= float(self.tc) <= 1.0:
            raise ValueError(f"tc must be in [0, 1], got {self.tc}")
        if self.max_blocks < 2:
            raise ValueError(f"max_blocks must be >= 2, got {self.max_blocks}")
        if self.max_iterations < 1:
            raise ValueError(f"max_iterations must be >= 1, got {self.max_iterations}")
        if self.ta_counts not in ("all", "confident"):
            raise ValueError(f"ta_counts must be 'all' or 'confident', got {self.ta_counts!r}")
        if self.projection_batch_size < 1:
            raise ValueError(f"projection_batch_size must be >= 1, got {self.projection_batch_size}")


@dataclass
class OPIResult:
    """The partition found by OPI and everything needed to build its quotient MDP.

    :ivar block_labels: ``(n,)`` int64 state-action block of every transition.
    :ivar num_blocks: number of state-action blocks K.
    :ivar block_rewards: ``(K,)`` float64 reward of each block.
    :ivar classifier: the classifier trained on the final partition.
    :ivar keys: ``(m, K)`` bool table of distinct state keys: row k holds the blocks of
        abstract state k. The goal key's row is all False.
    :ivar goal_key: id of the goal key in ``keys``, -1 when no transition terminated.
    :ivar next_keys: ``(n,)`` int64 key id of every transition's next state.
    :ivar start_keys: ``(n,)`` int64 key id of the state of every transition whose state
        began an episode (``store.is_start``), -1 elsewhere.
    :ivar next_confidence: ``(n,)`` float32 confidence of every next state's key (min over
        actions of the max class probability; 1 for the goal).
    :ivar trace: one dict per trained classifier: iteration, num_blocks (of the partition it
        was trained on), num_state_blocks (distinct next-state keys it projects),
        the classifier's metrics, splits (blocks added by that round), seconds.
    :ivar converged: True when the partition stopped changing (not stopped by a cap).
    :ivar stop_reason: ``"converged"``, ``"max_blocks"`` or ``"max_iterations"``.
    """

    block_labels: np.ndarray
    num_blocks: int
    block_rewards: np.ndarray
    classifier: StateActionClassifier
    keys: np.ndarray
    goal_key: int
    next_keys: np.ndarray
    start_keys: np.ndarray
    next_confidence: np.ndarray
    trace: list[dict[str, Any]] = field(default_factory=list)
    converged: bool = True
    stop_reason: str = "converged"

    @property
    def num_state_blocks(self) -> int:
        """Number of distinct keys (abstract states), the goal key included."""
        return int(len(self.keys))


def project_states(
    classifier: StateActionClassifier,
    states: Observations,
    num_blocks: int,
    tc: float = 0.0,
    batch_size: int = 256,
    index: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """State Projection (Algorithm 3): the key of every state.

    :param index: project only ``states[index]`` (saves copying large image batches).
    :return: ``(membership, confidence)``: ``(n, num_blocks)`` bool, ``True`` where ``g``
        predicts that block for some action of the state with confidence >= ``tc`` (all
        predictions when none passes), and ``(n,)`` float32 min over actions of the
        confidence.
    """
    index = np.arange(obs_len(states)) if index is None else np.asarray(index, dtype=np.int64)
    n = len(index)
    membership = np.zeros((n, num_blocks), dtype=bool)
    confidence = np.ones(n, dtype=np.float32)
    for begin in range(0, n, batch_size):
        end = min(begin + batch_size, n)
        blocks, conf = classifier.predict_all_actions(obs_take(states, index[begin:end]))
        keep = conf >= tc
        keep[~keep.any(axis=1)] = True  # no confident prediction: fall back to all of them
        rows = np.broadcast_to(np.arange(begin, end)[:, None], blocks.shape)
        membership[rows[keep], blocks[keep]] = True
        confidence[begin:end] = conf.min(axis=1)
    return membership, confidence


def unique_rows(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(rows, axis=0, return_inverse=True)`` for a 2-D bool array, in the same
    lexicographic order, via packed bits and ``lexsort`` (much faster for many rows)."""
    rows = np.asarray(rows, dtype=bool)
    n, width = rows.shape
    if n == 0:
        return rows.copy(), np.zeros(0, dtype=np.int64)
    packed = np.packbits(rows, axis=1)  # first column = most significant bit: order kept
    order = np.lexsort(packed.T[::-1])
    sorted_rows = packed[order]
    new = np.ones(n, dtype=bool)
    new[1:] = np.any(sorted_rows[1:] != sorted_rows[:-1], axis=1)
    group = np.cumsum(new) - 1
    inverse = np.empty(n, dtype=np.int64)
    inverse[order] = group
    table = np.unpackbits(sorted_rows[new], axis=1, count=width).astype(bool)
    return table, inverse


def _key_rows(membership: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Key rows with a trailing goal column; a goal row has only that column set."""
    rows = np.zeros((len(goal), membership.shape[1] + 1), dtype=bool)
    rows[:, :-1] = membership
    rows[goal] = False
    rows[goal, -1] = True
    return rows


def _split_round(
    labels: np.ndarray,
    num_blocks: int,
    next_keys: np.ndarray,
    num_keys: int,
    counted: np.ndarray,
    ta: int,
    max_blocks: int,
) -> tuple[np.ndarray, int]:
    """Split every block by "next state in state block c" for c = 0, 1, ... (Algorithm 4).

    A split of block b by c is accepted when both parts hold more than ``ta`` counted
    transitions; the part inside c gets a new id. Stops when ``max_blocks`` is reached.
    """
    labels = labels.copy()
    for c in range(num_keys):
        if num_blocks >= max_blocks:
            break
        in_c = next_keys == c
        n_in = np.bincount(labels[in_c & counted], minlength=num_blocks)
        n_out = np.bincount(labels[~in_c & counted], minlength=num_blocks)
        split = np.flatnonzero((n_in > ta) & (n_out > ta))[: max_blocks - num_blocks]
        if split.size == 0:
            continue
        new_id = np.full(num_blocks, -1, dtype=np.int64)
        new_id[split] = num_blocks + np.arange(split.size)
        move = in_c & (new_id[labels] >= 0)
        labels[move] = new_id[labels[move]]
        num_blocks += int(split.size)
    return labels, num_blocks


def _iteration_seed(seed: int, iteration: int) -> int:
    return int(np.random.SeedSequence([seed, iteration]).generate_state(1)[0])


def online_partition_iteration(
    store: TransitionStore,
    make_classifier: Callable[[], StateActionClassifier],
    config: OPIConfig,
    seed: int,
    progress: bool = False,
) -> OPIResult:
    """Partition the state-action pairs of ``store`` (Algorithm 2).

    :param store: the experience E.
    :param make_classifier: returns a fresh, untrained classifier (one per iteration).
    :param config: thresholds and caps.
    :param seed: seeds every classifier fit (same seed, same partition).
    :param progress: show a tqdm bar over iterations (only on a terminal: opi_runner.progress).
    :raises ValueError: an empty dataset; a dataset with no rewarded transition (a single
        reward value and no terminated transition); more distinct rewards than
        ``config.max_blocks``.
    """
    n = len(store)
    if n == 0:
        raise ValueError("online_partition_iteration: the dataset is empty")
    reward_values, labels = np.unique(store.rewards.astype(np.float64), return_inverse=True)
    labels = labels.astype(np.int64).reshape(-1)
    goal = store.terminated
    if len(reward_values) == 1 and not goal.any():
        raise ValueError(
            f"online_partition_iteration: no rewarded transition (every one of the {n} rewards is "
            f"{reward_values[0]:g} and none terminates); collect more experience"
        )
    if len(reward_values) > config.max_blocks:
        raise ValueError(
            f"online_partition_iteration: the dataset has {len(reward_values)} distinct rewards, "
            f"more than max_blocks={config.max_blocks}"
        )
    num_blocks = len(reward_values)
    live = np.flatnonzero(~goal)

    trace: list[dict[str, Any]] = []
    stop_reason = "converged"
    final = False
    bar = progress_bar(total=config.max_iterations, enabled=progress, desc="OPI")
    iteration = 0
    while True:
        started = time.perf_counter()
        classifier = make_classifier()
        metrics = classifier.fit(
            store.observations, store.actions, labels, num_blocks, seed=_iteration_seed(seed, iteration)
        )
        membership, live_conf = project_states(
            classifier, store.next_observations, num_blocks, config.tc, config.projection_batch_size, live
        )
        next_conf = np.ones(n, dtype=np.float32)
        next_conf[live] = live_conf
        full_membership = np.zeros((n, num_blocks), dtype=bool)
        full_membership[live] = membership
        key_table, next_keys = unique_rows(_key_rows(full_membership, goal))
        entry = {"iteration": iteration, "num_blocks": num_blocks, "num_state_blocks": len(key_table)}
        entry.update({key: float(value) for key, value in metrics.items()})
        if final:
            entry.update(splits=0, seconds=time.perf_counter() - started)
            trace.append(entry)
            break
        counted = np.ones(n, dtype=bool) if config.ta_counts == "all" else next_conf >= config.tc
        new_labels, new_num = _split_round(
            labels, num_blocks, next_keys, len(key_table), counted, config.ta, config.max_blocks
        )
        entry.update(splits=new_num - num_blocks, seconds=time.perf_counter() - started)
        trace.append(entry)
        bar.update(1)
        bar.set_postfix(blocks=new_num, state_blocks=len(key_table))
        if new_num == num_blocks:
            break  # unchanged: this classifier and these keys belong to the final partition
        labels, num_blocks = new_labels, new_num
        iteration += 1
        if num_blocks >= config.max_blocks:
            stop_reason, final = "max_blocks", True
        elif iteration >= config.max_iterations:
            stop_reason, final = "max_iterations", True
        # final: retrain and project once more so classifier and keys match the partition.
    bar.close()

    # Keys of the episodes' first states too (an abstract state may only ever be a start).
    starts = np.flatnonzero(store.is_start)
    start_membership, _ = project_states(
        classifier, store.observations, num_blocks, config.tc, config.projection_batch_size, starts
    )
    rows = np.concatenate(
        [_key_rows(full_membership, goal), _key_rows(start_membership, np.zeros(len(starts), dtype=bool))]
    )
    key_table, key_ids = unique_rows(rows)
    start_keys = np.full(n, -1, dtype=np.int64)
    start_keys[starts] = key_ids[n:]
    goal_rows = np.flatnonzero(key_table[:, -1])
    block_rewards = np.empty(num_blocks)
    block_rewards[labels] = store.rewards  # every block holds one reward value
    return OPIResult(
        block_labels=labels,
        num_blocks=num_blocks,
        block_rewards=block_rewards,
        classifier=classifier,
        keys=key_table[:, :-1].copy(),
        goal_key=int(goal_rows[0]) if goal_rows.size else -1,
        next_keys=key_ids[:n].astype(np.int64),
        start_keys=start_keys,
        next_confidence=next_conf,
        trace=trace,
        converged=stop_reason == "converged",
        stop_reason=stop_reason,
    )
