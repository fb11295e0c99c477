"""Learned blocks against the ground truth: which of the task's action types each OPI block holds.

    python -m opi_runner.reports.blocks --scale small    # results/fig5-small/blocks.md
    python -m opi_runner.reports.blocks --experiment table1-small --env pucks_stack3

For each finished run of the experiment (``fig5-<scale>`` unless ``--experiment`` names another;
the latest run per task, cell and seed) whose transitions carry ground-truth labels (the stack
tasks: :func:`opi_runner.envs.pucks_world.label_names`), the partition and the dataset come from
the stage cache entries the run's tags name (``opi.cache.partition``, ``opi.cache.collect``): in
the project's stage cache, the stage cache of the frozen snapshot of the run's commit
(``scripts/frozen.sh``), or a ``--cache-dir``. The report writes, per run, the contingency table
of action type (rows) against learned block (columns; the rewarded blocks marked) and the blocks
that mix action types: a column with two action types is a merge, an action type in two columns
a split. For a merge it gives the abstract states (as the blocks of their keys) that each of its
action types leads to: types that lead to the same ones are stable under the partition, so OPI
has nothing to split them by. With ``--plan`` it also plays each run's planning evaluation
again (the same quotient, policy, seeds and episodes as the plan stage) and counts its steps per
abstract state, block chosen and the action type the env says each action was: where a plan
that is right in the abstract fails in the real task. ``--plan most-confident`` replays it with
the chosen block's most confident action instead of the paper's sampling by confidence. Runs
whose entries are gone, or whose task has no ground truth, are listed as skipped; with no table
at all (e.g. a fresh clone, which has no stage cache) nothing is written.
"""

from __future__ import annotations

import pickle
import sys
from collections import Counter
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from opi_runner.project import project_root, snapshot_dir, stage_cache
from opi_runner.quotient import QuotientPolicy, evaluate
from opi_runner.reports.markdown import md_table
from opi_runner.reports.store import Run, env_kwargs, latest_per, parsed_runs, report_parser, write_results

#: The params that name one partition (a task, a cell, a seed): its latest run counts.
RUN_PARAMS = ("env.name", "thresholds.ta", "thresholds.tc", "seed")
#: The tags of the stage cache entries a run's partition and dataset are in.
PARTITION_TAG, DATASET_TAG = "opi.cache.partition", "opi.cache.collect"
#: A block mixes action types when its second largest one holds at least this share of it.
MIX_SHARE = 0.1


def contingency(block_labels: np.ndarray, reference: np.ndarray, num_types: int) -> np.ndarray:
    """``(num_types, K)`` counts of transitions per ground-truth action type and learned block
    (blocks ``0..K-1``, ``K`` the largest label + 1, so an empty block keeps its column)."""
    blocks = np.asarray(block_labels, dtype=np.int64).reshape(-1)
    types = np.asarray(reference, dtype=np.int64).reshape(-1)
    if blocks.shape != types.shape:
        raise ValueError(f"{blocks.size} block labels but {types.size} ground-truth labels")
    if types.size and (types.min() < 0 or types.max() >= num_types):
        raise ValueError(f"ground-truth labels must be in [0, {num_types}), got {types.min()}..{types.max()}")
    table = np.zeros((num_types, int(blocks.max()) + 1 if blocks.size else 0), dtype=np.int64)
    np.add.at(table, (types, blocks), 1)
    return table


def mixed_blocks(table: np.ndarray, share: float = MIX_SHARE) -> list[tuple[int, list[int]]]:
    """The blocks whose second largest action type holds at least ``share`` of the block: each
    as ``(block, its action types of >= share, largest first)``."""
    mixed = []
    for block in range(table.shape[1]):
        column = table[:, block]
        order = np.argsort(-column, kind="stable")
        kept = [int(t) for t in order if column.sum() and column[t] >= share * column.sum()]
        if len(kept) >= 2:
            mixed.append((block, kept))
    return mixed


def next_states_text(keys: np.ndarray, goal_key: int, next_keys: np.ndarray, top: int = 3) -> str:
    """The ``top`` most common abstract states some transitions lead to, each as the blocks of
    its key ("goal" for the goal) and its count: ``"{0, 2, 3} 956, {0, 2} 17"``."""
    ids, counts = np.unique(np.asarray(next_keys), return_counts=True)
    order = np.argsort(-counts, kind="stable")[:top]
    return ", ".join(f"{key_text(keys, goal_key, int(ids[i]))} {counts[i]}" for i in order)


def key_text(keys: np.ndarray, goal_key: int, k: int) -> str:
    """Abstract state ``k`` as the blocks of its key: ``"{0, 2, 3}"``; "goal", or "unseen" for
    a key absent from the data (-1)."""
    if k == goal_key:
        return "goal"
    return "unseen" if k < 0 else "{" + ", ".join(map(str, np.flatnonzero(keys[k]))) + "}"


def table_md(table: np.ndarray, names: Sequence[str], block_rewards: Sequence[float]) -> str:
    """The contingency table as markdown: one row per action type seen, one column per block."""
    header = ["action type"] + [
        f"block {k}" + (f" (r = {block_rewards[k]:g})" if block_rewards[k] else "") for k in range(table.shape[1])
    ]
    lines = ["| " + " | ".join([names[t], *map(str, row)]) + " |" for t, row in enumerate(table) if row.any()]
    return md_table(header, lines)


def run_env(run: Run) -> gym.Env:
    """A fresh env as the run's params (``env.id``, ``env.kwargs.*``) make it."""
    import opi_runner.envs  # noqa: F401  (registers the envs)

    return gym.make(run.params["env.id"], **env_kwargs(run))


def task_label_names(run: Run) -> tuple[str, ...] | None:
    """The ground-truth label names of the run's env (None: its task has none)."""
    env = run_env(run)
    try:
        return getattr(env.unwrapped, "label_names", None)
    finally:
        env.close()


class _RecordingPolicy(QuotientPolicy):
    """A :class:`~opi_runner.quotient.QuotientPolicy` that notes each step's abstract state and
    the predicted block of the action it takes. It predicts once per step (the classifier over
    every action is the cost of a step) and acts exactly as the plain policy: the same rng draws.
    With ``most_confident`` it takes the chosen block's most confident action instead of sampling
    one in proportion to confidence (the paper's rule): a check of the grounding, not a method."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.steps: list[tuple[int, int]] = []
        self.most_confident = False
        self._prediction: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def action_distribution(self, obs: Any) -> tuple[np.ndarray, np.ndarray | None]:
        actions, weights = super().action_distribution(obs)
        if self.most_confident:
            return actions[[0 if weights is None else int(np.argmax(weights))]], None
        return actions, weights

    def predict(self, obs: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self._prediction if self._prediction is not None else super().predict(obs)

    def act(self, obs: Any) -> int:
        self._prediction = super().predict(obs)
        try:
            state, action = self.abstract_state(obs), super().act(obs)
            self.steps.append((state, int(self._prediction[0][action])))
        finally:
            self._prediction = None
        return action


class _ActionLabels(gym.Wrapper):
    """Notes the ground-truth type of every action taken (``info["action_label"]``, -1 unknown)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.labels: list[int] = []

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.labels.append(int(info.get("action_label", -1)))
        return obs, reward, terminated, truncated, info


PLAN_RULES = ("sample", "most-confident")


def replay_plan(run: Run, result: Any, names: Sequence[str], rule: str = "sample") -> str:
    """The run's planning evaluation played again (the plan stage's quotient, policy, episodes and
    seeds, so the same episodes), as markdown: its success count beside the logged one, then
    the steps per abstract state, block the policy chose and the action type the env says the
    action was (``info["action_label"]``), most frequent first. ``rule="most-confident"`` plays
    it with the chosen block's most confident action instead of the paper's sampling."""
    if rule not in PLAN_RULES:
        raise ValueError(f"rule must be one of {PLAN_RULES}, got {rule!r}")
    if "torch" in sys.modules:
        import torch

        # One state per forward pass; two threads beside busy sweeps make torch many times slower.
        torch.set_num_threads(1)
    p = run.params
    seed, episodes = int(p["seed"]), int(p.get("plan.episodes", 50))
    policy = _RecordingPolicy.from_partition(
        result, tc=float(p["thresholds.tc"]), rng=np.random.default_rng(seed), gamma=float(p.get("plan.gamma", 0.99))
    )
    policy.most_confident = rule == "most-confident"
    env = _ActionLabels(run_env(run))
    evaluation = evaluate(env, policy, episodes=episodes, seed=seed)
    env.close()
    counts = Counter((state, block, label) for (state, block), label in zip(policy.steps, env.labels, strict=True))
    lines = [
        f"| {key_text(result.keys, result.goal_key, state)} | {block} | {names[label] if label >= 0 else '?'} | {n} |"
        for (state, block, label), n in counts.most_common()
    ]
    logged = run.metrics.get("plan/success_rate")
    head = (
        "Planning replayed"
        + (" with the chosen block's most confident action" if policy.most_confident else "")
        + f" ({episodes} episodes, seed {seed}): {int(evaluation.successes.sum())} reached the goal"
        + (f" (the run logged a success rate of {logged:.2f})" if logged is not None else "")
        + f", {len(policy.steps)} steps:\n\n"
    )
    return head + md_table(["abstract state", "block chosen", "action type", "steps"], lines)


def cache_roots(run: Run, root: Path, extra: Sequence[Path] = ()) -> list[Path]:
    """Where the run's stage cache entries may be: ``extra``, the project's stage cache, and
    that of the frozen snapshot of the run's commit."""
    commit = run.tags.get("git.commit", "")
    roots = [*extra, stage_cache(root)]
    if commit:
        roots.append(stage_cache(snapshot_dir(root, commit)))
    return roots


def _entry(key: str, roots: Sequence[Path], name: str) -> Path | None:
    return next((r / key / name for r in roots if key and (r / key / name).is_file()), None)


def run_section(run: Run, roots: Sequence[Path], plan: str | None = None) -> tuple[str | None, str]:
    """``(markdown section, "")`` for a run, or ``(None, why it is skipped)``; with ``plan`` (a
    rule of :data:`PLAN_RULES`), the section ends with :func:`replay_plan`."""
    from opi_runner.experience import TransitionStore

    partition = _entry(run.tags.get(PARTITION_TAG, ""), roots, "partition.pkl")
    dataset = _entry(run.tags.get(DATASET_TAG, ""), roots, "dataset.npz")
    if partition is None or dataset is None:
        return None, "its stage cache entries are not in " + ", ".join(map(str, roots))
    names = task_label_names(run)
    if names is None:
        return None, "its task has no ground-truth labels"
    labels = TransitionStore.load(dataset).labels
    if labels is None or (labels < 0).any():
        return None, "its dataset has no ground-truth labels"
    with open(partition, "rb") as fh:
        result = pickle.load(fh)
    table = contingency(result.block_labels, labels, len(names))
    m, p = run.metrics, run.params
    title = (
        f"#### {p['env.name']}, seed {p['seed']}, T_a = {p['thresholds.ta']}, T_c = {p['thresholds.tc']}: "
        f"{result.num_blocks} blocks, {result.stop_reason}; planning reward {m.get('plan/mean_episode_reward', float('nan')):.1f}"
    )
    block_labels = np.asarray(result.block_labels)
    notes = []
    for block, types in mixed_blocks(table):
        parts = []
        for t in types:
            leads_to = result.next_keys[(block_labels == block) & (labels == t)]
            parts.append(
                f"{names[t]} ({table[t, block]}; next: {next_states_text(result.keys, result.goal_key, leads_to)})"
            )
        notes.append(f"- block {block}: " + "; ".join(parts))
    notes_text = "\n".join(notes) if notes else "- no block mixes action types"
    section = (
        f"{title}\n\n{table_md(table, names, result.block_rewards)}\nBlocks that mix action types:\n\n{notes_text}\n"
    )
    if plan:
        section += "\n" + replay_plan(run, result, names, plan)
    return section, ""


def _order(run: Run) -> tuple:
    p = run.params
    return (
        p.get("env.name", ""),
        int(p.get("thresholds.ta", 0)),
        float(p.get("thresholds.tc", 0)),
        int(p.get("seed", 0)),
    )


def report(runs: Iterable[Run], roots_of, env: str | None = None, plan: str | None = None) -> tuple[str, int]:
    """The report's markdown for ``runs`` (of ``env`` only, if given) and how many had a table;
    ``roots_of(run)`` gives the cache roots to search (:func:`cache_roots`); ``plan``: each
    section replays the run's planning with that rule (:func:`replay_plan`)."""
    sections, skipped = [], []
    for run in sorted(runs, key=_order):
        if "env.id" not in run.params or (env and run.params.get("env.name") != env):
            continue
        section, why = run_section(run, roots_of(run), plan)
        if section is None:
            p = run.params
            skipped.append(
                f"- {p['env.name']} seed {p.get('seed')} T_a {p.get('thresholds.ta')} T_c {p.get('thresholds.tc')}: {why}"
            )
        else:
            sections.append(section)
    text = "\n".join(sections)
    if skipped:
        text += "\nSkipped:\n\n" + "\n".join(skipped) + "\n"
    return text, len(sections)


def main(argv: list[str] | None = None) -> int:
    parser = report_parser(__doc__)
    parser.add_argument("--env", default=None, help="only the runs of this env (its name, e.g. pucks_stack3)")
    parser.add_argument(
        "--plan",
        nargs="?",
        const="sample",
        choices=PLAN_RULES,
        help="replay each run's planning evaluation and count its steps per abstract state, block and action type; "
        "'most-confident' replays it taking the chosen block's most confident action (default: sample, the paper's rule)",
    )
    parser.add_argument(
        "--cache-dir", type=Path, action="append", default=[], help="another stage cache to search (repeatable)"
    )
    args = parser.parse_args(argv)
    experiment = args.experiment or f"fig5-{args.scale}"
    stored = parsed_runs(args, experiment)
    # Runs that built no partition (Table 1's baselines, share-weights) have nothing to show.
    runs = latest_per([r for r in stored if PARTITION_TAG in r.tags], RUN_PARAMS)
    root = project_root()
    text, tables = report(runs, lambda run: cache_roots(run, root, args.cache_dir), args.env, args.plan)
    if not tables:
        # A checkout without the runs' stage cache (a fresh clone) must not overwrite a committed report.
        print(f"no run of {experiment!r} has its stage cache entries and ground truth: nothing written\n{text}")
        return 1
    head = (
        f"# OPI's blocks against the ground truth: {experiment}\n\n"
        "Rows: the task's action types (`label_names`); columns: the learned state-action blocks; "
        "counts of the dataset's transitions. `python -m opi_runner.reports.blocks` wrote it.\n\n"
    )
    # A replay by another rule than the paper's gets a file of its own beside the paper's.
    name = f"blocks{'' if args.plan in (None, 'sample') else '_' + args.plan}.md"
    write_results(args.out, lambda out: (out / name).write_text(head + text), force=args.force)
    print(f"wrote {args.out / name} ({tables} runs with a table)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
