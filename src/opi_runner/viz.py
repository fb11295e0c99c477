"""Pictures: the predicted block of every pixel action over a pucks image (the idea of the
paper's Figure 2, State Projection of one state), a quotient MDP as a graph (Figure 1) or,
past ``GRAPH_MAX_STATES`` abstract states, as an adjacency matrix, and reward-per-episode curves.

Every function builds a standalone :class:`matplotlib.figure.Figure` on the Agg canvas (no
pyplot, so no global figure registry and no GUI backend), returns it, and writes a PNG when
``path`` is given.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import matplotlib
import networkx as nx
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import LinearSegmentedColormap, ListedColormap
from matplotlib.figure import Figure
from matplotlib.patches import FancyArrowPatch, Patch
from matplotlib.ticker import MaxNLocator
from matplotlib.transforms import ScaledTranslation

__all__ = [
    "QuotientTable",
    "block_colours",
    "plot_learning_curve",
    "plot_opi_diagnosis",
    "plot_pucks_partition",
    "plot_quotient_graph",
    "plot_quotient_table",
]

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


# Past this many abstract states a node-link drawing is a hairball: draw the adjacency matrix.
GRAPH_MAX_STATES = 20
# Past this many edges, per-edge text labels cover the nodes: colour edges by reward instead.
EDGE_LABELS_MAX = 12
KIND_COLOURS = {"goal": "gold", "start": "palegreen", "state": "lightsteelblue"}
START_RING = "forestgreen"


@dataclass(frozen=True)
class QuotientTable:
    """What the quotient pictures show, in display order (goal first, then by distance to it).

    :ivar order: ``(m,)`` state ids in display order.
    :ivar steps: ``(m,)`` fewest abstract actions from each (ordered) state to the goal; 0 at the
        goal, -1 where the goal cannot be reached (or there is none).
    :ivar kind: ``(m,)`` "goal", "start" or "state" of each ordered state.
    :ivar counts: ``(m, m)`` number of abstract actions (blocks) from ordered state i to j.
    :ivar reward: ``(m, m)`` the largest reward of those blocks; NaN where there are none.
    :ivar reward_values: the distinct block rewards of all abstract actions, ascending.
    """

    order: np.ndarray
    steps: np.ndarray
    kind: np.ndarray
    counts: np.ndarray
    reward: np.ndarray
    reward_values: np.ndarray

    @classmethod
    def of(cls, quotient: QuotientLike) -> QuotientTable:
        keys = np.asarray(quotient.keys, dtype=bool)
        block_next = np.asarray(quotient.block_next, dtype=np.int64)
        rewards = np.asarray(quotient.block_rewards, dtype=np.float64)
        goal = int(quotient.goal_state)
        starts = {int(s) for s in np.asarray(quotient.start_states).reshape(-1)}
        m = keys.shape[0]
        rows, blocks = np.nonzero(keys)
        if goal >= 0:  # the goal is absorbing: its blocks are no abstract actions
            rows, blocks = rows[rows != goal], blocks[rows != goal]
        steps = np.full(m, -1, dtype=np.int64)
        if goal >= 0:
            graph = nx.DiGraph()
            graph.add_nodes_from(range(m))
            graph.add_edges_from(zip(block_next[blocks].tolist(), rows.tolist()))  # reversed edges
            for state, distance in nx.single_source_shortest_path_length(graph, goal).items():
                steps[state] = distance
        # Goal, then by distance, then the states with no way to the goal; ties by id.
        order = np.lexsort((np.arange(m), np.where(steps < 0, m + 1, steps)))
        position = np.empty(m, dtype=np.int64)
        position[order] = np.arange(m)
        counts = np.zeros((m, m), dtype=np.int64)
        reward = np.full((m, m), -np.inf)
        np.add.at(counts, (position[rows], position[block_next[blocks]]), 1)
        np.maximum.at(reward, (position[rows], position[block_next[blocks]]), rewards[blocks])
        reward[counts == 0] = np.nan
        kind = np.array(["goal" if s == goal else ("start" if s in starts else "state") for s in order])
        return cls(order, steps[order], kind, counts, reward, np.unique(rewards[blocks]))


def _reward_colours(values: np.ndarray) -> dict[float, tuple[float, float, float, float]]:
    """A colour per distinct block reward, grey (lowest) to crimson (highest)."""
    palette = LinearSegmentedColormap.from_list("reward", ["0.55", "crimson"])
    if len(values) == 1:
        return {float(values[0]): palette(0.0)}
    return {float(v): palette(i / (len(values) - 1)) for i, v in enumerate(values)}


def _distance_colour(steps: int, far: int) -> tuple[tuple[float, float, float, float], str]:
    """Fill and text colour of a state ``steps`` abstract actions from the goal (-1: none)."""
    if steps < 0:
        return matplotlib.colors.to_rgba("lightgrey"), "black"
    if steps == 0:
        return matplotlib.colors.to_rgba(KIND_COLOURS["goal"]), "black"
    share = steps / max(far, 1)
    return matplotlib.colormaps["Blues"](0.2 + 0.7 * share), "white" if share > 0.55 else "black"


def plot_quotient_graph(
    quotient: QuotientLike,
    path: str | Path | None = None,
    block_names: BlockNames = None,
    title: str | None = None,
    max_graph_states: int = GRAPH_MAX_STATES,
) -> Figure:
    """A quotient MDP (Definition 6; the paper's Figure 1) as a picture.

    Up to ``max_graph_states`` abstract states: a graph, columns by the number of abstract
    actions to the goal (goal rightmost, gold), nodes coloured by that distance, start states
    ringed green. Each edge is an abstract action: block ``b`` from a state whose key holds
    ``b`` to ``block_next[b]`` (parallel blocks share one edge), coloured by its reward and,
    when there are few edges, labelled with the blocks and rewards.

    More states: the adjacency matrix (:func:`plot_quotient_table`), which stays readable
    where a graph of 50 states does not.

    :param quotient: a :class:`opi_runner.quotient.QuotientMDP` (or anything with its
        ``keys``, ``block_next``, ``block_rewards``, ``goal_state`` and ``start_states``).
    :param path: write a PNG here when given.
    :param block_names: names of blocks by id, listed beside the graph.
    :param max_graph_states: the largest number of states drawn as a graph (>= 1).
    """
    if not isinstance(max_graph_states, (int, np.integer)) or max_graph_states < 1:
        raise ValueError(f"max_graph_states must be an integer >= 1, got {max_graph_states!r}")
    keys = np.asarray(quotient.keys, dtype=bool)
    if keys.shape[0] > max_graph_states:
        return plot_quotient_table(quotient, path, title=title)
    block_next = np.asarray(quotient.block_next, dtype=np.int64)
    rewards = np.asarray(quotient.block_rewards, dtype=np.float64)
    goal = int(quotient.goal_state)
    table = QuotientTable.of(quotient)
    num_states, num_blocks = keys.shape
    steps = np.empty(num_states, dtype=np.int64)
    steps[table.order] = table.steps
    kind = dict(zip(table.order.tolist(), table.kind.tolist()))

    graph = nx.DiGraph()
    labels: dict[int, str] = {}
    for s in range(num_states):
        graph.add_node(s, layer=int(steps.max()) - int(steps[s]) if steps[s] >= 0 else -1)
        members = np.flatnonzero(keys[s])
        if s == goal:
            labels[s] = "goal"
        elif len(members) <= (6 if num_states <= 8 else 2):
            names = [f"b{b}" for b in members]
            rows = [", ".join(names[i : i + 3]) for i in range(0, len(names), 3)]  # wrap long keys
            labels[s] = f"s{s}\n{{" + ",\n".join(rows) + "}"
        else:
            labels[s] = f"s{s}\n{len(members)} blocks"
    edge_blocks: dict[tuple[int, int], list[int]] = {}
    for s in range(num_states):
        if s == goal:
            continue  # the goal is absorbing: no abstract actions
        for b in np.flatnonzero(keys[s]):
            edge_blocks.setdefault((s, int(block_next[b])), []).append(int(b))
    graph.add_edges_from(edge_blocks)
    edge_text = {e: [f"b{b} r={rewards[b]:g}" for b in bs] for e, bs in edge_blocks.items()}
    colour_of = _reward_colours(table.reward_values)
    edge_colour = {e: colour_of[float(max(rewards[bs]))] for e, bs in edge_blocks.items()}
    labelled = len(edge_blocks) <= EDGE_LABELS_MAX

    if num_states == 1:
        pos = {0: np.zeros(2)}
    elif goal >= 0:  # columns by distance to the goal: the way to the goal reads left to right
        pos = nx.multipartite_layout(graph, subset_key="layer")
    else:
        try:
            pos = nx.kamada_kawai_layout(graph.to_undirected())
        except Exception:  # kamada-kawai needs a usable distance matrix; spring always works
            pos = nx.spring_layout(graph, seed=0)

    layers = len({graph.nodes[s]["layer"] for s in graph}) if goal >= 0 else 3
    tallest = max(np.bincount([graph.nodes[s]["layer"] + 1 for s in graph])) if goal >= 0 else 3
    width = max(7.0, 2.3 * layers + 1.5) + (2.5 if block_names is not None else 0.0)
    figure = Figure(figsize=(width, max(5.0, 0.95 * tallest + 1.5)), dpi=100, layout="constrained")
    ax = figure.subplots()
    far = int(steps.max())
    node_colours = [_distance_colour(int(steps[s]), far)[0] for s in range(num_states)]
    rings = [START_RING if kind[s] == "start" else "black" for s in range(num_states)]
    node_size = 2400 if num_states <= 8 else 1500
    nx.draw_networkx_nodes(
        graph,
        pos,
        ax=ax,
        node_color=node_colours,
        node_size=node_size,
        edgecolors=rings,
        linewidths=[3.5 if kind[s] == "start" else 1.2 for s in range(num_states)],
    )
    for s in graph:
        text_colour = _distance_colour(int(steps[s]), far)[1]
        nx.draw_networkx_labels(graph, pos, labels={s: labels[s]}, ax=ax, font_size=7, font_color=text_colour)
    style = "arc3,rad=0.15"
    loops = [e for e in graph.edges if e[0] == e[1]]
    arcs = [e for e in graph.edges if e[0] != e[1]]
    nx.draw_networkx_edges(
        graph,
        pos,
        edgelist=arcs,
        ax=ax,
        node_size=node_size,
        arrowsize=14,
        connectionstyle=style,
        width=1.3,
        edge_color=[edge_colour[e] for e in arcs],
    )
    box = {"boxstyle": "round,pad=0.2", "fc": "white", "ec": "none", "alpha": 0.85}
    if labelled:
        nx.draw_networkx_edge_labels(
            graph,
            pos,
            edge_labels={e: "\n".join(edge_text[e]) for e in arcs},
            ax=ax,
            font_size=7,
            connectionstyle=style,
            node_size=node_size,
            bbox=box,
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
                color=edge_colour[(s, t)],
            )
        )
        if labelled:
            ax.annotate(
                "\n".join(edge_text[(s, t)]),
                (x, y),
                xytext=(0, radius_in * 72 + 24),
                textcoords="offset points",
                ha="center",
                va="bottom",
                fontsize=7,
                bbox=box,
            )
    coords = np.array(list(pos.values()))
    span = np.ptp(coords, axis=0).max() if num_states > 1 else 1.0
    margin = 0.3 * span
    ax.set_xlim(coords[:, 0].min() - margin, coords[:, 0].max() + margin)
    ax.set_ylim(coords[:, 1].min() - margin, coords[:, 1].max() + (0.45 if labelled else 0.2) * span)
    ax.set_axis_off()
    ax.set_title(
        title
        or f"quotient MDP: {num_states} abstract states, {num_blocks} blocks, {int(table.counts.sum())} abstract actions"
        + ("; columns: abstract actions to the goal" if goal >= 0 and num_states > 1 else "")
    )
    handles = [
        Patch(facecolor="white", edgecolor=START_RING, linewidth=3, label="start state (green ring)"),
        Patch(facecolor=KIND_COLOURS["goal"], edgecolor="black", label="goal (absorbing)"),
        Patch(facecolor=_distance_colour(1, far)[0], edgecolor="black", label="1 action from the goal"),
        Patch(facecolor=_distance_colour(far, far)[0], edgecolor="black", label=f"{far} actions from the goal"),
    ]
    if (steps < 0).any() and goal >= 0:
        handles.append(Patch(facecolor="lightgrey", edgecolor="black", label="no way to the goal"))
    handles += [Patch(facecolor=c, label=f"reward {v:g}") for v, c in colour_of.items()]
    ax.legend(handles=handles, loc="lower left", fontsize=7, frameon=False, ncols=2)
    if block_names is not None:
        text = "\n".join(_name(b, block_names) for b in range(num_blocks))
        ax.text(1.01, 0.98, text, transform=ax.transAxes, ha="left", va="top", fontsize=8)
    return _save(figure, path)


def plot_quotient_table(quotient: QuotientLike, path: str | Path | None = None, title: str | None = None) -> Figure:
    """A quotient MDP of many abstract states as its adjacency matrix.

    Rows are the states an abstract action starts in, columns where it leads, both sorted by
    the number of abstract actions to the goal (goal first). A cell is coloured by the reward
    of the abstract actions from its row to its column (the largest, if several) and shows
    their number when there are several. Two strips left of the matrix give each row's kind
    (goal, start state, other) and its distance to the goal ("-": none).

    :param quotient: as for :func:`plot_quotient_graph`.
    :param path: write a PNG here when given.
    """
    table = QuotientTable.of(quotient)
    m = len(table.order)
    colour_of = _reward_colours(table.reward_values)
    values = list(colour_of)
    cells = np.full((m, m), -1, dtype=np.int64)  # -1: no abstract action
    filled = table.counts > 0
    cells[filled] = np.searchsorted(values, table.reward[filled])
    cmap = ListedColormap([(1.0, 1.0, 1.0, 1.0), *colour_of.values()])

    side = min(max(4.0, 0.17 * m + 1.5), 24.0)
    figure = Figure(figsize=(side + 2.8, side + 1.2), dpi=100, layout="constrained")
    strip_kind, strip_steps, ax = figure.subplots(1, 3, sharey=True, width_ratios=[1, 1, m])
    kinds = list(KIND_COLOURS)
    kind_index = np.array([kinds.index(k) for k in table.kind])[:, None]
    strip_kind.imshow(kind_index, cmap=ListedColormap(list(KIND_COLOURS.values())), vmin=-0.5, vmax=2.5, aspect="auto")
    far = int(table.steps.max())
    distance = [_distance_colour(int(d), far) for d in table.steps]
    strip_steps.imshow(np.array([c for c, _ in distance])[:, None], aspect="auto")
    font = 7 if m <= 40 else 5
    for i, d in enumerate(table.steps):
        strip_steps.text(0, i, "-" if d < 0 else str(d), ha="center", va="center", fontsize=font, color=distance[i][1])
    ax.imshow(cells, cmap=cmap, vmin=-1.5, vmax=len(values) - 0.5, aspect="auto", interpolation="nearest")
    for i, j in zip(*np.nonzero(table.counts > 1)):
        ax.text(j, i, str(table.counts[i, j]), ha="center", va="center", fontsize=font)
    ax.set_xticks(np.arange(m), [f"s{s}" for s in table.order], rotation=90, fontsize=font)
    strip_kind.set_yticks(np.arange(m), [f"s{s}" for s in table.order], fontsize=font)
    for axis, name in ((strip_kind, "kind"), (strip_steps, "to goal")):
        axis.set_xticks([0], [name], rotation=90, fontsize=7)
    ax.tick_params(axis="y", left=False)
    ax.set_xticks(np.arange(-0.5, m), minor=True)
    ax.set_yticks(np.arange(-0.5, m), minor=True)
    ax.grid(which="minor", color="0.9", linewidth=0.5)
    ax.tick_params(which="minor", length=0)
    ax.set_xlabel("to abstract state")
    strip_kind.set_ylabel("from abstract state (goal first, then by abstract actions to the goal)")
    ax.set_title(
        title
        or f"quotient MDP: {m} abstract states, {int(table.counts.sum())} abstract actions "
        f"(cell: actions from row to column; number: how many)"
    )
    handles = [Patch(facecolor=c, edgecolor="black", label=k) for k, c in KIND_COLOURS.items()]
    handles += [Patch(facecolor=c, edgecolor="black", label=f"reward {v:g}") for v, c in colour_of.items()]
    figure.legend(handles=handles, loc="outside lower center", ncols=len(handles), fontsize=8, frameon=False)
    return _save(figure, path)


def plot_learning_curve(
    steps: np.ndarray,
    rewards: np.ndarray,
    path: str | Path | None = None,
    window: int = 50,
    title: str | None = None,
    max_reward: float | None = None,
) -> Figure:
    """Per-episode reward against time steps, with a moving average over ``window`` episodes
    (a learning curve only where a learner produced the episodes: say so in ``title``).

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
    ax.set_title(title or "reward per episode")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    return _save(figure, path)


# The per-iteration diagnosis of opi_runner.diagnosis: rates on the left axis, blocks on the right.
_DIAGNOSIS_SERIES = (
    ("diag_key_accuracy", "key accuracy", "tab:green"),
    ("diag_missing_rate", "keys missing a block", "tab:red"),
    ("diag_phantom_rate", "keys with a phantom block", "tab:purple"),
    ("diag_uncertain_share", "uncertain keys", "tab:orange"),
    ("diag_ari", "ARI vs minimal", "tab:blue"),
)


def plot_opi_diagnosis(
    trace: Sequence[Mapping[str, float]], path: str | Path | None = None, title: str | None = None
) -> Figure:
    """Where an OPI run went wrong: per iteration, the share of next states whose key is right,
    misses a block or holds a phantom one, the uncertain share and the ARI against the minimal
    partition (:func:`opi_runner.diagnosis.key_diagnosis`), with the number of blocks and of
    abstract states the iteration's keys made (right axis).

    :param trace: ``OPIResult.trace``; entries without the diagnosis metrics are skipped.
    """
    rows = [row for row in trace if "diag_ari" in row]
    figure = Figure(figsize=(7.5, 4.2), dpi=100, layout="constrained")
    ax = figure.subplots()
    iterations = [int(row["iteration"]) for row in rows]
    for key, label, colour in _DIAGNOSIS_SERIES:
        values = [row.get(key, np.nan) for row in rows]
        ax.plot(iterations, values, "o-", color=colour, label=label, linewidth=1.5, markersize=4)
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("OPI iteration")
    ax.set_ylabel("share of live next states (ARI: index)")
    ax.grid(alpha=0.3)
    right = ax.twinx()
    right.plot(iterations, [row["num_blocks"] for row in rows], "s--", color="gray", label="blocks", markersize=3)
    right.plot(
        iterations,
        [row["num_state_blocks"] for row in rows],
        "^:",
        color="black",
        label="abstract states",
        markersize=3,
    )
    right.set_ylabel("count")
    right.set_ylim(bottom=0)
    right.yaxis.set_major_locator(MaxNLocator(integer=True))
    handles = ax.get_legend_handles_labels()[0] + right.get_legend_handles_labels()[0]
    ax.legend(handles=handles, loc="center right", fontsize=7)
    ax.set_title(title or "OPI per iteration, against the minimal homomorphism")
    if iterations:
        ax.set_xticks(iterations)
    return _save(figure, path)
