"""Which torch memory format a convolutional network may use on this CPU.

channels_last makes oneDNN's CPU convolutions 1.3-2x faster per training step
(``bench/bench_drn.py --formats``), but torch 2.13's oneDNN backward segfaults on AVX-512 CPUs
when a channels_last convolution has 2-15 channels. One channel (the depth image) and >= 16
channels are the measured-safe cases, so a network uses channels_last only when every
convolution it runs has such channel counts.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch

__all__ = ["channels_last_safe", "memory_format_for_channels"]


def channels_last_safe(channels: Iterable[int]) -> bool:
    """Whether convolutions with these channel counts may run in channels_last."""
    return all(c == 1 or c >= 16 for c in channels)


def memory_format_for_channels(channels: Iterable[int]) -> torch.memory_format:
    """channels_last where :func:`channels_last_safe`, else the default contiguous format."""
    return torch.channels_last if channels_last_safe(channels) else torch.contiguous_format
