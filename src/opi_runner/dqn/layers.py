"""The Q-network's layer settings (Section 5.1), without torch: config validation imports this.

:mod:`opi_runner.dqn.policy` builds the network from them.
"""

from __future__ import annotations

from collections.abc import Sequence

ConvLayers = tuple[tuple[int, int, int], ...]

#: (filters, kernel size, stride) of the paper's network; total stride 8 (14x14 maps at 112x112).
PAPER_CONV_LAYERS: ConvLayers = ((32, 8, 4), (64, 8, 2), (64, 3, 1), (32, 1, 1), (2, 1, 1))

_OUTPUT_STRIDES = (1, 2, 4, 8)


def conv_layers_with_output_stride(output_stride: int) -> ConvLayers:
    """The paper's layers with the first two strides changed to give a finer output map.

    :param output_stride: image pixels per Q-map cell: 8 is the paper's network, 4 sets the
        second convolution's stride to 1 (14x14 maps at 56x56, SPEC 8), 2 and 1 also reduce
        the first convolution's stride.
    :return: layer settings for :class:`~opi_runner.dqn.policy.FCNQNetwork`.
    """
    strides = {8: (4, 2), 4: (4, 1), 2: (2, 1), 1: (1, 1)}
    if output_stride not in strides:
        raise ValueError(f"output_stride must be one of {_OUTPUT_STRIDES}, got {output_stride!r}")
    first, second = strides[output_stride]
    (f1, k1, _), (f2, k2, _), *rest = PAPER_CONV_LAYERS
    return ((f1, k1, first), (f2, k2, second), *rest)


def validate_conv_layers(conv_layers: Sequence[Sequence[int]]) -> ConvLayers:
    """``conv_layers`` as a tuple of ``(filters, kernel, stride)`` int triples.

    :raises ValueError: a layer that is not three values >= 1, or a last layer without the two
        filters of the two Q-maps.
    """
    layers = tuple(tuple(int(v) for v in layer) for layer in conv_layers)
    if len(layers) < 1 or any(len(layer) != 3 or min(layer) < 1 for layer in layers):
        raise ValueError(
            "conv_layers must be a non-empty sequence of (filters, kernel, stride) with every "
            f"value >= 1, got {conv_layers!r}"
        )
    if layers[-1][0] != 2:
        raise ValueError(
            f"conv_layers: the last layer must have 2 filters (one Q-map per hand state), got {layers[-1]!r}"
        )
    return layers
