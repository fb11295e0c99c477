"""Scheduler tests (`make test-cluster`): run.py sweeps on a real SLURM cluster or Ray, into a temporary store.

Deselected from `make test` (pyproject addopts); `make test-cluster` brings up a one-node SLURM with
accounting (scripts/cluster/slurm.sh) and runs them, the Ray ones in .venv-ray.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest
from clusterlib import Runner, Slurm


@pytest.fixture
def slurm() -> Slurm:
    """Fails (not skips) without a cluster: these tests run only when asked for (`-m slurm`)."""
    if shutil.which("sbatch") is None:
        pytest.fail("no SLURM client tools: run `make test-cluster` (it installs and starts a one-node cluster)")
    ping = subprocess.run(["scontrol", "ping"], capture_output=True, text=True, timeout=30)
    if ping.returncode != 0 or "UP" not in ping.stdout:
        pytest.fail(f"no SLURM controller ({ping.stdout.strip()} {ping.stderr.strip()}): run `make test-cluster`")
    acct = subprocess.run(["sacct", "-n", "-X", "-S", "now-1hours"], capture_output=True, text=True, timeout=30)
    if acct.returncode != 0:
        pytest.fail(f"SLURM without job accounting (sacct: {acct.stderr.strip()}): submitit needs it")
    return Slurm()


@pytest.fixture
def runner(tmp_path: Path) -> Runner:
    return Runner(tmp_path)
