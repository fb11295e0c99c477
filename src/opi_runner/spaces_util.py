"""Batches of observations that are either arrays or dicts of arrays (Gymnasium Dict spaces)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Union

import numpy as np

Observations = Union[np.ndarray, dict[str, np.ndarray]]


def obs_len(batch: Observations) -> int:
    """Number of observations in a batch."""
    if isinstance(batch, dict):
        return len(next(iter(batch.values())))
    return len(batch)


def obs_take(batch: Observations, index: Any) -> Observations:
    """Index every column of a batch (an int keeps a batch axis of one)."""
    if isinstance(index, (int, np.integer)):
        index = [int(index)]
    if isinstance(batch, dict):
        return {key: value[index] for key, value in batch.items()}
    return batch[index]


def obs_stack(observations: Sequence[Any]) -> Observations:
    """Stack single observations (arrays or dicts) into a batch."""
    first = observations[0]
    if isinstance(first, dict):
        return {key: np.stack([np.asarray(o[key]) for o in observations]) for key in first}
    return np.stack([np.asarray(o) for o in observations])


def obs_concat(batches: Sequence[Observations]) -> Observations:
    """Concatenate batches along the batch axis."""
    if isinstance(batches[0], dict):
        return {key: np.concatenate([b[key] for b in batches]) for key in batches[0]}
    return np.concatenate(batches)


def obs_rows(batch: Observations) -> np.ndarray:
    """One flat row per observation (dict columns concatenated in key order), for tabular models."""
    n = obs_len(batch)
    if isinstance(batch, dict):
        return np.concatenate(
            [np.asarray(batch[key], dtype=np.float32).reshape(n, -1) for key in sorted(batch)],
            axis=1,
        )
    return np.asarray(batch, dtype=np.float32).reshape(n, -1)
