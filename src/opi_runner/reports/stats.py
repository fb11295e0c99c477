"""The reports' significance test: Welch's t-test, as the paper's Table 1 uses it."""

from __future__ import annotations

from collections.abc import Sequence


def welch_p(x: Sequence[float], y: Sequence[float]) -> float | None:
    """Two-sided Welch's t-test P of two samples; ``None`` with fewer than two values in either.

    Two constant samples (no variance, e.g. seeds that all reached the same rate) have no t
    statistic: P is 1 when they are equal and 0 when they differ, instead of scipy's NaN.
    """
    from scipy.stats import ttest_ind

    if len(x) < 2 or len(y) < 2:
        return None
    if len(set(x)) == 1 and len(set(y)) == 1:
        return float(x[0] == y[0])
    return float(ttest_ind(x, y, equal_var=False).pvalue)
