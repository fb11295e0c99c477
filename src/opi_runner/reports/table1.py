"""Table 1: time steps to 80% success, options vs the two DQN baselines, on the 10 transfer pairs.

    make reproduce-table1 SCALE=small     # run.py -m +sweep=table1_small, then this report
    python -m opi_runner.reports.table1 --scale small

Reads the MLflow experiment ``table1-<scale>`` and writes ``table1.md``, ``table1.csv`` and
``table1.tex``: mean +- std of the trials that reached the target ("(k/n)" when only k of n did),
"-" where none did, bold where Welch's t-test (scipy) gives P < 0.1 against both baselines, and
the paper's numbers beside ours.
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

from opi_runner.reports.store import Run, finished_runs, report_parser

METHODS = ("options", "baseline", "share_weights")
METHOD_TITLES = {"options": "Options", "baseline": "Baseline", "share_weights": "Share weights"}
# The paper's rows in its order: pair config name -> (title, (mean, std) per method, None for
# "-", never reached; SPEC 6). Which pairs run is multirun_templates/sweep/table1_<scale>.yaml's.
PAPER: dict[str, tuple[str, tuple[tuple[float, float] | None, ...]]] = {
    "stack2_to_stack3": ("2 stack -> 3 stack", ((2558, 910), (5335, 1540), (10174, 5855))),
    "stack3_to_two_stacks": ("3 stack -> 2 and 2 stacks", ((2382, 432), None, (3512, 518))),
    "stack2_to_stairs3": ("2 stack -> stairs 3", ((2444, 487), (4061, 1382), (4958, 3514))),
    "stack3_to_stairs3": ("3 stack -> stairs 3", ((1952, 606), (4061, 1382), (5303, 3609))),
    "stack2_to_component3": ("2 stack -> component 3", ((2781, 605), (3394, 999), (6641, 5582))),
    "stairs3_to_stack3": ("stairs 3 -> 3 stack", ((3947, 873), (5335, 1540), (6563, 4299))),
    "stairs3_to_two_stacks": ("stairs 3 -> 2 and 2 stacks", ((5552, 3778), None, (5008, 1998))),
    "stairs3_to_component3": ("stairs 3 -> component 3", ((3996, 2693), (3394, 999), (4856, 3600))),
    "component3_to_stack3": ("component 3 -> 3 stack", ((3729, 742), (5335, 1540), (8540, 4908))),
    "component3_to_stairs3": ("component 3 -> stairs 3", ((3310, 627), (4061, 1382), (2918, 328))),
}
P_THRESHOLD = 0.1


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
        if run["pair"] in PAPER and run["method"] in METHODS:
            cells[run["pair"]][run["method"]].steps.append(float(run["steps_to_80pct"]))
    return cells


def transfer_trials(runs: Iterable[Run]) -> list[dict]:
    """The finished transfer runs, as :func:`collect_cells` wants them (NaN: never reached)."""
    return [
        {
            "pair": r.params.get("transfer.name"),
            "method": r.params.get("transfer.method"),
            "steps_to_80pct": r.metrics.get("transfer/steps_to_80pct", math.nan),
        }
        for r in runs
        if "transfer/num_timesteps" in r.metrics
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
    for pair, (title, paper_cells) in PAPER.items():
        cell = cells.get(pair, {m: Cell([]) for m in METHODS})
        trials = max(len(cell[m].steps) for m in METHODS)
        bold = beats(cell["options"], cell["baseline"]) and beats(cell["options"], cell["share_weights"])
        ours = [cell[m].text() for m in METHODS]
        paper = [_paper_text(v) for v in paper_cells]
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


def main(argv: list[str] | None = None) -> int:
    args = report_parser(__doc__).parse_args(argv)
    experiment = args.experiment or f"table1-{args.scale}"
    cells = collect_cells(transfer_trials(finished_runs(args.tracking_uri, experiment)))
    rows = write_tables(cells, args.out, args.scale)
    print((args.out / "table1.md").read_text())
    print(f"wrote {args.out}/table1.md, table1.csv, table1.tex ({len(rows)} rows)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
