"""A tiny MLflow store with known runs, for the reports' tests (no job runs)."""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Mapping, Sequence
from functools import cache
from pathlib import Path


@cache
def _empty_store() -> Path:
    """An empty, migrated sqlite store, made once per test process (migrating takes seconds)."""
    import mlflow

    path = Path(tempfile.mkdtemp(prefix="fake-mlflow-")) / "empty.db"
    mlflow.MlflowClient(f"sqlite:///{path}").search_experiments()
    return path


def make_store(tmp: Path, experiment: str, runs: Sequence[Mapping]) -> str:
    """Create ``experiment`` in a fresh sqlite store under ``tmp`` and log ``runs`` into it.

    Each run: ``params`` (dict), ``metrics`` (dict), optional ``history`` ({name: [(step, value)]}),
    ``tags`` (dict), ``status`` (default FINISHED), ``start_time`` (ms; default 1000 + its index) and ``end_time``
    (ms; default now). Returns the
    tracking uri.
    """
    import mlflow
    from mlflow.entities import Metric, Param, RunTag

    shutil.copy(_empty_store(), tmp / "fake-mlflow.db")
    uri = f"sqlite:///{tmp / 'fake-mlflow.db'}"
    client = mlflow.MlflowClient(uri)
    exp = client.create_experiment(experiment, artifact_location=(tmp / "fake-mlruns").as_uri())
    for i, spec in enumerate(runs):
        run_id = client.create_run(exp, start_time=spec.get("start_time", 1000 + i)).info.run_id
        metrics = [Metric(k, float(v), 0, 0) for k, v in spec.get("metrics", {}).items()]
        for name, points in spec.get("history", {}).items():
            metrics += [Metric(name, float(v), 0, int(s)) for s, v in points]
        params = [Param(k, str(v)) for k, v in spec.get("params", {}).items()]
        tags = [RunTag(k, str(v)) for k, v in spec.get("tags", {}).items()]
        client.log_batch(run_id, metrics=metrics, params=params, tags=tags)
        client.set_terminated(run_id, spec.get("status", "FINISHED"), end_time=spec.get("end_time"))
    return uri
