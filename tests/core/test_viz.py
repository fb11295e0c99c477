"""Pictures: pucks partition overlay, quotient MDP graph, learning curve."""

from __future__ import annotations

from pathlib import Path

import matplotlib.image
import numpy as np
import pytest
from matplotlib.figure import Figure

from opi_runner.quotient import QuotientMDP
from opi_runner.viz import (
    GRAPH_MAX_STATES,
    KIND_COLOURS,
    START_RING,
    QuotientTable,
    block_colours,
    plot_learning_curve,
    plot_pucks_partition,
    plot_quotient_graph,
    plot_quotient_table,
)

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


def chain_quotient() -> QuotientMDP:
    """s4 -> s3 -> s1 -> goal s2 (b2 pays 10); s3 -> s1 twice (b1, b5); s4 and s0 loop; s0 never
    reaches the goal. Episodes start in s4 and s0."""
    keys = np.zeros((5, 6), bool)
    for state, blocks in {0: [3], 1: [2], 3: [1, 5], 4: [0, 4]}.items():
        keys[state, blocks] = True
    block_next = np.array([3, 1, 2, 0, 4, 1])
    rewards = np.array([-1, -1, 10, -1, -1, -1], float)
    return QuotientMDP(keys, block_next, rewards, 2, np.array([4, 0]))


def line_quotient(num_states: int) -> QuotientMDP:
    """s0 -> s1 -> ... -> goal s(m-1), one block each."""
    keys = np.zeros((num_states, num_states - 1), bool)
    keys[np.arange(num_states - 1), np.arange(num_states - 1)] = True
    rewards = np.r_[np.zeros(num_states - 2), 1.0]
    return QuotientMDP(keys, np.arange(1, num_states), rewards, num_states - 1, np.array([0]))


def test_quotient_table_orders_states_by_distance_to_the_goal() -> None:
    table = QuotientTable.of(chain_quotient())
    assert table.order.tolist() == [2, 1, 3, 4, 0]  # goal, then 1, 2, 3 actions away, then unreachable
    assert table.steps.tolist() == [0, 1, 2, 3, -1]
    assert table.kind.tolist() == ["goal", "state", "state", "start", "start"]
    expected = np.zeros((5, 5), int)
    expected[1, 0] = 1  # s1 -> goal
    expected[2, 1] = 2  # s3 -> s1 by b1 and b5
    expected[3, 2] = expected[3, 3] = 1  # s4 -> s3, s4 -> s4
    expected[4, 4] = 1  # s0 -> s0
    np.testing.assert_array_equal(table.counts, expected)
    assert table.reward[1, 0] == 10 and table.reward[2, 1] == -1 and np.isnan(table.reward[0, 1])
    assert table.reward_values.tolist() == [-1, 10]


def test_large_quotients_get_the_adjacency_table_small_ones_the_graph() -> None:
    def is_table(figure: Figure) -> bool:
        return any(ax.images for ax in figure.axes)

    assert not is_table(plot_quotient_graph(line_quotient(GRAPH_MAX_STATES)))
    assert is_table(plot_quotient_graph(line_quotient(GRAPH_MAX_STATES + 1)))
    assert is_table(plot_quotient_graph(chain_quotient(), max_graph_states=4))
    assert not is_table(plot_quotient_graph(chain_quotient(), max_graph_states=5))
    with pytest.raises(ValueError, match="max_graph_states"):
        plot_quotient_graph(chain_quotient(), max_graph_states=0)


def test_graph_colours_the_goal_rings_start_states_and_lays_out_by_distance() -> None:
    figure = plot_quotient_graph(chain_quotient())
    ax = figure.axes[0]
    nodes = ax.collections[0]
    faces, rings, widths = nodes.get_facecolors(), nodes.get_edgecolors(), nodes.get_linewidths()
    np.testing.assert_allclose(faces[2], matplotlib.colors.to_rgba(KIND_COLOURS["goal"]))
    np.testing.assert_allclose(faces[0], matplotlib.colors.to_rgba("lightgrey"))  # no way to the goal
    assert len({tuple(faces[s]) for s in (1, 3, 4)}) == 3  # a colour per distance
    for s in range(5):
        ring = START_RING if s in (0, 4) else "black"
        np.testing.assert_allclose(rings[s], matplotlib.colors.to_rgba(ring))
    assert widths[4] > widths[1]
    x = nodes.get_offsets()[:, 0]
    assert x[0] < x[4] < x[3] < x[1] < x[2]  # columns: unreachable, 3, 2, 1 actions away, goal
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "reward 10" in legend and "reward -1" in legend and "no way to the goal" in legend


def test_adjacency_table_shows_kinds_distances_and_rewards(tmp_path: Path) -> None:
    path = tmp_path / "table.png"
    figure = plot_quotient_table(chain_quotient(), path)
    assert path.is_file() and matplotlib.image.imread(path).shape[0] > 100
    kind_ax, steps_ax, matrix_ax = figure.axes[:3]
    assert [t.get_text() for t in kind_ax.get_yticklabels()] == ["s2", "s1", "s3", "s4", "s0"]
    assert [t.get_text() for t in matrix_ax.get_xticklabels()] == ["s2", "s1", "s3", "s4", "s0"]
    kind = kind_ax.images[0]
    rgba = kind.to_rgba(kind.get_array())[:, 0]
    for row, name in enumerate(["goal", "state", "state", "start", "start"]):
        np.testing.assert_allclose(rgba[row], matplotlib.colors.to_rgba(KIND_COLOURS[name]))
    assert [t.get_text() for t in steps_ax.texts] == ["0", "1", "2", "3", "-"]
    cells = np.asarray(matrix_ax.images[0].get_array())
    np.testing.assert_array_equal(cells >= 0, QuotientTable.of(chain_quotient()).counts > 0)
    assert cells[1, 0] > cells[2, 1]  # the rewarded action has the other (highest-reward) colour
    assert [(t.get_position(), t.get_text()) for t in matrix_ax.texts] == [((1, 2), "2")]  # b1 and b5


def test_learning_curve(tmp_path: Path) -> None:
    rewards = np.array([0.0, 10.0] * 30)
    steps = np.cumsum(np.full(60, 5))
    path = tmp_path / "curve.png"
    figure = plot_learning_curve(steps, rewards, path, window=10, max_reward=10, title="random policy")
    assert path.is_file() and figure.axes[0].get_title() == "random policy"
    mean_line = figure.axes[0].lines[1]
    assert len(mean_line.get_xdata()) == 51
    np.testing.assert_allclose(mean_line.get_ydata(), 5.0)
    with pytest.raises(ValueError, match="window"):
        plot_learning_curve(steps, rewards, window=0)
    with pytest.raises(ValueError, match="same length"):
        plot_learning_curve(steps[:-1], rewards)
