"""Where an OPI run goes wrong: every iteration's keys scored against the ground truth.

OPI's errors enter through State Projection: a key that lacks a block the state offers (a
*missing* block: the classifier's best pixel for it fell below T_c, or it predicted another
block there) or holds one the state does not offer (a *phantom* block: one confident wrong
pixel). Either moves the state to another abstract state, and a group of such states that passes
T_a becomes a split that no classifier can learn. :func:`key_diagnosis` makes the ``diagnose``
callback of :func:`opi_runner.opi.online_partition_iteration` that measures this per iteration.

The ground truth is a partition of the transitions into true blocks and, for every next state,
the true blocks it offers. OPI's blocks at an iteration are coarser than the truth (they start
from the reward split) or wrong, so each true block is mapped to the OPI block that holds most
of its transitions; a next state's *ideal key* is then the set of OPI blocks its true blocks map
to: the key a perfect classifier of this iteration's partition would project.
"""

from __future__ import annotations

import numpy as np
from sklearn.metrics import adjusted_rand_score

from opi_runner.opi import Diagnose, IterationView

__all__ = ["ideal_keys", "key_diagnosis"]


def ideal_keys(true_blocks: np.ndarray, true_next_keys: np.ndarray, labels: np.ndarray, num_blocks: int) -> np.ndarray:
    """``(n, num_blocks)`` bool: every next state's key under the partition ``labels``, were it
    projected without error (the module docstring's ideal key).

    :param true_blocks: ``(n,)`` true block of every transition.
    :param true_next_keys: ``(n, num_true_blocks)`` bool, the true blocks each next state offers.
    :param labels: ``(n,)`` the partition's block of every transition.
    """
    num_true = true_next_keys.shape[1]
    counts = np.zeros((num_true, num_blocks), dtype=np.int64)
    np.add.at(counts, (true_blocks, labels), 1)
    seen = counts.sum(axis=1) > 0  # a true block with no transition here maps nowhere
    mapping = np.zeros((num_true, num_blocks), dtype=bool)
    mapping[np.flatnonzero(seen), counts[seen].argmax(axis=1)] = True
    return (true_next_keys.astype(np.int64) @ mapping.astype(np.int64)) > 0


def key_diagnosis(true_blocks: np.ndarray, true_next_keys: np.ndarray) -> Diagnose:
    """The ``diagnose`` callback that scores each iteration against the truth.

    Its metrics, over the live (not terminated) next states: ``diag_key_accuracy`` (share whose
    key is the ideal key), ``diag_missing_rate`` / ``diag_phantom_rate`` (share whose key lacks
    an ideal block / holds a block not in it), ``diag_uncertain_share`` (share whose key is not
    certain, :class:`opi_runner.opi.Projection`), ``diag_counted_share`` (share that counts
    toward T_a); and ``diag_ari``, the adjusted Rand index of the iteration's partition (the one
    its classifier was fitted on) against the true blocks, over all transitions.
    """
    true_blocks = np.asarray(true_blocks, dtype=np.int64)
    true_next_keys = np.asarray(true_next_keys, dtype=bool)

    def diagnose(view: IterationView) -> dict[str, float]:
        live = ~view.goal
        ideal = ideal_keys(true_blocks, true_next_keys, view.labels, view.num_blocks)[live]
        key = view.next_membership[live]
        metrics = {"diag_ari": float(adjusted_rand_score(true_blocks, view.labels))}
        if live.any():
            metrics.update(
                diag_key_accuracy=float(np.mean((key == ideal).all(axis=1))),
                diag_missing_rate=float(np.mean((ideal & ~key).any(axis=1))),
                diag_phantom_rate=float(np.mean((key & ~ideal).any(axis=1))),
                diag_uncertain_share=float(np.mean(~view.certain[live])),
                diag_counted_share=float(np.mean(view.counted[live])),
            )
        return metrics

    return diagnose
