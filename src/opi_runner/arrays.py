"""Array helpers shared by the algorithm modules."""

from __future__ import annotations

import numpy as np


def unique_rows(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(rows, axis=0, return_inverse=True)`` for a 2-D array, in the same
    lexicographic order, via ``lexsort`` (much faster for many rows, and for small batches of
    short rows). Bool rows are packed into bits first (the first column is the most
    significant bit, so the order is kept).

    :return: ``(table, inverse)``: the distinct rows and the index of each row's distinct row.
    """
    rows = np.asarray(rows)
    n, width = rows.shape
    if n == 0:
        return rows.copy(), np.zeros(0, dtype=np.int64)
    is_bool = rows.dtype == bool
    keys = np.packbits(rows, axis=1) if is_bool else rows
    order = np.lexsort(keys.T[::-1])
    sorted_keys = keys[order]
    new = np.ones(n, dtype=bool)
    new[1:] = np.any(sorted_keys[1:] != sorted_keys[:-1], axis=1)
    inverse = np.empty(n, dtype=np.int64)
    inverse[order] = np.cumsum(new) - 1
    table = sorted_keys[new]
    if is_bool:
        table = np.unpackbits(table, axis=1, count=width).astype(bool)
    return table, inverse
