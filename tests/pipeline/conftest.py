"""Helpers for pipeline tests: run.py as a subprocess into a temporary store and cache."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


class Runner:
    """Runs ``run.py`` with tracking and the cache in a temporary directory."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.uri = f"sqlite:///{tmp / 'mlflow.db'}"

    def args(self, *overrides: str) -> list[str]:
        """Flags (``-m``) first: argparse wants the overrides together after them."""
        flags = [o for o in overrides if o.startswith("-")]
        overrides = tuple(o for o in overrides if not o.startswith("-"))
        return [
            *flags,
            f"tracking.uri={self.uri}",
            f"cache_dir={self.tmp / 'cache'}",
            f"hydra.run.dir={self.tmp / 'outputs'}",
            f"hydra.sweep.dir={self.tmp / 'multirun'}",
            *overrides,
        ]

    def __call__(self, *overrides: str, timeout: float = 600, check: bool = True) -> subprocess.CompletedProcess:
        env = {**os.environ, "OPI_PROJECT_ROOT": str(ROOT), "PYTHONUNBUFFERED": "1"}
        proc = subprocess.run(
            [sys.executable, str(ROOT / "run.py"), *self.args(*overrides)],
            cwd=self.tmp,
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout,
        )
        if check and proc.returncode != 0:
            raise AssertionError(f"run.py failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}")
        return proc

    def runs(self, experiment: str = "opi-runner"):
        from opi_runner.reports.store import open_client

        client = open_client(self.uri)  # waits while a job is still creating the store
        exp = client.get_experiment_by_name(experiment)
        assert exp is not None, "experiment was not created"
        return client.search_runs([exp.experiment_id], max_results=1000)


@pytest.fixture
def runner(tmp_path: Path) -> Runner:
    return Runner(tmp_path)
