"""Online Partition Iteration (Algorithms 2-4 of the paper).

The partition is a block id per transition. Starting from one block per distinct reward
(SplitRewards), each iteration trains a fresh classifier ``g`` on ``(state, action) -> block``,
projects every transition's next state to its key (the set of blocks ``g`` predicts for it
over all actions, Algorithm 3; a terminated next state gets the goal key), and splits every
block by "next state in state block c" for every state block c (Algorithms 2 and 4).

A key is a row of a boolean membership matrix over the blocks plus one goal column, so any
number of blocks works (no bit masks); ``np.unique`` over key rows gives the state blocks.

Stochastic dynamics (beyond the paper, ``OPIConfig.split="test"``). The paper's split
(``split="exact"``) assumes determinism: under noise one state-action pair lands in several
next-state blocks, and splitting by "next state in block c" tears the pair's transitions apart.
The test split instead treats a block's *members*, its transitions grouped by their
(state, action) pair, as samples of each member's distribution over (reward, next state
block), and splits a block only where a G-test of homogeneity (the likelihood-ratio test of
"every member has the same distribution", ``scipy.stats.chi2_contingency`` with
``lambda_="log-likelihood"``) rejects at level ``alpha``. It then splits the block in two
at the threshold on one category's per-member frequency that best separates its members (the
largest 2x2 G statistic), with T_a still requiring both parts to hold more than ``ta``
transitions; each part is tested again in the next round. It starts from one block, not one
block per reward, since the reward of a pair can depend on its outcome (a failed move into the
goal pays -1): rewards are part of the compared outcome. The G-test is chosen because it is the
likelihood-ratio test for exactly this multinomial homogeneity question, so its statistic adds
up over categories and blocks and it needs no per-category tuning; Fisher's exact test does not
scale to tables of hundreds of members, and the chi-squared approximation that both tests share
is kept honest by a small ``alpha``. Default 1e-6: ``alpha`` bounds the chance of a false split
per block and round, a run makes hundreds of such tests (70 blocks x 9 rounds in blocks world),
and one false split cascades (it changes the keys of every state with that pair), so at 1e-3
about one blocks-world run in 30 over-split to the cap (the four such runs were exact at 1e-6); true
differences here give p-values far below 1e-6 at a few dozen samples per pair.

What the test split does not do: where pairs never repeat (the continuous pucks world, whose
every observation is new), every member is a single transition, the homogeneity test has as
many free parameters as samples and cannot tell noise from structure, so blocks are not split
beyond what the test finds among single samples (in practice: hardly at all). There the
paper's rule (``split="exact"``) with T_a is the method; learning approximate homomorphisms
from non-repeating pairs would need a similarity between pairs (the classifier's), which the
test does not use.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal, NamedTuple

import numpy as np
from scipy.special import chdtrc

from opi_runner.arrays import unique_rows
from opi_runner.classifiers.base import StateActionClassifier
from opi_runner.experience import TransitionStore
from opi_runner.progress import progress_bar
from opi_runner.spaces_util import Observations, obs_len, obs_rows, obs_take

TaCounts = Literal["all", "confident", "certain"]
TA_COUNTS = ("all", "confident", "certain")
SplitRule = Literal["exact", "test"]
__all__ = [
    "IterationView",
    "OPIConfig",
    "OPIResult",
    "Projection",
    "online_partition_iteration",
    "project_states",
    "unique_rows",
]


@dataclass(frozen=True)
class OPIConfig:
    """Parameters of Online Partition Iteration; also the schema of the ``thresholds`` config
    group (:mod:`opi_runner.pipeline.schema`).

    :param ta: block size threshold T_a: a split is accepted only when both new blocks hold
        more than ``ta`` transitions.
    :param tc: confidence threshold T_c in [0, 1]: predictions with a lower confidence are
        left out of a state's key (a state none of whose predictions pass keeps them all).
    :param max_blocks: block cap (paper: 10 for the pucks world, 100 for blocks world).
    :param max_iterations: cap on the number of split rounds; a final classifier is trained
        on the last partition, so up to ``max_iterations + 1`` classifiers are trained.
    :param ta_counts: ``"all"`` counts every transition towards ``ta`` (the paper's
        wording); ``"confident"`` counts only transitions whose next-state confidence (the
        minimum over actions of the max class probability) is >= ``tc`` (the reference);
        ``"certain"`` counts only transitions whose next state's key is certain: every block
        is clearly present (its most probable action has probability >= ``tc``) or clearly
        absent (below ``certain_below``). A block whose best action falls between the two,
        as small action regions of the pucks world often do, makes a key that may lack it,
        and a group of such keys would otherwise pass T_a as a phantom split.
    :param certain_below: with ``ta_counts="certain"``: the probability under which a block's
        best action marks it absent, in [0, 1] (with ``tc <= certain_below`` every key is certain).
    :param projection_batch_size: states per ``predict_all_actions`` call.
    :param split: ``"exact"``: the paper's split by next state block (deterministic MDPs);
        ``"test"``: split a block only where a G-test says its members' (reward, next state
        block) distributions differ (stochastic MDPs; see the module docstring).
    :param alpha: level of the G-test of ``split="test"``, in (0, 1).
    """

    ta: int = 0
    tc: float = 0.0
    max_blocks: int = 10
    max_iterations: int = 50
    # One of TaCounts (typed str: OmegaConf, which checks the config against it, has no Literal).
    ta_counts: str = "all"
    certain_below: float = 0.5
    projection_batch_size: int = 256
    # One of SplitRule (typed str, as ta_counts).
    split: str = "exact"
    alpha: float = 1e-6

    def __post_init__(self) -> None:
        if isinstance(self.ta, bool) or not isinstance(self.ta, (int, np.integer)) or self.ta < 0:
            raise ValueError(f"ta must be an integer >= 0, got {self.ta!r}")
        if not 0.0 <= float(self.tc) <= 1.0:
            raise ValueError(f"tc must be in [0, 1], got {self.tc}")
        if self.max_blocks < 2:
            raise ValueError(f"max_blocks must be >= 2, got {self.max_blocks}")
        if self.max_iterations < 1:
            raise ValueError(f"max_iterations must be >= 1, got {self.max_iterations}")
        if self.ta_counts not in TA_COUNTS:
            raise ValueError(f"ta_counts must be 'all', 'confident' or 'certain', got {self.ta_counts!r}")
        if not 0.0 <= float(self.certain_below) <= 1.0:
            raise ValueError(f"certain_below must be in [0, 1], got {self.certain_below}")
        if self.projection_batch_size < 1:
            raise ValueError(f"projection_batch_size must be >= 1, got {self.projection_batch_size}")
        if self.split not in ("exact", "test"):
            raise ValueError(f"split must be 'exact' or 'test', got {self.split!r}")
        if isinstance(self.alpha, bool) or not isinstance(self.alpha, (int, float)) or not 0.0 < self.alpha < 1.0:
            raise ValueError(f"alpha must be a number in (0, 1), got {self.alpha!r}")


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
    :ivar stop_reason: ``"converged"``, ``"max_blocks"``, ``"max_iterations"``, or ``"fixed"``
        (``fixed_labels`` given: nothing was split).
    :ivar split: the split rule that found the partition (``OPIConfig.split``).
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
    split: str = "exact"

    @property
    def num_state_blocks(self) -> int:
        """Number of distinct keys (abstract states), the goal key included."""
        return int(len(self.keys))


class Projection(NamedTuple):
    """Keys of a batch of states (State Projection, Algorithm 3).

    :ivar membership: ``(n, num_blocks)`` bool, ``True`` where ``g`` predicts that block for
        some action of the state with confidence >= ``tc`` (all predictions when none passes).
    :ivar confidence: ``(n,)`` float32 min over actions of the confidence.
    :ivar certain: ``(n,)`` bool, every block's best action (its highest probability among the
        actions that predict it) is >= ``tc`` or below ``certain_below``: no block is in doubt.
    """

    membership: np.ndarray
    confidence: np.ndarray
    certain: np.ndarray


def project_states(
    classifier: StateActionClassifier,
    states: Observations,
    num_blocks: int,
    tc: float = 0.0,
    batch_size: int = 256,
    index: np.ndarray | None = None,
    certain_below: float | None = None,
) -> Projection:
    """State Projection (Algorithm 3): the key of every state.

    :param index: project only ``states[index]`` (saves copying large image batches).
    :param certain_below: a block whose best action has a lower probability is clearly absent
        (:attr:`Projection.certain`); None: not computed (every key reported certain), which
        saves a pass per block over every batch. A block's probability can reach 0.5 only where it is the
        most probable block, so the best confidence among the actions that predict it equals its
        highest probability over all actions wherever that matters (>= 0.5).
    """
    index = np.arange(obs_len(states)) if index is None else np.asarray(index, dtype=np.int64)
    n = len(index)
    membership = np.zeros((n, num_blocks), dtype=bool)
    confidence = np.ones(n, dtype=np.float32)
    certain = np.ones(n, dtype=bool)
    for begin in range(0, n, batch_size):
        end = min(begin + batch_size, n)
        blocks, conf = classifier.predict_all_actions(obs_take(states, index[begin:end]))
        keep = conf >= tc
        keep[~keep.any(axis=1)] = True  # no confident prediction: fall back to all of them
        rows = np.broadcast_to(np.arange(begin, end)[:, None], blocks.shape)
        membership[rows[keep], blocks[keep]] = True
        confidence[begin:end] = conf.min(axis=1)
        if certain_below is None:
            continue
        for block in np.unique(blocks):  # one pass per predicted block (K is small)
            best = np.where(blocks == block, conf, 0.0).max(axis=1)
            certain[begin:end] &= (best >= tc) | (best < certain_below)
    return Projection(membership, confidence, certain)


def _key_rows(membership: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Key rows with a trailing goal column; a goal row has only that column set."""
    rows = np.zeros((len(goal), membership.shape[1] + 1), dtype=bool)
    rows[:, :-1] = membership
    rows[goal] = False
    rows[goal, -1] = True
    return rows


# Observations at most this wide (feature vectors, state indices) are deduplicated before
# State Projection: tabular experience revisits its states constantly (10^5 Taxi transitions
# have 404 distinct next states); images never repeat exactly, so they are scored as they come.
TABULAR_WIDTH = 256


def _distinct_states(states: Observations, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(rep, rep_of)``: indices into ``states`` of the distinct states among ``states[index]``
    (the first of each) and, for every entry of ``index``, the position of its state in ``rep``.
    Observations wider than :data:`TABULAR_WIDTH` are all taken as distinct."""
    if obs_len(states) == 0 or len(index) == 0 or obs_rows(obs_take(states, index[:1])).shape[1] > TABULAR_WIDTH:
        return index, np.arange(len(index))
    _, rep_of = unique_rows(obs_rows(obs_take(states, index)))
    first = np.unique(rep_of, return_index=True)[1]
    return index[first], rep_of


def _next_key_rows(membership: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Key rows of the distinct live next states, then one goal row if any transition terminated."""
    rows = _key_rows(membership, np.zeros(len(membership), dtype=bool))
    if goal.any():
        rows = np.concatenate([rows, _key_rows(np.zeros((1, membership.shape[1]), dtype=bool), np.ones(1, bool))])
    return rows


def _transition_keys(row_keys: np.ndarray, goal: np.ndarray, live: np.ndarray, rep_of: np.ndarray) -> np.ndarray:
    """``(n,)`` key id of every transition's next state from the key ids of :func:`_next_key_rows`."""
    keys = np.empty(len(goal), dtype=np.int64)
    keys[live] = row_keys[rep_of]
    if goal.any():
        keys[goal] = row_keys[-1]
    return keys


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
    transitions; the part inside c gets a new id (new ids in the order of (c, b)). Stops when
    ``max_blocks`` is reached.

    Vectorised over blocks and keys (the same partition as looping over c, as Algorithm 4 is written):
    a part split off by c holds only next key c, so only the original blocks are split, each
    by its keys in increasing order, and a split of b by c sees the counted transitions of b
    with key c (``n_in``) against what is left of b (its counted transitions less those split
    off before c). The only sequential part is that remainder, so the scan runs over the rank
    of a key within its block, for all blocks at once.
    """
    labels = labels.copy()
    if num_blocks >= max_blocks:
        return labels, num_blocks
    # The (block, key) pairs of the counted transitions, sorted by block then key, with counts.
    codes, n_in = np.unique(labels[counted] * num_keys + next_keys[counted], return_counts=True)
    block, key = codes // num_keys, codes % num_keys
    starts = np.flatnonzero(np.r_[True, block[1:] != block[:-1]])
    sizes = np.diff(np.r_[starts, len(codes)])
    remaining = np.add.reduceat(n_in, starts) if len(codes) else np.zeros(0, dtype=np.int64)
    accept = np.zeros(len(codes), dtype=bool)
    for rank in range(int(sizes.max(initial=0))):
        group = np.flatnonzero(sizes > rank)  # blocks with a (rank+1)-th key
        entry = starts[group] + rank
        ok = (n_in[entry] > ta) & (remaining[group] - n_in[entry] > ta)
        accept[entry[ok]] = True
        remaining[group[ok]] -= n_in[entry[ok]]
    chosen = np.flatnonzero(accept)
    chosen = chosen[np.lexsort((block[chosen], key[chosen]))][: max_blocks - num_blocks]  # (c, b) order
    if chosen.size == 0:
        return labels, num_blocks
    split_codes = codes[chosen]
    order = np.argsort(split_codes)
    split_codes, new_ids = split_codes[order], num_blocks + order
    transition_codes = labels * num_keys + next_keys
    where = np.minimum(np.searchsorted(split_codes, transition_codes), len(split_codes) - 1)
    move = split_codes[where] == transition_codes  # counted or not, as the loop moves them
    labels[move] = new_ids[where[move]]
    return labels, num_blocks + int(chosen.size)


def g_test(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """G-test of homogeneity of a stack of contingency tables.

    :param counts: ``(..., r, k)`` counts: r samples (rows) over k outcomes.
    :return: ``(G, p)`` per table: the likelihood-ratio statistic ``2 sum O log(O / E)`` and
        its chi-squared p-value with ``(r' - 1)(k' - 1)`` degrees of freedom over the rows and
        columns that are not empty (p = 1 without any). The same statistic and p-value as
        ``scipy.stats.chi2_contingency(table, correction=False, lambda_="log-likelihood")``,
        for many tables at once.
    """
    counts = np.asarray(counts, dtype=np.float64)
    rows = counts.sum(axis=-1, keepdims=True)
    cols = counts.sum(axis=-2, keepdims=True)
    total = rows.sum(axis=-2, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        expected = rows * cols / total
        g = 2.0 * np.where(counts > 0, counts * np.log(counts / expected), 0.0).sum(axis=(-2, -1))
    df = ((rows[..., 0] > 0).sum(axis=-1) - 1) * ((cols[..., 0, :] > 0).sum(axis=-1) - 1)
    p = np.where(df > 0, chdtrc(np.maximum(df, 1), g), 1.0)  # chi2.sf without its overhead
    return g, p


def _merge_alike(pooled: np.ndarray, cluster: np.ndarray, level: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge the two clusters most alike while their G-test does not reject at ``level``."""
    while len(pooled) > 1:
        a, b = np.triu_indices(len(pooled), 1)
        _, p = g_test(np.stack([pooled[a], pooled[b]], axis=1))
        best = int(np.argmax(p))
        if p[best] < level:
            break
        keep, drop = int(a[best]), int(b[best])
        pooled[keep] += pooled[drop]
        pooled = np.delete(pooled, drop, axis=0)
        cluster = np.where(cluster == drop, keep, cluster)
        cluster[cluster > drop] -= 1
    return pooled, cluster


def _cluster_members(table: np.ndarray, level: float, max_rounds: int = 20) -> np.ndarray:
    """Group the members (rows of a members x outcomes count ``table``) into clusters of
    homogeneous outcome distributions; returns the cluster of every member.

    1. Seeding: members in decreasing order of their sample counts (the best estimated
       first) each join the cluster whose pooled counts they fit best (the largest G-test
       p-value) when that p-value is at least ``level``, else open a new cluster.
    2. Then, until nothing changes: every member moves to the cluster under whose pooled
       outcome distribution its counts are most likely (k-means for count vectors; a seed
       cluster founded by an unusual member is thereby emptied of the members that only
       tolerated it), empty clusters go, and the two clusters most alike are merged while
       their G-test does not reject at ``level`` (so clusters always differ significantly).
    """
    m, k = table.shape
    order = np.argsort(-table.sum(axis=1), kind="stable")
    pooled = np.zeros((0, k))
    cluster = np.empty(m, dtype=np.int64)
    for i in order:
        row = table[i]
        if len(pooled):
            _, p = g_test(np.stack([np.broadcast_to(row, pooled.shape), pooled], axis=1))
            best = int(np.argmax(p))
            if p[best] >= level:
                cluster[i] = best
                pooled[best] += row
                continue
        cluster[i] = len(pooled)
        pooled = np.vstack([pooled, row])
    pooled, cluster = _merge_alike(pooled, cluster, level)
    for _ in range(max_rounds):
        # Add-half smoothing: an outcome a cluster never showed is unlikely, not impossible.
        log_q = np.log((pooled + 0.5) / (pooled + 0.5).sum(axis=1, keepdims=True))
        moved = (table @ log_q.T).argmax(axis=1)
        _, moved = np.unique(moved, return_inverse=True)  # drop emptied clusters
        moved = moved.reshape(-1)
        pooled = np.zeros((int(moved.max()) + 1, k))
        np.add.at(pooled, moved, table)
        pooled, moved = _merge_alike(pooled, moved, level)
        if np.array_equal(moved, cluster):
            break
        cluster = moved
    return cluster


def _test_split_round(
    labels: np.ndarray,
    num_blocks: int,
    members: np.ndarray,
    outcomes: np.ndarray,
    counted: np.ndarray,
    ta: int,
    alpha: float,
    max_blocks: int,
) -> tuple[np.ndarray, int]:
    """Split every block whose members' outcome distributions differ (``split="test"``).

    :param members: ``(n,)`` member id (distinct state-action pair) of every transition.
    :param outcomes: ``(n,)`` outcome id (reward, next state key) of every transition.
    A block's members, counted on its counted transitions, are grouped by
    :func:`_cluster_members` at level ``alpha / members`` (Bonferroni over the block's members,
    so ``alpha`` bounds the chance that a homogeneous block is split in a round). The largest
    cluster keeps the block's id; every other cluster that holds more than ``ta`` counted
    transitions becomes a new block (T_a), smaller ones stay in the block. Stops at ``max_blocks``.
    """
    new_labels = labels.copy()
    for b in range(num_blocks):
        if num_blocks >= max_blocks:
            break
        rows = np.flatnonzero((labels == b) & counted)
        member_ids, member_of = np.unique(members[rows], return_inverse=True)
        _, outcome_of = np.unique(outcomes[rows], return_inverse=True)
        m, k = len(member_ids), int(outcome_of.max(initial=-1)) + 1
        if m < 2 or k < 2:
            continue
        table = np.bincount(member_of * k + outcome_of, minlength=m * k).reshape(m, k).astype(np.float64)
        cluster = _cluster_members(table, alpha / m)
        sizes = np.bincount(cluster, weights=table.sum(axis=1))
        for c in np.argsort(-sizes, kind="stable")[1:]:
            if sizes[c] <= ta or num_blocks >= max_blocks:
                continue
            # Every transition of the cluster's members moves, counted or not: a member stays whole.
            move = (labels == b) & np.isin(members, member_ids[cluster == c])
            new_labels[move] = num_blocks
            num_blocks += 1
    return new_labels, num_blocks


def pair_members(store: TransitionStore) -> np.ndarray:
    """``(n,)`` int64 id of every transition's distinct (state, action) pair: the members
    whose outcome distributions ``split="test"`` compares."""
    rows = np.concatenate([obs_rows(store.observations), store.actions.astype(np.float32)[:, None]], axis=1)
    return unique_rows(rows)[1]


def _iteration_seed(seed: int, iteration: int) -> int:
    return int(np.random.SeedSequence([seed, iteration]).generate_state(1)[0])


@dataclass(frozen=True)
class IterationView:
    """What one OPI iteration computed, for a ``diagnose`` callback of
    :func:`online_partition_iteration` (read-only; arrays are not copied).

    :ivar iteration: the iteration (0 = the classifier fitted on the reward split).
    :ivar labels: ``(n,)`` block of every transition: the partition the classifier was fitted on.
    :ivar num_blocks: number of blocks of that partition.
    :ivar next_membership: ``(n, num_blocks)`` bool key of every transition's next state (rows
        of terminated transitions are all False: the goal key).
    :ivar goal: ``(n,)`` bool, the next state is the goal (terminated).
    :ivar certain: ``(n,)`` bool, the next state's key is certain (:class:`Projection`; True
        for the goal).
    :ivar counted: ``(n,)`` bool, the transition counts toward T_a (``OPIConfig.ta_counts``).
    :ivar classifier: the classifier of this iteration.
    """

    iteration: int
    labels: np.ndarray
    num_blocks: int
    next_membership: np.ndarray
    goal: np.ndarray
    certain: np.ndarray
    counted: np.ndarray
    classifier: StateActionClassifier


Diagnose = Callable[[IterationView], dict[str, float]]


def online_partition_iteration(
    store: TransitionStore,
    make_classifier: Callable[[], StateActionClassifier],
    config: OPIConfig,
    seed: int,
    progress: bool = False,
    diagnose: Diagnose | None = None,
    fixed_labels: np.ndarray | None = None,
) -> OPIResult:
    """Partition the state-action pairs of ``store`` (Algorithm 2).

    :param store: the experience E.
    :param make_classifier: returns a fresh, untrained classifier (one per iteration).
    :param config: thresholds and caps.
    :param seed: seeds every classifier fit (same seed, same partition).
    :param progress: show a tqdm bar over iterations (only on a terminal: opi_runner.progress).
    :param diagnose: called after every iteration's State Projection; the metrics it returns
        join that iteration's ``trace`` entry (the pipeline scores keys against ground truth).
    :param fixed_labels: ``(n,)`` block of every transition: no split, one classifier fitted on
        this partition and its keys (the quotient of a known partition, for example the
        minimal homomorphism's: what planning can reach with this data and classifier).
    :raises ValueError: an empty dataset; a dataset with no rewarded transition (a single
        reward value and no terminated transition); more distinct rewards than
        ``config.max_blocks``; ``fixed_labels`` of another length or with negative ids.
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
    if config.split == "exact" and len(reward_values) > config.max_blocks and fixed_labels is None:
        raise ValueError(
            f"online_partition_iteration: the dataset has {len(reward_values)} distinct rewards, "
            f"more than max_blocks={config.max_blocks}"
        )
    reward_ids = labels
    if config.split == "test":
        # One block to start: rewards are outcomes compared by the test (module docstring).
        labels = np.zeros(n, dtype=np.int64)
        members = pair_members(store)
        # A member's transitions share its label, so the classifier is fitted on one row per
        # member: the same (state, action) -> block table, at the cost of the distinct pairs.
        fit_rows = np.unique(members, return_index=True)[1]
        fit_observations, fit_actions = obs_take(store.observations, fit_rows), store.actions[fit_rows]
    else:
        fit_rows, fit_observations, fit_actions = slice(None), store.observations, store.actions
    final, stop_reason = False, "converged"
    if fixed_labels is not None:
        labels = np.asarray(fixed_labels, dtype=np.int64).reshape(-1)
        if len(labels) != n or labels.min() < 0:
            raise ValueError(f"online_partition_iteration: fixed_labels must be {n} block ids >= 0")
        final, stop_reason = True, "fixed"
    num_blocks = int(labels.max()) + 1
    live = np.flatnonzero(~goal)
    # State Projection scores each distinct live next state once (``rep``), and keys are built
    # on those rows; ``rep_of`` maps every live transition to its distinct next state.
    rep, rep_of = _distinct_states(store.next_observations, live)

    trace: list[dict[str, Any]] = []
    bar = progress_bar(total=config.max_iterations, enabled=progress, desc="OPI")
    iteration = 0
    while True:
        started = time.perf_counter()
        classifier = make_classifier()
        metrics = classifier.fit(
            fit_observations, fit_actions, labels[fit_rows], num_blocks, seed=_iteration_seed(seed, iteration)
        )
        membership, rep_conf, rep_certain = project_states(
            classifier,
            store.next_observations,
            num_blocks,
            config.tc,
            config.projection_batch_size,
            rep,
            # Certainty costs a pass per block: only what counts it or diagnoses it pays.
            config.certain_below if config.ta_counts == "certain" or diagnose is not None else None,
        )
        next_conf = np.ones(n, dtype=np.float32)
        next_conf[live] = rep_conf[rep_of]
        next_rows = _next_key_rows(membership, goal)
        key_table, next_row_keys = unique_rows(next_rows)
        next_keys = _transition_keys(next_row_keys, goal, live, rep_of)
        entry = {"iteration": iteration, "num_blocks": num_blocks, "num_state_blocks": len(key_table)}
        entry.update({key: float(value) for key, value in metrics.items()})
        next_certain = np.ones(n, dtype=bool)
        next_certain[live] = rep_certain[rep_of]
        if config.ta_counts == "confident":
            counted = next_conf >= config.tc
        elif config.ta_counts == "certain":
            counted = next_certain
        else:
            counted = np.ones(n, dtype=bool)
        if diagnose is not None:
            next_membership = np.zeros((n, num_blocks), dtype=bool)
            next_membership[live] = membership[rep_of]
            view = IterationView(
                iteration, labels, num_blocks, next_membership, goal, next_certain, counted, classifier
            )
            entry.update({key: float(value) for key, value in diagnose(view).items()})
        if final:
            entry.update(splits=0, seconds=time.perf_counter() - started)
            trace.append(entry)
            break
        if config.split == "test":
            outcomes = reward_ids * len(key_table) + next_keys
            new_labels, new_num = _test_split_round(
                labels, num_blocks, members, outcomes, counted, config.ta, config.alpha, config.max_blocks
            )
        else:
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
    bar.finish()  # at the iterations run: OPI converged before max_iterations

    # Keys of the episodes' first states too (an abstract state may only ever be a start).
    starts = np.flatnonzero(store.is_start)
    start_membership = project_states(
        classifier, store.observations, num_blocks, config.tc, config.projection_batch_size, starts
    ).membership
    rows = np.concatenate([next_rows, _key_rows(start_membership, np.zeros(len(starts), dtype=bool))])
    key_table, key_ids = unique_rows(rows)
    start_keys = np.full(n, -1, dtype=np.int64)
    start_keys[starts] = key_ids[len(next_rows) :]
    next_keys = _transition_keys(key_ids[: len(next_rows)], goal, live, rep_of)
    goal_rows = np.flatnonzero(key_table[:, -1])
    if config.split == "test" or fixed_labels is not None:  # the estimated expected reward of each block
        block_rewards = np.bincount(labels, weights=store.rewards.astype(np.float64), minlength=num_blocks)
        block_rewards /= np.maximum(np.bincount(labels, minlength=num_blocks), 1)
    else:
        block_rewards = np.empty(num_blocks)
        block_rewards[labels] = store.rewards  # every block holds one reward value
    return OPIResult(
        block_labels=labels,
        num_blocks=num_blocks,
        block_rewards=block_rewards,
        classifier=classifier,
        keys=key_table[:, :-1].copy(),
        goal_key=int(goal_rows[0]) if goal_rows.size else -1,
        next_keys=next_keys,
        start_keys=start_keys,
        next_confidence=next_conf,
        trace=trace,
        converged=stop_reason in ("converged", "fixed"),
        stop_reason=stop_reason,
        split=config.split,
    )
