"""The per-iteration diagnosis of OPI's keys against a known partition."""

from __future__ import annotations

import numpy as np
from test_opi import Dimmed, chain_store, tree

from opi_runner.diagnosis import ideal_keys, key_diagnosis
from opi_runner.opi import OPIConfig, online_partition_iteration


def _truth():
    """The chain's minimal partition and its keys, from a run of OPI with a perfect classifier."""
    store = chain_store()
    truth = online_partition_iteration(store, tree, OPIConfig(), seed=0)
    true_next_keys = truth.keys[truth.next_keys]  # goal rows all False
    return store, truth.block_labels, true_next_keys


def test_ideal_keys_map_true_blocks_onto_a_coarser_partition():
    true_blocks = np.array([0, 1, 2, 2])
    true_next_keys = np.array([[1, 1, 0], [0, 1, 1], [0, 0, 1], [1, 0, 0]], dtype=bool)
    coarse = np.array([0, 0, 1, 1])  # true blocks 0 and 1 are OPI block 0, true block 2 is block 1
    np.testing.assert_array_equal(
        ideal_keys(true_blocks, true_next_keys, coarse, 2), [[True, False], [True, True], [False, True], [True, False]]
    )


def test_a_perfect_classifier_has_perfect_keys_at_every_iteration():
    store, true_blocks, true_next_keys = _truth()
    result = online_partition_iteration(
        store, tree, OPIConfig(), seed=0, diagnose=key_diagnosis(true_blocks, true_next_keys)
    )
    assert len(result.trace) > 2
    for row in result.trace:
        assert row["diag_key_accuracy"] == 1.0 and row["diag_missing_rate"] == 0.0 and row["diag_phantom_rate"] == 0.0
        assert row["diag_uncertain_share"] == 0.0 and row["diag_counted_share"] == 1.0
    assert result.trace[0]["diag_ari"] < 1.0 and result.trace[-1]["diag_ari"] == 1.0


def test_missing_blocks_and_uncertain_keys_are_seen():
    store, true_blocks, true_next_keys = _truth()
    # STAY's predictions at 0.5 < T_c leave the key: a live key misses the block of (s', STAY)
    # and is uncertain (0.5 <= p < T_c) wherever RIGHT (at 1.0) predicts another block.
    dimmed = lambda: Dimmed(tree(), dim=[1], conf=0.5)  # noqa: E731
    config = OPIConfig(tc=0.6, max_iterations=1)
    result = online_partition_iteration(
        store, dimmed, config, seed=0, diagnose=key_diagnosis(true_blocks, true_next_keys)
    )
    first = result.trace[0]  # two blocks: RIGHT and STAY differ only next to the goal (state 3)
    live_next = store.next_observations[~store.terminated]
    assert first["diag_uncertain_share"] == np.mean(live_next == 3)
    last = result.trace[-1]
    assert last["diag_missing_rate"] > 0 and last["diag_key_accuracy"] < 1 and last["diag_phantom_rate"] == 0
