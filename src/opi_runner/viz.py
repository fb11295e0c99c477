"""Pictures: the predicted block of every pixel action over a pucks image (the idea of the
paper's Figure 2, State Projection of one state), a quotient MDP as a graph (Figure 1), and
learning curves.

Every function builds a standalone :class:`matplotlib.figure.Figure` on the Agg canvas (no
pyplot, so no global figure registry and no GUI backend), returns it, and writes a PNG when
``path`` is given.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Protocol

import matplotlib
import networkx as nx
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure
from matplotlib.patches import FancyArrowPatch, Patch
from matplotlib.transforms import ScaledTranslation

__all__ = ["block_colours", "plot_learning_curve", "plot_pucks_partition", "plot_quotient_graph"]

BlockNames = Sequence[str] | Mapping[int, str] | None


class QuotientLike(Protocol):
    """What :func:`plot_quotient_graph` reads of :class:`opi_runner.quotient.QuotientMDP`."""

    keys: np.ndarray  # (m, K) bool: the blocks of each abstract state
    block_next: np.ndarray  # (K,) abstract state each block leads to
    block_rewards: np.ndarray  # (K,)
    goal_state: int  # -1 when none
    start_states: np.ndarray


def block_colours(num_blocks: int) -> np.ndarray:
    """``(num_blocks, 4)`` RGBA colour of each block id, the same in every picture."""
    base = matplotlib.colormaps["tab10" if num_blocks <= 10 else "tab20"]
    return np.array([base(i % base.N) for i in range(num_blocks)])


def _name(block: int, block_names: BlockNames) -> str:
    if block_names is None:
        return f"b{block}"
    if isinstance(block_names, Mapping):
        return f"b{block}: {block_names[block]}" if block in block_names else f"b{block}"
    return f"b{block}: {block_names[block]}" if block < len(block_names) else f"b{block}"


def _save(figure: Figure, path: str | Path | None) -> Figure:
    FigureCanvasAgg(figure)  # attach the Agg canvas explicitly: savefig and draw use it
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        figure.savefig(path, dpi=figure.dpi, bbox_inches="tight")
    return figure


def plot_pucks_partition(
    image: np.ndarray,
    hand: int,
    blocks: np.ndarray,
    confidence: np.ndarray | None = None,
    block_names: BlockNames = None,
    path: str | Path | None = None,
    num_blocks: int | None = None,
    title: str | None = None,
) -> Figure:
    """The predicted block of every pixel action of one pucks state.

    Panels: the depth image; the blocks overlaid on it (a colour per block, legend of the
    blocks present); and, when ``confidence`` is given, the confidence of each prediction.

    :param image: ``(1, S, S)`` or ``(S, S)`` depth image.
    :param hand: hand state, 0 (empty: actions pick) or 1 (holding: actions place).
    :param blocks: ``(S * S,)`` or ``(S, S)`` block id of every pixel action.
    :param confidence: optional, same shape as ``blocks``: probability of the predicted block.
    :param block_names: names of blocks by id (sequence or mapping) for the legend.
    :param path: write a PNG here when given.
    :param num_blocks: number of block colours (default ``blocks.max() + 1``); pass the
        partition's K so that colours agree between pictures of different states.
    :param title: figure title (default: the hand state).
    """
    depth = np.asarray(image, dtype=np.float32)
    depth = depth.reshape(depth.shape[-2:]) if depth.ndim == 3 else depth
    if depth.ndim != 2 or depth.shape[0] != depth.shape[1]:
        raise ValueError(f"image must be (1, S, S) or (S, S), got shape {np.shape(image)}")
    size = depth.shape[0]
    grid = np.asarray(blocks, dtype=np.int64)
    if grid.size != size * size:
        raise ValueError(f"blocks must hold one block per pixel ({size * size}), got {grid.size}")
    grid = grid.reshape(size, size)
    if grid.min() < 0:
        raise ValueError("blocks must be >= 0")
    k = int(grid.max()) + 1 if num_blocks is None else int(num_blocks)
    if grid.max() >= k:
        raise ValueError(f"blocks must be < num_blocks = {k}, got {grid.max()}")
    conf = None
    if confidence is not None:
        conf = np.asarray(confidence, dtype=np.float32)
        if conf.size != size * size:
            raise ValueError(f"confidence must hold one value per pixel ({size * size}), got {conf.size}")
        conf = conf.reshape(size, size)

    colours = block_colours(k)
    panels = 3 if conf is not None else 2
    figure = Figure(figsize=(4.2 * panels + 2.2, 4.4), dpi=100, layout="constrained")
    axes = figure.subplots(1, panels)
    hand_text = "hand full: actions place" if hand else "hand empty: actions pick"
    figure.suptitle(title or hand_text)

    shown = axes[0].imshow(depth, cmap="gray", vmin=0.0, vmax=max(float(depth.max()), 1.0), interpolation="nearest")
    axes[0].set_title("depth image")
    figure.colorbar(shown, ax=axes[0], shrink=0.8, label="height")

    axes[1].imshow(grid, cmap=ListedColormap(colours), vmin=-0.5, vmax=k - 0.5, interpolation="nearest")
    if depth.max() > 0:  # puck outlines, one contour per stack layer, over the block colours
        levels = np.arange(0.5, float(depth.max()) + 0.5)
        axes[1].contour(depth, levels=levels, colors="white", linewidths=1.0)
    present = np.unique(grid)
    axes[1].set_title("predicted block of every pixel action")
    handles = [
        Patch(facecolor=colours[b], label=f"{_name(int(b), block_names)} ({np.mean(grid == b):.1%})") for b in present
    ]
    axes[1].legend(handles=handles, loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8, frameon=False)

    if conf is not None:
        shown = axes[2].imshow(conf, cmap="magma", vmin=0.0, vmax=1.0, interpolation="nearest")
        axes[2].set_title(f"confidence (min {conf.min():.2f})")
        figure.colorbar(shown, ax=axes[2], shrink=0.8)
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    return _save(figure, path)


def plot_quotient_graph(
    quotient: QuotientLike,
    path: str | Path | None = None,
    block_names: BlockNames = None,
    title: str | None = None,
) -> Figure:
    """A quotient MDP as a graph.

    Nodes are abstract states, labelled by their key (the set of blocks available there);
    the goal is gold, start states green. Each edge is an abstract action: block ``b`` from a
    state whose key holds ``b`` to ``block_next[b]``, labelled with ``b`` and its reward
    (parallel blocks share one edge and one label).

    :param quotient: a :class:`opi_runner.quotient.QuotientMDP` (or anything with its
        ``keys``, ``block_next``, ``block_rewards``, ``goal_state`` and ``start_states``).
    :param path: write a PNG here when given.
    :param block_names: names of blocks by id, listed beside the graph.
    """
    keys = np.asarray(quotient.keys, dtype=bool)
    block_next = np.asarray(quotient.block_next, dtype=np.int64)
    rewards = np.asarray(quotient.block_rewards, dtype=np.float64)
    goal = int(quotient.goal_state)
    starts = {int(s) for s in np.asarray(quotient.start_states).reshape(-1)}
    num_states, num_blocks = keys.shape

    graph = nx.DiGraph()
    labels: dict[int, str] = {}
    for s in range(num_states):
        graph.add_node(s)
        members = np.flatnonzero(keys[s])
        names = [f"b{b}" for b in members]
        rows = [", ".join(names[i : i + 3]) for i in range(0, len(names), 3)]  # wrap long keys
        labels[s] = "goal" if s == goal else f"s{s}\n{{" + ",\n".join(rows) + "}"
    edge_text: dict[tuple[int, int], list[str]] = {}
    for s in range(num_states):
        if s == goal:
            continue  # the goal is absorbing: no abstract actions
        for b in np.flatnonzero(keys[s]):
            edge = (s, int(block_next[b]))
            edge_text.setdefault(edge, []).append(f"b{b} r={rewards[b]:g}")
    graph.add_edges_from(edge_text)

    if num_states == 1:
        pos = {0: np.zeros(2)}
    else:
        try:
            pos = nx.kamada_kawai_layout(graph.to_undirected())
        except Exception:  # kamada-kawai needs a usable distance matrix; spring always works
            pos = nx.spring_layout(graph, seed=0)

    figure = Figure(figsize=(9.5 if block_names is not None else 7.0, 6.0), dpi=100, layout="constrained")
    ax = figure.subplots()
    node_colours = [
        "gold" if s == goal else ("palegreen" if s in starts else "lightsteelblue") for s in range(num_states)
    ]
    node_size = 3000
    nx.draw_networkx_nodes(
        graph, pos, ax=ax, node_color=node_colours, node_size=node_size, edgecolors="black", linewidths=1.2
    )
    nx.draw_networkx_labels(graph, pos, labels=labels, ax=ax, font_size=8)
    style = "arc3,rad=0.15"
    loops = [e for e in graph.edges if e[0] == e[1]]
    arcs = [e for e in graph.edges if e[0] != e[1]]
    nx.draw_networkx_edges(
        graph, pos, edgelist=arcs, ax=ax, node_size=node_size, arrowsize=16, connectionstyle=style, width=1.3
    )
    nx.draw_networkx_edge_labels(
        graph,
        pos,
        edge_labels={e: "\n".join(edge_text[e]) for e in arcs},
        ax=ax,
        font_size=7,
        connectionstyle=style,
        node_size=node_size,
        bbox={"boxstyle": "round,pad=0.2", "fc": "white", "ec": "none", "alpha": 0.85},
    )
    # Self-loops (e.g. "do nothing" blocks) drawn by hand in physical units above the node, so
    # their size does not depend on the layout's data scale.
    radius_in = np.sqrt(node_size) / 2 / 72  # node_size is an area in points^2
    for s, t in loops:
        x, y = pos[s]
        anchor = figure.dpi_scale_trans + ScaledTranslation(x, y, ax.transData)
        ax.add_patch(
            FancyArrowPatch(
                (-0.12, radius_in * 0.93),
                (0.12, radius_in * 0.93),
                transform=anchor,
                connectionstyle="arc3,rad=-1.8",
                arrowstyle="-|>",
                mutation_scale=12,
                linewidth=1.3,
                color="black",
            )
        )
        ax.annotate(
            "\n".join(edge_text[(s, t)]),
            (x, y),
            xytext=(0, radius_in * 72 + 24),
            textcoords="offset points",
            ha="center",
            va="bottom",
            fontsize=7,
            bbox={"boxstyle": "round,pad=0.2", "fc": "white", "ec": "none", "alpha": 0.85},
        )
    span = np.ptp(np.array(list(pos.values())), axis=0).max() if num_states > 1 else 1.0
    coords = np.array(list(pos.values()))
    margin = 0.3 * span
    ax.set_xlim(coords[:, 0].min() - margin, coords[:, 0].max() + margin)
    ax.set_ylim(coords[:, 1].min() - margin, coords[:, 1].max() + 0.45 * span)
    ax.set_axis_off()
    ax.set_title(
        title or f"quotient MDP: {num_states} abstract states, {num_blocks} blocks, {int(keys.sum())} abstract actions"
    )
    handles = [
        Patch(facecolor="palegreen", edgecolor="black", label="start state"),
        Patch(facecolor="lightsteelblue", edgecolor="black", label="state"),
        Patch(facecolor="gold", edgecolor="black", label="goal (absorbing)"),
    ]
    ax.legend(handles=handles, loc="lower left", fontsize=8, frameon=False)
    if block_names is not None:
        text = "\n".join(_name(b, block_names) for b in range(num_blocks))
        ax.text(1.01, 0.98, text, transform=ax.transAxes, ha="left", va="top", fontsize=8)
    return _save(figure, path)


def plot_learning_curve(
    steps: np.ndarray,
    rewards: np.ndarray,
    path: str | Path | None = None,
    window: int = 50,
    title: str | None = None,
    max_reward: float | None = None,
) -> Figure:
    """Per-episode reward against time steps, with a moving average over ``window`` episodes.

    :param steps: ``(E,)`` cumulative time step at which each episode ended.
    :param rewards: ``(E,)`` reward of each episode.
    :param window: episodes per moving-average window (paper: 50); >= 1.
    :param max_reward: draw a dashed line at this reward (e.g. 10 for the pucks world).
    """
    steps = np.asarray(steps, dtype=np.float64).reshape(-1)
    rewards = np.asarray(rewards, dtype=np.float64).reshape(-1)
    if steps.shape != rewards.shape:
        raise ValueError(f"steps and rewards must have the same length, got {steps.size} and {rewards.size}")
    if not isinstance(window, (int, np.integer)) or window < 1:
        raise ValueError(f"window must be an integer >= 1, got {window!r}")
    figure = Figure(figsize=(7.0, 4.0), dpi=100, layout="constrained")
    ax = figure.subplots()
    ax.plot(steps, rewards, ".", color="tab:blue", alpha=0.25, markersize=3, label="episode")
    if rewards.size:
        w = min(window, rewards.size)
        average = np.convolve(rewards, np.ones(w) / w, mode="valid")
        ax.plot(steps[w - 1 :], average, color="tab:blue", linewidth=2, label=f"mean of last {w} episodes")
    if max_reward is not None:
        ax.axhline(max_reward, color="gray", linestyle="--", linewidth=1)
    ax.set_xlabel("time step")
    ax.set_ylabel("episode reward")
    ax.set_title(title or "learning curve")
    ax.legend(loc="lower right", fontsize=8)
    ax.grid(alpha=0.3)
    return _save(figure, path)
