"""The sqlite store: first contact from several processes at once."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

SETUP = "import sys; from opi_runner.pipeline.tracking import setup_experiment; print(setup_experiment(sys.argv[1], '', 'x'))"


def test_processes_creating_a_fresh_store_at_once_all_succeed(tmp_path: Path) -> None:
    """Without the lock beside the database, MLflow's table creation races and all but one
    of four processes die ("table latest_metrics already exists")."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    procs = [
        subprocess.Popen([sys.executable, "-c", SETUP, uri], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for _ in range(4)
    ]
    results = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0, 0, 0], [err[-2000:] for _, err in results]
    # All four agree on one experiment.
    assert len({out.strip() for out, _ in results}) == 1
