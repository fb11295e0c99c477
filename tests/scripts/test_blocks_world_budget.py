"""scripts/blocks_world_budget.py as a subprocess on a small grid: its files, and the coverage
claim the README makes from it (a run that tried every state-action pair finds the exact
minimal partition and plans optimally)."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def test_budget_study_writes_table_csv_plot_and_full_coverage_is_exact(tmp_path):
    out = tmp_path / "budget"
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "scripts" / "blocks_world_budget.py"),
            "--steps",
            "4000",
            "10000",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    rows = list(csv.DictReader(out.with_suffix(".csv").open()))
    assert len(rows) == 2 * 12  # 2 budgets x 12 tasks x 1 seed
    assert {(int(r["goal_position"]), int(r["goal_height"])) for r in rows} == {
        (p, h) for p in range(4) for h in range(3)
    }
    covered = [r for r in rows if int(r["unseen_pairs"]) == 0]
    assert covered, "no run visited every pair at 10 000 steps"
    for row in covered:
        assert row["exact"] == "True" and row["optimal_from_every_start"] == "True", row
        assert int(row["num_blocks"]) == int(row["minimal_blocks"])
    # Fewer steps leave pairs unseen: the summary table has one line per budget.
    assert int(rows[0]["unseen_pairs"]) > 0
    table = out.with_suffix(".md").read_text()
    assert "| 4000 |" in table and "| 10000 |" in table
    assert out.with_suffix(".png").stat().st_size > 0


@pytest.mark.parametrize(
    ("args", "message"), [(["--steps", "0"], "--steps must be >= 1"), (["--ta", "-1"], "--ta must be >= 0")]
)
def test_budget_study_rejects_bad_arguments_before_any_run(tmp_path, args, message):
    out = tmp_path / "b"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "blocks_world_budget.py"), *args, "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and message in proc.stderr
    assert not out.with_suffix(".csv").exists()
