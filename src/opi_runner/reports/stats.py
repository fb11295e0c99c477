"""The reports' significance test: Welch's t-test, as the paper's Table 1 uses it, and its interval."""

from __future__ import annotations

import statistics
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


def welch_difference(
    x: Sequence[float], y: Sequence[float], confidence: float = 0.95
) -> tuple[float, float, float] | None:
    """``mean(y) - mean(x)`` and its Welch confidence interval, ``(difference, low, high)``.

    A P value above 0.05 only says the samples do not tell the two apart; the interval says how
    large a difference they still allow. ``None`` with fewer than two values in either sample;
    two constant samples give the difference itself as both ends.
    """
    from scipy.stats import ttest_ind

    if len(x) < 2 or len(y) < 2:
        return None
    difference = statistics.fmean(y) - statistics.fmean(x)
    if len(set(x)) == 1 and len(set(y)) == 1:
        return difference, difference, difference
    low, high = ttest_ind(y, x, equal_var=False).confidence_interval(confidence)
    return difference, float(low), float(high)


def difference_text(x: Sequence[float], y: Sequence[float]) -> str:
    """:func:`welch_difference` as the reports print it, ``+0.012 [-0.030, +0.054]``; "n/a" under
    two values a side."""
    found = welch_difference(x, y)
    if found is None:
        return "n/a"
    difference, low, high = found
    return f"{difference:+.3f} [{low:+.3f}, {high:+.3f}]"
