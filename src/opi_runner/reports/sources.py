"""OPI's sources, job by job: does the partition converge, match the minimal homomorphism, plan?

Reads the finished pucks jobs of one experiment (collect -> partition -> plan at one scale) and
tabulates, per task and setting (the exploration mix ``collect.dqn.explore_succeed_prob``, the
T_a count ``thresholds.ta_counts``, T_a, T_c, the DRN's steps per iteration, the quotient
``plan.quotient``) and seed: the collection (the DQN's greedy success,
rewarded transitions), OPI's partition (converged, blocks, abstract states, ARI against the
minimal homomorphism, and from its last iteration's diagnosis the shares of keys that are right,
miss a block, hold a phantom block or are uncertain, and the share counted toward T_a: a run that
stops splitting because nothing counts has stalled, not converged) and the quotient's planning
reward out of 10.
Jobs with ``partition_from=minimal`` (the classifier fitted on the minimal homomorphism's labels)
are the dataset's planning ceiling: they get a column of their own beside the OPI job of the same
dataset. A summary gives, per task and setting, the seeds converged and the mean planning reward.

Writes ``sources.md`` and ``sources.csv`` into ``results/<experiment>/`` (``--out``), with the
run archive beside them (``runs/<experiment>.jsonl``).

    python -m opi_runner.reports.sources --scale small
"""

from __future__ import annotations

import csv
import statistics
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from opi_runner.reports.markdown import md_table
from opi_runner.reports.store import Run, latest_per, parsed_runs, report_parser, write_report

# The settings that tell two jobs of one task apart (the grid of this report).
SETTINGS = (
    ("collect.dqn.explore_succeed_prob", "explore"),
    ("thresholds.ta_counts", "T_a counts"),
    ("thresholds.ta", "T_a"),
    ("thresholds.tc", "T_c"),
    ("classifier.drn.steps", "DRN steps"),
    ("plan.quotient", "quotient"),
)


# Per-iteration series of a job (OPI's trace as step metrics): the report's iteration tables.
ITERATION_SERIES = (
    ("blocks", "opi/num_blocks", 0),
    ("abstract states", "opi/num_state_blocks", 0),
    ("DRN val. balanced accuracy", "opi/val_balanced_accuracy", 2),
    ("keys right", "opi/diag_key_accuracy", 2),
    ("missing", "opi/diag_missing_rate", 2),
    ("phantom", "opi/diag_phantom_rate", 2),
    ("uncertain", "opi/diag_uncertain_share", 2),
)


@dataclass(frozen=True)
class Source:
    """One OPI job (or its ceiling) of the report."""

    env: str
    seed: int
    setting: tuple[str, ...]
    ceiling: bool
    metrics: dict[str, float]
    history: dict[str, list[tuple[int, float]]]

    @property
    def dataset(self) -> tuple[str, int, str, str]:
        """What identifies the dataset and its planner: the task, the seed, the exploration mix
        and the quotient (a ceiling sits beside the OPI jobs that plan as it does)."""
        return self.env, self.seed, self.setting[0], self.setting[-1]


def sources(runs: Sequence[Run]) -> list[Source]:
    """The report's jobs: pucks runs that planned, the latest per task, setting, seed and kind."""
    keys = ("env.name", "seed", "partition_from", *(key for key, _ in SETTINGS))
    out = []
    for run in latest_per([r for r in runs if "plan/mean_episode_reward" in r.metrics], keys):
        if not run.params.get("env.id", "").startswith("opi/Pucks"):
            continue
        out.append(
            Source(
                env=run.params["env.name"],
                seed=int(run.params["seed"]),
                setting=tuple(run.params.get(key, "") for key, _ in SETTINGS),
                ceiling=run.params.get("partition_from") == "minimal",
                metrics=run.metrics,
                history=run.history,
            )
        )
    return sorted(out, key=lambda s: (s.env, s.setting, s.seed, s.ceiling))


def _number(metrics: dict[str, float], key: str, digits: int = 2) -> str:
    value = metrics.get(key)
    return "" if value is None else (f"{value:.{digits}f}" if digits else f"{value:.0f}")


COLUMNS = (
    ("greedy success", "collect/greedy_success_rate", 2),
    ("rewarded", "collect/rewarded_transitions", 0),
    ("converged", "partition/converged", 0),
    ("blocks", "partition/num_blocks", 0),
    ("abstract states", "partition/num_state_blocks", 0),
    ("ARI", "partition/ari", 2),
    ("keys right", "partition/diag_key_accuracy", 2),
    ("missing", "partition/diag_missing_rate", 2),
    ("phantom", "partition/diag_phantom_rate", 2),
    ("uncertain", "partition/diag_uncertain_share", 2),
    # A run that "converged" with almost nothing counted toward T_a stalled rather than settled.
    ("counted", "partition/diag_counted_share", 2),
    ("DRN val. bacc", "partition/val_balanced_accuracy", 2),
    ("plan reward", "plan/mean_episode_reward", 1),
)


def rows(found: Sequence[Source]) -> tuple[list[str], list[list[str]]]:
    """The per-job table: one row per OPI job, with its dataset's ceiling beside it (a ceiling
    without an OPI job of its setting gets a row of its own)."""
    ceilings = {s.dataset: s for s in found if s.ceiling}
    header = ["task", *(name for _, name in SETTINGS), "seed", *(name for name, _, _ in COLUMNS), "ceiling"]
    table, used = [], set()
    for s in found:
        if s.ceiling:
            continue
        ceiling = ceilings.get(s.dataset)
        used.add(s.dataset)
        cells = [_number(s.metrics, key, digits) for _, key, digits in COLUMNS]
        table.append(
            [
                s.env,
                *s.setting,
                str(s.seed),
                *cells,
                _number(ceiling.metrics, "plan/mean_episode_reward", 1) if ceiling else "",
            ]
        )
    for dataset, s in sorted(ceilings.items()):
        if dataset in used:
            continue
        cells = [_number(s.metrics, key, digits) if key.startswith("collect/") else "" for _, key, digits in COLUMNS]
        table.append(
            [
                s.env,
                s.setting[0],
                "(minimal)",
                "",  # T_a and T_c: no OPI
                "",
                *s.setting[4:],
                str(s.seed),
                *cells,
                _number(s.metrics, "plan/mean_episode_reward", 1),
            ]
        )
    return header, table


# A partition that stopped splitting while less than this share of its keys counted toward T_a
# stalled (no split could pass T_a) rather than converged.
STALLED_BELOW = 0.1


def stalled(source: Source) -> bool:
    """OPI stopped because almost no next state counted toward T_a."""
    return source.metrics.get("partition/diag_counted_share", 1.0) < STALLED_BELOW


def summary(found: Sequence[Source]) -> tuple[list[str], list[list[str]]]:
    """Per task and setting: seeds converged (stalled ones apart), mean planning reward (range),
    mean ceiling."""
    header = [
        "task",
        *(name for _, name in SETTINGS),
        "seeds",
        "converged",
        "stalled",
        "plan reward (mean, range)",
        "ceiling (mean)",
    ]
    groups: dict[tuple[str, tuple[str, ...]], list[Source]] = {}
    for s in found:
        if not s.ceiling:
            groups.setdefault((s.env, s.setting), []).append(s)
    ceilings = {s.dataset: s for s in found if s.ceiling}
    table = []
    for (env, setting), members in sorted(groups.items()):
        rewards = [m.metrics["plan/mean_episode_reward"] for m in members]
        converged = sum(m.metrics.get("partition/converged", 0.0) == 1.0 and not stalled(m) for m in members)
        stuck = sum(m.metrics.get("partition/converged", 0.0) == 1.0 and stalled(m) for m in members)
        tops = [ceilings[m.dataset].metrics["plan/mean_episode_reward"] for m in members if m.dataset in ceilings]
        table.append(
            [
                env,
                *setting,
                str(len(members)),
                f"{converged} of {len(members)}",
                str(stuck),
                f"{statistics.fmean(rewards):.1f} ({min(rewards):.1f}-{max(rewards):.1f})",
                f"{statistics.fmean(tops):.1f} ({len(tops)} seeds)" if tops else "",
            ]
        )
    return header, table


def iterations(found: Sequence[Source]) -> list[str]:
    """Markdown: OPI's iterations, one small table per OPI job (the diagnosis as it went)."""
    lines: list[str] = []
    for s in found:
        if s.ceiling or not s.history.get("opi/num_blocks"):
            continue
        steps = sorted({step for _, key, _ in ITERATION_SERIES for step, _ in s.history.get(key, [])})
        by_name = {name: dict(s.history.get(key, [])) for name, key, _ in ITERATION_SERIES}
        setting = ", ".join(f"{label} {value}" for (_, label), value in zip(SETTINGS, s.setting))
        lines += [f"#### {s.env}, seed {s.seed} ({setting})", ""]
        header = ["iteration", *(name for name, _, _ in ITERATION_SERIES)]
        rows = []
        for step in steps:
            cells = []
            for name, _, digits in ITERATION_SERIES:
                value = by_name[name].get(step)
                cells.append("" if value is None else (f"{value:.{digits}f}" if digits else f"{value:.0f}"))
            rows.append("| " + " | ".join([str(step), *cells]) + " |")
        lines += [md_table(header, rows), ""]
    return lines


def write_outputs(found: Sequence[Source], out: Path, experiment: str) -> None:
    out.mkdir(parents=True, exist_ok=True)
    header, table = rows(found)
    with open(out / "sources.csv", "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(header)
        writer.writerows(table)
    sum_header, sum_table = summary(found)
    text = [
        f"# OPI's sources ({experiment})",
        "",
        "Per task and setting: seeds whose OPI converged (below the 10-block cap), seeds whose OPI "
        f"stalled instead (it stopped with less than {STALLED_BELOW:.0%} of its keys counted toward T_a), "
        "and the quotient's planning reward out of 10; the ceiling is the same dataset's plan with the classifier fitted on "
        "the minimal homomorphism's labels (`partition_from=minimal`).",
        "",
        md_table(sum_header, ["| " + " | ".join(r) + " |" for r in sum_table]),
        "",
        "Job by job (ARI against the minimal homomorphism; keys right / missing / phantom / uncertain / counted: "
        "shares of the live next states at OPI's last iteration, `opi/diag_*` per iteration in MLflow):",
        "",
        md_table(header, ["| " + " | ".join(r) + " |" for r in table]),
        "",
        "### OPI's iterations",
        "",
        "Per job, the partition each iteration's classifier was fitted on (blocks), the abstract states "
        "its keys made, the DRN's validation balanced accuracy and the diagnosis of its keys:",
        "",
        *iterations(found),
    ]
    (out / "sources.md").write_text("\n".join(text))


def main(argv: list[str] | None = None) -> int:
    parser = report_parser(__doc__)
    args = parser.parse_args(argv)
    experiment = args.experiment or f"sources-{args.scale}"
    stored = parsed_runs(args, experiment, tuple(key for _, key, _ in ITERATION_SERIES))
    found = sources(stored)
    if not found:
        raise SystemExit(f"error: no finished pucks job that planned in {experiment!r}")
    write_report(args, experiment, stored, lambda out: write_outputs(found, out, experiment))
    print(f"wrote {args.out}/sources.md and sources.csv ({len(found)} jobs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
