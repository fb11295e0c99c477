"""Table 1: time steps to 80% success, options vs the two DQN baselines, on the 10 transfer pairs.

    python -m opi_runner.pipeline.table1 run --scale small --trials 5     # the multiruns (resumable)
    python -m opi_runner.pipeline.table1 report --scale small             # tables from MLflow only

``run`` launches one Hydra multirun per pair (``+sweep=table1_methods``: 3 methods x trials),
each into the MLflow experiment ``table1-<scale>``; finished jobs are skipped on a rerun and the
source stages are cached per seed, shared by the three methods. ``report`` reads that
experiment and writes ``table1.md``, ``table1.csv`` and ``table1.tex``: mean +- std of the trials
that reached the target ("(k/n)" when only k of n did), "-" where none did, bold where Welch's
t-test (scipy) gives P < 0.1 against both baselines, and the paper's numbers beside ours.
"""

from __future__ import annotations

import csv
import math
import sys
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from opi_runner.pipeline.cli import launch_multirun, report_parser
from opi_runner.pipeline.tracking import finished_runs

METHODS = ("options", "baseline", "share_weights")
METHOD_TITLES = {"options": "Options", "baseline": "Baseline", "share_weights": "Share weights"}
# pair config name -> (source env, target env, title)
PAIRS: dict[str, tuple[str, str, str]] = {
    "stack2_to_stack3": ("pucks_stack2", "pucks_stack3", "2 stack -> 3 stack"),
    "stack3_to_two_stacks": ("pucks_stack3", "pucks_two_stacks", "3 stack -> 2 and 2 stacks"),
    "stack2_to_stairs3": ("pucks_stack2", "pucks_stairs3", "2 stack -> stairs 3"),
    "stack3_to_stairs3": ("pucks_stack3", "pucks_stairs3", "3 stack -> stairs 3"),
    "stack2_to_component3": ("pucks_stack2", "pucks_component3", "2 stack -> component 3"),
    "stairs3_to_stack3": ("pucks_stairs3", "pucks_stack3", "stairs 3 -> 3 stack"),
    "stairs3_to_two_stacks": ("pucks_stairs3", "pucks_two_stacks", "stairs 3 -> 2 and 2 stacks"),
    "stairs3_to_component3": ("pucks_stairs3", "pucks_component3", "stairs 3 -> component 3"),
    "component3_to_stack3": ("pucks_component3", "pucks_stack3", "component 3 -> 3 stack"),
    "component3_to_stairs3": ("pucks_component3", "pucks_stairs3", "component 3 -> stairs 3"),
}
# The paper's Table 1 (SPEC 6): (mean, std) per method, None for "-" (never reached).
PAPER: dict[str, tuple[tuple[float, float] | None, ...]] = {
    "stack2_to_stack3": ((2558, 910), (5335, 1540), (10174, 5855)),
    "stack3_to_two_stacks": ((2382, 432), None, (3512, 518)),
    "stack2_to_stairs3": ((2444, 487), (4061, 1382), (4958, 3514)),
    "stack3_to_stairs3": ((1952, 606), (4061, 1382), (5303, 3609)),
    "stack2_to_component3": ((2781, 605), (3394, 999), (6641, 5582)),
    "stairs3_to_stack3": ((3947, 873), (5335, 1540), (6563, 4299)),
    "stairs3_to_two_stacks": ((5552, 3778), None, (5008, 1998)),
    "stairs3_to_component3": ((3996, 2693), (3394, 999), (4856, 3600)),
    "component3_to_stack3": ((3729, 742), (5335, 1540), (8540, 4908)),
    "component3_to_stairs3": ((3310, 627), (4061, 1382), (2918, 328)),
}
P_THRESHOLD = 0.1
TRIALS = {"smoke": 1, "small": 5, "paper": 10}


def experiment_name(scale: str) -> str:
    return f"table1-{scale}"


@dataclass
class Cell:
    """The trials of one (pair, method): steps to 80% per trial, NaN for never."""

    steps: list[float]

    @property
    def reached(self) -> np.ndarray:
        values = np.asarray(self.steps, dtype=float)
        return values[np.isfinite(values)]

    def text(self) -> str:
        """The cell: mean +- std of the trials that reached the target, "-" when none did;
        "(k/n)" is added when only k of the n trials did, "not run" when there are no trials."""
        r, n = self.reached, len(self.steps)
        if not n:
            return "not run"
        text = f"{r.mean():.0f} +- {r.std(ddof=1) if len(r) > 1 else 0.0:.0f}" if len(r) else "-"
        return text if len(r) == n else f"{text} ({len(r)}/{n})"


def beats(options: Cell, baseline: Cell) -> bool:
    """Options significantly faster than a baseline: Welch's t-test P < 0.1 with a lower mean,
    or the baseline never reached the target while options did (the paper bolds those).

    Conservative where budgets censor trials: options must have reached the target in every
    trial, and a baseline's trials that never did are left out (which can only make it look
    faster)."""
    from scipy.stats import ttest_ind

    a, b = options.reached, baseline.reached
    if not len(a) or len(a) < len(options.steps):
        return False
    if not len(b):
        return True
    if len(a) < 2 or len(b) < 2 or a.mean() >= b.mean():
        return False
    return bool(ttest_ind(a, b, equal_var=False).pvalue < P_THRESHOLD)


def collect_cells(runs: Iterable[dict]) -> dict[str, dict[str, Cell]]:
    """Group finished runs by pair and method. Each run: {"pair", "method", "steps_to_80pct"}."""
    cells: dict[str, dict[str, Cell]] = defaultdict(lambda: {m: Cell([]) for m in METHODS})
    for run in runs:
        if run["pair"] in PAIRS and run["method"] in METHODS:
            cells[run["pair"]][run["method"]].steps.append(float(run["steps_to_80pct"]))
    return cells


def runs_from_mlflow(uri: str, experiment: str) -> list[dict]:
    """The FINISHED transfer runs of an experiment, as collect_cells wants them."""
    found = finished_runs(uri, experiment, "run `table1 run` first")
    return [
        {
            "pair": r.data.params.get("transfer.name"),
            "method": r.data.params.get("transfer.method"),
            "steps_to_80pct": r.data.metrics.get("transfer/steps_to_80pct", math.nan),
        }
        for r in found
        if "transfer/num_timesteps" in r.data.metrics
    ]


def _paper_text(value: tuple[float, float] | None) -> str:
    return "-" if value is None else f"{value[0]:.0f} +- {value[1]:.0f}"


def write_tables(cells: dict[str, dict[str, Cell]], out: Path, scale: str) -> list[list[str]]:
    """Write table1.md/.csv/.tex (rows in the paper's order) and return the csv rows."""
    out.mkdir(parents=True, exist_ok=True)
    header = (
        ["pair", "trials"]
        + [f"{METHOD_TITLES[m]} (ours)" for m in METHODS]
        + [f"{METHOD_TITLES[m]} (paper)" for m in METHODS]
    )
    rows, md, tex = [], [], []
    for pair, (_, _, title) in PAIRS.items():
        cell = cells.get(pair, {m: Cell([]) for m in METHODS})
        trials = max(len(cell[m].steps) for m in METHODS)
        bold = beats(cell["options"], cell["baseline"]) and beats(cell["options"], cell["share_weights"])
        ours = [cell[m].text() for m in METHODS]
        paper = [_paper_text(v) for v in PAPER[pair]]
        rows.append([title, str(trials), *ours, *paper])
        md_ours = [f"**{ours[0]}**" if bold else ours[0], *ours[1:]]
        md.append(f"| {title} | {trials} | " + " | ".join(md_ours) + " | " + " | ".join(paper) + " |")
        tex_ours = [o.replace("+-", r"$\pm$") for o in ours]
        if bold:
            tex_ours[0] = r"\textbf{" + tex_ours[0] + "}"
        tex_title = title.replace("->", r"$\to$")
        tex_paper = [p.replace("+-", r"$\pm$") for p in paper]
        tex.append(f"{tex_title} & {trials} & " + " & ".join(tex_ours + tex_paper) + r" \\")
    with open(out / "table1.csv", "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(header)
        writer.writerows(rows)
    (out / "table1.md").write_text(
        f"Table 1 (scale={scale}): time steps until the goal was reached in >= 80% of a 50-episode window; "
        "mean +- std over the trials that reached it, (k/n) when only k of n trials did; '-' never; "
        "bold: Welch's t-test P < 0.1 against both baselines.\n\n"
        "| " + " | ".join(header) + " |\n|" + "---|" * len(header) + "\n" + "\n".join(md) + "\n"
    )
    (out / "table1.tex").write_text(
        "\\begin{tabular}{l|c|ccc|ccc}\n\\hline\n"
        "Task & trials & Options & Baseline & Share weights & Options (paper) & Baseline (paper) & Share weights (paper) \\\\\n"
        "\\hline\n" + "\n".join(tex) + "\n\\hline\n\\end{tabular}\n"
    )
    return rows


def run_pairs(scale: str, trials: int, pairs: list[str], extra: list[str]) -> int:
    """One resumable multirun per pair; returns the number of pairs whose multirun failed."""
    failed = 0
    for pair in pairs:
        source = PAIRS[pair][0]
        failed += not launch_multirun(
            [
                "+sweep=table1_methods",
                f"env={source}",
                f"transfer={pair}",
                f"scale={scale}",
                f"seed=range({trials})",
                f"tracking.experiment={experiment_name(scale)}",
                *extra,
            ]
        )
    return failed


def main(argv: list[str] | None = None) -> int:
    parser = report_parser(__doc__, TRIALS)
    parser.add_argument(
        "--trials", type=int, default=None, help="trials per method (default: 10 paper, 5 small, 1 smoke)"
    )
    parser.add_argument("--pairs", nargs="*", default=list(PAIRS), choices=list(PAIRS))
    args = parser.parse_intermixed_args(argv)
    failed = 0
    if args.command == "run":
        extra = [*args.overrides, f"tracking.uri={args.tracking_uri}"]
        failed = run_pairs(args.scale, args.trials or TRIALS[args.scale], args.pairs, extra)
        if failed:
            print(f"{failed} pair(s) had failing jobs; rerun to retry them (finished jobs are skipped)")
    rows = write_tables(
        collect_cells(runs_from_mlflow(args.tracking_uri, experiment_name(args.scale))), args.out, args.scale
    )
    print((args.out / "table1.md").read_text())
    print(f"wrote {args.out}/table1.md, table1.csv, table1.tex ({len(rows)} rows)")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
