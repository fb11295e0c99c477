"""What the scheduler tests share: the pipeline tests' runner, MLflow run lookups, SLURM's records."""

from __future__ import annotations

import importlib.util
import re
import subprocess
import time
import uuid
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
BLOCKS = ("scale=smoke", "pictures=false")

# The pipeline tests' runner (run.py in a subprocess, store and cache under tmp): one copy of it.
_spec = importlib.util.spec_from_file_location("_pipeline_conftest", ROOT / "tests" / "pipeline" / "conftest.py")
assert _spec is not None and _spec.loader is not None
_pipeline_conftest = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_pipeline_conftest)
Runner = _pipeline_conftest.Runner


def children(runs):
    return [r for r in runs if "mlflow.parentRunId" in r.data.tags]


def parents(runs):
    return [r for r in runs if r.data.tags.get("opi.kind") == "sweep"]


def by_param(runs, key: str) -> dict[str, object]:
    """Child runs keyed by one swept value: the run's param, else (a job that failed before its run
    opened logs none) the ``key=value`` or ``leaf=value`` in its run name."""
    in_name = re.compile(rf"(?:^|[ ,])(?:{re.escape(key)}|{re.escape(key.rsplit('.', 1)[-1])})=([^ ,]+)")
    found = {}
    for run in children(runs):
        value = run.data.params.get(key)
        if value is None:
            match = in_name.search(run.info.run_name or "")
            value = match.group(1) if match else None
        if value is not None:
            found[value] = run
    return found


def needs_sweeper(what: str) -> None:
    """xfail the rest of a test while the sweeper that works in the launching process (issue 10
    items 2 and 6: bad values and finished jobs dealt with before submission) is not on this branch."""
    if importlib.util.find_spec("hydra_plugins.opi_runner_sweeper") is None:
        pytest.xfail(f"{what} needs hydra_plugins.opi_runner_sweeper (the sweeps work), not merged here yet")


class Slurm:
    """The launcher overrides of one test (a job name of its own) and what SLURM recorded for them."""

    def __init__(self) -> None:
        self.name = f"opi-test-{uuid.uuid4().hex[:8]}"
        self.overrides = (
            "hydra/launcher=slurm",
            "hydra.launcher.partition=debug",
            "hydra.launcher.mem_gb=1",
            "hydra.launcher.timeout_min=10",
            f"hydra.launcher.name={self.name}",
        )

    def jobs(self) -> dict[str, str]:
        """Job (array task) id -> state, from accounting: every job ever submitted under this test's name."""
        out = subprocess.run(
            ["sacct", "-X", "-n", "-P", "-o", "JobID,State", f"--name={self.name}", "-S", "now-1days"],
            capture_output=True,
            text=True,
            check=True,
            timeout=30,
        ).stdout
        return dict(line.split("|", 1) for line in out.splitlines() if line)

    def settled(self, seconds: float = 60) -> dict[str, str]:
        """:meth:`jobs` once none is queued or running: a job's result file (what submitit waits for)
        is written before its process exits, so the sweep can return while SLURM still says RUNNING."""
        end = time.time() + seconds
        while True:
            jobs = self.jobs()
            if not self.queued() and not {"PENDING", "RUNNING", "COMPLETING"} & set(jobs.values()):
                return jobs
            if time.time() > end:
                raise AssertionError(f"SLURM jobs {jobs} still not ended after {seconds} s")
            time.sleep(1)

    def queued(self) -> list[str]:
        out = subprocess.run(
            ["squeue", "-h", "-r", f"--name={self.name}", "-o", "%i"], capture_output=True, text=True, timeout=30
        )
        return out.stdout.split()


# What a local Ray cluster runs: the GCS, the raylet, workers (`ray::...`), its monitors and dashboard.
RAY_PROCESSES = r"gcs_server|raylet|ray::|ray/_private/|ray/dashboard/|ray/autoscaler/"


def ray_processes() -> set[str]:
    """``pid command`` of every Ray process alive on this machine."""
    out = subprocess.run(["pgrep", "-a", "-f", RAY_PROCESSES], capture_output=True, text=True, timeout=30).stdout
    return set(out.splitlines())
