"""The reports' one door to MLflow: finished runs of an experiment, as plain records; and the
first contact with a sqlite store that jobs and reports share (:func:`open_client`)."""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

_READY: set[str] = set()


def open_client(uri: str):
    """An ``MlflowClient`` for ``uri`` whose store is fully created.

    MLflow builds a sqlite store's tables on first contact from any process; two processes
    doing so at once (a job and a reader polling for its run, two jobs on a fresh store) race
    on the schema migration and one of them is left with a broken store. A lock file beside
    the database serialises that first contact; later calls in the process skip it.
    """
    import fcntl

    import mlflow

    if uri in _READY or not uri.startswith("sqlite:///"):
        return mlflow.MlflowClient(uri)
    database = Path(uri.removeprefix("sqlite:///"))
    database.parent.mkdir(parents=True, exist_ok=True)
    with open(f"{database}.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        made = mlflow.MlflowClient(uri)  # creates or migrates the tables
    _READY.add(uri)
    return made


@dataclass(frozen=True)
class Run:
    """One finished job: its flattened config (``params``), last metric values and the
    per-step history of the metrics asked for."""

    params: dict[str, str]
    metrics: dict[str, float]
    history: dict[str, list[tuple[int, float]]] = field(default_factory=dict)
    start_time: int = 0


def finished_runs(uri: str, experiment: str, history: Sequence[str] = ()) -> list[Run]:
    """Every FINISHED run of ``experiment`` (oldest first), with the histories of ``history``.

    :raises SystemExit: the experiment does not exist (nothing was run into it).
    """
    if uri.startswith("sqlite:///") and not Path(uri.removeprefix("sqlite:///")).is_file():
        raise SystemExit(f"error: no MLflow store at {uri}; run its `make reproduce-*` first")
    client = open_client(uri)
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        raise SystemExit(f"error: no MLflow experiment {experiment!r} in {uri}; run its `make reproduce-*` first")
    found = client.search_runs([exp.experiment_id], filter_string="attributes.status = 'FINISHED'", max_results=50_000)
    runs = []
    for r in sorted(found, key=lambda r: r.info.start_time):
        series = {}
        for name in history:
            if name in r.data.metrics:
                points = client.get_metric_history(r.info.run_id, name)
                series[name] = sorted((int(m.step), float(m.value)) for m in points)
        runs.append(Run(dict(r.data.params), dict(r.data.metrics), series, int(r.info.start_time)))
    return runs


def latest_per(runs: Sequence[Run], keys: Sequence[str]) -> list[Run]:
    """The latest run of each grid point, a point being the runs' values of the params ``keys``
    (in any order; the result is oldest first, as :func:`finished_runs` gives runs).

    A rerun of an unchanged config is skipped by the sweep, but one from a commit whose config
    differs is a new run of the same point (its stages often come from the stage cache): the
    report counts each point once, as its latest run."""
    latest = {tuple(r.params.get(k) for k in keys): r for r in sorted(runs, key=lambda r: r.start_time)}
    return sorted(latest.values(), key=lambda r: r.start_time)


def report_parser(doc: str | None, scales: Sequence[str] = ("smoke", "small", "paper")) -> argparse.ArgumentParser:
    """``--scale`` (the experiment is ``<report>-<scale>``), ``--out``, ``--tracking-uri``."""
    root = Path(os.environ.get("OPI_PROJECT_ROOT") or Path(__file__).resolve().parents[3])
    parser = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scale", choices=list(scales), default="small")
    parser.add_argument("--out", type=Path, default=root / "results")
    parser.add_argument("--tracking-uri", default=f"sqlite:///{root / 'mlflow.db'}")
    parser.add_argument("--experiment", default=None, help="MLflow experiment (default: <report>-<scale>)")
    return parser
