"""The checkout a job or a report works in: it holds conf/, mlflow.db, results/ and the stage cache.

Its own module, free of Hydra and MLflow, so that the pipeline and the reports (which may not
import the pipeline) share one answer."""

from __future__ import annotations

import os
from pathlib import Path

ROOT_ENV = "OPI_PROJECT_ROOT"


def project_root() -> Path:
    """``$OPI_PROJECT_ROOT`` (run.py sets it for its launcher's workers), else the checkout this
    package is in."""
    return Path(os.environ.get(ROOT_ENV) or Path(__file__).resolve().parents[2])


def stage_cache(root: Path) -> Path:
    """The stage cache of checkout ``root`` (``cache_dir`` in conf/config.yaml)."""
    return root / ".cache" / "stages"


def snapshot_dir(root: Path, commit: str) -> Path:
    """The frozen snapshot of ``commit`` that scripts/frozen.sh makes in checkout ``root``: a
    worktree named by the commit's first 12 hex digits, with a stage cache of its own."""
    return root / ".cache" / "snapshots" / commit[:12]
