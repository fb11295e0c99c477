"""Pictures: pucks partition overlay, quotient MDP graph, learning curve."""

from __future__ import annotations

from pathlib import Path

import matplotlib.image
import numpy as np
import pytest
from matplotlib.figure import Figure

from opi_runner.quotient import QuotientMDP
from opi_runner.viz import block_colours, plot_learning_curve, plot_pucks_partition, plot_quotient_graph

SIZE = 28


def disc_state() -> tuple[np.ndarray, np.ndarray]:
    """A depth image with one puck and blocks 0 outside it, 2 inside (block 1 unused)."""
    yy, xx = np.mgrid[:SIZE, :SIZE]
    inside = (yy - 10) ** 2 + (xx - 14) ** 2 < 25
    image = inside[None].astype(np.float32)
    blocks = np.where(inside, 2, 0).reshape(-1)
    return image, blocks


def stack2_quotient() -> QuotientMDP:
    """Figure 1's 2-puck quotient: start {no-op, pick}, holding {no-op, place, stack}, goal."""
    keys = np.array([[1, 1, 0, 0, 0], [0, 0, 1, 1, 1], [0, 0, 0, 0, 0]], bool)
    return QuotientMDP(keys, np.array([0, 1, 1, 0, 2]), np.array([0, 0, 0, 0, 10.0]), 2, np.array([0]))


def texts(figure: Figure) -> list[str]:
    return [t.get_text() for ax in figure.axes for t in ax.texts]


def test_partition_picture_writes_png_with_a_legend_of_present_blocks(tmp_path: Path) -> None:
    image, blocks = disc_state()
    confidence = np.full(SIZE * SIZE, 0.75, np.float32)
    path = tmp_path / "sub" / "partition.png"
    figure = plot_pucks_partition(image, 0, blocks, confidence, block_names=["nothing", "place", "pick"], path=path)
    assert isinstance(figure, Figure)
    assert len([ax for ax in figure.axes if ax.images]) == 3  # depth, blocks, confidence
    pixels = matplotlib.image.imread(path)
    assert pixels.ndim == 3 and pixels.shape[0] > 100
    legend = [t.get_text() for ax in figure.axes if ax.get_legend() for t in ax.get_legend().get_texts()]
    assert len(legend) == 2
    assert legend[0].startswith("b0: nothing") and legend[1].startswith("b2: pick")


def test_partition_colours_follow_block_ids(tmp_path: Path) -> None:
    image, blocks = disc_state()
    figure = plot_pucks_partition(image, 1, blocks, num_blocks=5)
    overlay = figure.axes[1] if figure.axes[1].images else figure.axes[2]
    rgba = overlay.images[0].to_rgba(overlay.images[0].get_array())
    colours = block_colours(5)
    np.testing.assert_allclose(rgba[10, 14], colours[2], atol=1e-6)  # the puck centre: block 2
    np.testing.assert_allclose(rgba[0, 0], colours[0], atol=1e-6)


def test_partition_picture_rejects_mismatched_shapes() -> None:
    image, blocks = disc_state()
    with pytest.raises(ValueError, match="blocks"):
        plot_pucks_partition(image, 0, blocks[:-1])
    with pytest.raises(ValueError, match="num_blocks"):
        plot_pucks_partition(image, 0, blocks, num_blocks=2)


def test_quotient_graph_labels_every_abstract_action(tmp_path: Path) -> None:
    path = tmp_path / "quotient.png"
    figure = plot_quotient_graph(stack2_quotient(), path, block_names=["a", "b", "c", "d", "e"])
    assert path.is_file() and matplotlib.image.imread(path).shape[0] > 100
    shown = "\n".join(texts(figure))
    for block, reward in enumerate([0, 0, 0, 0, 10]):
        assert f"b{block} r={reward}" in shown  # self-loops (b0, b2) included
    assert "goal" in shown and "s0\n{b0, b1}" in shown
    assert "b4: e" in shown
    ax = figure.axes[0]
    node_colours = ax.collections[0].get_facecolors()
    np.testing.assert_allclose(node_colours[2][:3], matplotlib.colors.to_rgb("gold"))


def test_quotient_graph_of_a_single_state() -> None:
    quotient = QuotientMDP(np.array([[True]]), np.array([0]), np.array([0.0]), -1, np.array([0]))
    figure = plot_quotient_graph(quotient)
    assert "b0 r=0" in "\n".join(texts(figure))


def test_learning_curve(tmp_path: Path) -> None:
    rewards = np.array([0.0, 10.0] * 30)
    steps = np.cumsum(np.full(60, 5))
    path = tmp_path / "curve.png"
    figure = plot_learning_curve(steps, rewards, path, window=10, max_reward=10)
    assert path.is_file()
    mean_line = figure.axes[0].lines[1]
    assert len(mean_line.get_xdata()) == 51
    np.testing.assert_allclose(mean_line.get_ydata(), 5.0)
    with pytest.raises(ValueError, match="window"):
        plot_learning_curve(steps, rewards, window=0)
    with pytest.raises(ValueError, match="same length"):
        plot_learning_curve(steps[:-1], rewards)
