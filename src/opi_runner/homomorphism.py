"""The exact minimal MDP homomorphism of a fully known MDP, and scores of learned partitions.

:func:`minimal_partition` is Partition Iteration on an :class:`ExactModel` (Givan et al.
2003, adapted to homomorphisms by Ravindran 2004): the coarsest reward-respecting partition
of the state-action pairs with the stochastic substitution property (Definitions 4, 5),
for a deterministic or a stochastic MDP. It is the ground truth that OPI's learned partitions
are scored against.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sklearn.metrics import adjusted_rand_score, normalized_mutual_info_score
from sklearn.metrics.cluster import contingency_matrix

from opi_runner.envs.exact_model import ExactModel
from opi_runner.experience import TransitionStore


@dataclass(frozen=True)
class ExactPartition:
    """A partition of the state-action pairs of an :class:`ExactModel`.

    :ivar pair_blocks: ``(S, A)`` int64 block of every pair ``(s, a)`` of a non-terminal
        state; -1 in the rows of terminal states (they take no action).
    :ivar state_blocks: ``(S,)`` int64 state block (abstract state) of every state: the
        projection of the pair partition (Definition 3). All terminal states form one
        block, the goal block.
    :ivar block_rewards: ``(K,)`` float64 (expected) reward of each pair block.
    :ivar goal_state_block: id of the goal state block, -1 when the model has no terminal
        state.
    """

    pair_blocks: np.ndarray
    state_blocks: np.ndarray
    block_rewards: np.ndarray
    goal_state_block: int

    @property
    def num_blocks(self) -> int:
        """Number of state-action blocks (abstract actions)."""
        return int(len(self.block_rewards))

    @property
    def num_state_blocks(self) -> int:
        """Number of state blocks (abstract states), the goal block included."""
        return int(self.state_blocks.max()) + 1 if self.state_blocks.size else 0

    def pair_labels(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Block of each ``(states[i], actions[i])`` (state indices of the model)."""
        return self.pair_blocks[np.asarray(states, dtype=np.int64), np.asarray(actions, dtype=np.int64)]


def _project(pair_blocks: np.ndarray, num_blocks: int, terminal: np.ndarray) -> np.ndarray:
    """State block of every state: its set of pair blocks; terminal states share the goal key."""
    num_states = len(terminal)
    rows = np.zeros((num_states, num_blocks + 1), dtype=bool)
    live = np.flatnonzero(~terminal)
    states = np.repeat(live, pair_blocks.shape[1])
    rows[states, pair_blocks[live].reshape(-1)] = True
    rows[terminal, -1] = True
    _, state_blocks = np.unique(rows, axis=0, return_inverse=True)
    return state_blocks.reshape(-1).astype(np.int64)


PROBABILITY_DECIMALS = 9


def minimal_partition(
    model: ExactModel, max_iterations: int = 10_000, decimals: int = PROBABILITY_DECIMALS
) -> ExactPartition:
    """The coarsest reward-respecting SSP partition of ``model``'s state-action pairs.

    Two pairs are equivalent when they induce the same distribution over (reward, next state
    block): for a deterministic model, the same reward and the same next state block
    (Definitions 4, 5); for a stochastic one, the same probability of reaching every state
    block with every reward (with rewards that depend only on the pair this is Ravindran's
    condition, equal rewards and equal block transition probabilities; with outcome-dependent
    rewards, such as blocks world's +100 move into the goal whose failure pays -1, it also asks
    for the same reward on each outcome, which is what OPI can observe).

    Starts from one block per distinct reward distribution and refines every block by the
    distribution of its pairs' (reward, next state block) until the number of blocks stops
    growing. Probabilities are compared after rounding to ``decimals`` decimal places (the
    stated tolerance: 1/3 + 1/3 and 2/3 agree), so sums of float probabilities that are equal
    in exact arithmetic compare equal.
    """
    terminal = np.asarray(model.terminal, dtype=bool)
    live = np.flatnonzero(~terminal)
    if live.size == 0:
        raise ValueError("minimal_partition: the model has no non-terminal state")
    num_actions = model.num_actions
    nxt = model.outcome_states[live].reshape(len(live) * num_actions, -1)
    used = nxt >= 0
    _, reward_ids = np.unique(model.outcome_rewards[live].reshape(nxt.shape), return_inverse=True)
    reward_ids = reward_ids.reshape(nxt.shape)
    quantised = np.round(model.outcome_probabilities[live].reshape(nxt.shape) * 10**decimals).astype(np.int64)
    safe_next = np.where(used, nxt, 0)

    def distribution_rows(extra: np.ndarray | None) -> np.ndarray:
        """Per pair: its (reward id, extra id, probability) outcomes merged and sorted, padded with -1."""
        keys = reward_ids if extra is None else reward_ids * (int(extra.max()) + 1) + extra
        keys = np.where(used, keys, -1)
        # Merge outcomes with the same key: sort each row, then sum probabilities of equal runs.
        order = np.argsort(keys, axis=1, kind="stable")
        keys = np.take_along_axis(keys, order, axis=1)
        probs = np.take_along_axis(np.where(used, quantised, 0), order, axis=1)
        same = np.zeros_like(keys, dtype=bool)
        same[:, 1:] = keys[:, 1:] == keys[:, :-1]
        for col in range(keys.shape[1] - 1, 0, -1):  # B is small: fold each run into its first slot
            fold = same[:, col]
            probs[fold, col - 1] += probs[fold, col]
            probs[fold, col] = 0
            keys[fold, col] = -1
        # Re-sort so the padding (-1) goes last; empty slots get probability -1 too.
        order = np.argsort(np.where(keys < 0, np.iinfo(np.int64).max, keys), axis=1, kind="stable")
        probs = np.take_along_axis(np.where(keys >= 0, probs, -1), order, axis=1)
        keys = np.take_along_axis(keys, order, axis=1)
        return np.concatenate([keys, probs], axis=1)

    _, blocks = np.unique(distribution_rows(None), axis=0, return_inverse=True)
    blocks = blocks.reshape(len(live), num_actions).astype(np.int64)
    num_blocks = int(blocks.max()) + 1
    pair_blocks = np.full((model.num_states, num_actions), -1, dtype=np.int64)
    for _ in range(max_iterations):
        pair_blocks[live] = blocks
        state_blocks = _project(pair_blocks, num_blocks, terminal)
        signature = np.concatenate(
            [blocks.reshape(-1, 1), distribution_rows(np.where(used, state_blocks[safe_next], 0))], axis=1
        )
        _, refined = np.unique(signature, axis=0, return_inverse=True)
        refined = refined.reshape(len(live), num_actions).astype(np.int64)
        refined_count = int(refined.max()) + 1
        if refined_count == num_blocks:
            break  # a refinement with as many blocks is the same partition
        blocks, num_blocks = refined, refined_count
    else:
        raise RuntimeError("minimal_partition: did not converge")
    pair_blocks[live] = blocks
    state_blocks = _project(pair_blocks, num_blocks, terminal)
    block_rewards = np.zeros(num_blocks)
    # Equivalent pairs have the same reward distribution, hence the same expected reward.
    block_rewards[blocks.reshape(-1)] = model.expected_reward[live].reshape(-1)
    goal = state_blocks[terminal]
    return ExactPartition(
        pair_blocks=pair_blocks,
        state_blocks=state_blocks,
        block_rewards=block_rewards,
        goal_state_block=int(goal[0]) if goal.size else -1,
    )


def store_pair_indices(store: TransitionStore, model: ExactModel) -> tuple[np.ndarray, np.ndarray]:
    """``(state indices, actions)`` of ``store``'s transitions in ``model``'s numbering."""
    return model.state_indices(store.observations), store.actions.astype(np.int64)


def store_pair_labels(store: TransitionStore, model: ExactModel, partition: ExactPartition) -> np.ndarray:
    """Exact block of every transition's ``(state, action)`` pair."""
    states, actions = store_pair_indices(store, model)
    return partition.pair_labels(states, actions)


def score_partition(predicted: np.ndarray, reference: np.ndarray) -> dict[str, float]:
    """Agreement of a predicted labelling with a reference labelling of the same items.

    :return: ``num_blocks`` (distinct predicted labels), ``reference_blocks`` (distinct
        reference labels), ``ari`` (adjusted Rand index), ``nmi`` (normalised mutual
        information) and ``purity`` (fraction of items whose predicted block's most common
        reference label is their own).
    """
    predicted = np.asarray(predicted).reshape(-1)
    reference = np.asarray(reference).reshape(-1)
    if predicted.shape != reference.shape:
        raise ValueError(f"score_partition: {predicted.size} predicted labels but {reference.size} reference labels")
    if predicted.size == 0:
        raise ValueError("score_partition: no items to score")
    table = contingency_matrix(reference, predicted)  # (reference, predicted)
    return {
        "num_blocks": int(len(np.unique(predicted))),
        "reference_blocks": int(len(np.unique(reference))),
        "ari": float(adjusted_rand_score(reference, predicted)),
        "nmi": float(normalized_mutual_info_score(reference, predicted)),
        "purity": float(table.max(axis=0).sum() / predicted.size),
    }
