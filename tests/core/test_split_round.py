"""The vectorised split round of OPI (``opi._split_round``) against Algorithm 4 as written."""

from __future__ import annotations

import numpy as np
import pytest

from opi_runner.opi import _split_round


def split_round_reference(
    labels: np.ndarray,
    num_blocks: int,
    next_keys: np.ndarray,
    num_keys: int,
    counted: np.ndarray,
    ta: int,
    max_blocks: int,
) -> tuple[np.ndarray, int]:
    """Algorithm 4 as written, one pass over the transitions per state block c: the reference
    :func:`_split_round` is tested against."""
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


@pytest.mark.parametrize("ta", [0, 1, 3])
@pytest.mark.parametrize("seed", range(12))
def test_vectorised_split_round_is_algorithm_4(ta: int, seed: int) -> None:
    """Random labels, next keys and counted masks (skewed, so that blocks hold many and few
    keys and T_a refuses some splits), with and without a block cap that stops mid-round."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 3000))
    num_blocks = int(rng.integers(1, 40))
    num_keys = int(rng.integers(1, 60))
    labels = rng.integers(num_blocks, size=n)
    # Keys drawn from a few per block plus noise: a mix of small and large (block, key) counts.
    next_keys = np.where(
        rng.random(n) < 0.7, (labels * 7 + rng.integers(3, size=n)) % num_keys, rng.integers(num_keys, size=n)
    )
    counted = rng.random(n) < (1.0 if seed % 3 == 0 else 0.8)
    for max_blocks in (num_blocks, num_blocks + 1, num_blocks + int(rng.integers(2, 50)), 10**6):
        expected = split_round_reference(labels, num_blocks, next_keys, num_keys, counted, ta, max_blocks)
        got = _split_round(labels, num_blocks, next_keys, num_keys, counted, ta, max_blocks)
        assert got[1] == expected[1]
        np.testing.assert_array_equal(got[0], expected[0])


def test_split_round_of_a_hand_made_block() -> None:
    """One block with next keys 0, 0, 1, 2, 2 (ta = 0): keys 0 and 1 split off (ids 1, 2), the
    last key stays in the block; with ta = 1 key 1 (one transition) is refused and key 2 then
    leaves nothing behind but key 1 (one transition), so only key 0 splits off."""
    labels, keys, counted = np.zeros(5, dtype=np.int64), np.array([0, 0, 1, 2, 2]), np.ones(5, dtype=bool)
    np.testing.assert_array_equal(_split_round(labels, 1, keys, 3, counted, 0, 100)[0], [1, 1, 2, 0, 0])
    np.testing.assert_array_equal(_split_round(labels, 1, keys, 3, counted, 1, 100)[0], [1, 1, 0, 0, 0])
