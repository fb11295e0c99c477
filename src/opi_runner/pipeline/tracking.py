"""MLflow tracking: one run per Hydra job, one parent run per multirun, FAILED/KILLED on errors.

The store is a local sqlite file (MLflow 3 refuses ``file:`` stores by default) with artifacts
in ``mlruns/`` beside it. The store and the parent run are created once, in the process
that launches the sweep, before any job starts: parallel jobs then only insert rows, which
sqlite serialises, instead of racing on the schema migration. A sqlite store is made whole
or not at all, and checked on first contact (:mod:`opi_runner.pipeline.sqlite_store`).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import signal
import subprocess
import tempfile
import time
import traceback
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from opi_runner.pipeline import sqlite_store
from opi_runner.reports import store as _store

PARENT_RUN_FILE = "mlflow_parent_run_id"
CONFIG_HASH_TAG = "opi.config_hash"
ERROR_TAG = "opi.error"
# What a job's identity leaves out: where it logs and caches (absolute paths: the same job
# moved to another cache or store is the same job) and what only changes its output.
NOT_IDENTITY = ("tracking", "cache_dir", "pictures", "resume")
_RETRIES = 8
log = logging.getLogger(__name__)


class JobTerminated(BaseException):
    """Raised in a job on SIGTERM so the run ends KILLED (BaseException: not caught as an error)."""


def _retry(fn, *args, **kwargs):
    """Call an MLflow function, retrying briefly when sqlite reports a locked database."""
    for attempt in range(_RETRIES):
        try:
            return fn(*args, **kwargs)
        except Exception as exc:  # noqa: BLE001 - MLflow wraps sqlite errors in its own types
            if "locked" not in str(exc).lower() or attempt == _RETRIES - 1:
                raise
            time.sleep(0.2 * (attempt + 1))
    raise AssertionError("unreachable")


def open_client(uri: str):
    """An ``MlflowClient`` for ``uri``; a sqlite store is first made whole and checked
    (:func:`sqlite_store.ensure`: created atomically, a half-made one rebuilt, a damaged one
    refused), then reached the way the reports reach it (:func:`reports.store.open_client`)."""
    database = sqlite_store.database_path(uri)
    if database is not None:
        sqlite_store.ensure(database)
    return _store.open_client(uri)


def artifacts_beside(uri: str) -> str:
    """Default artifact root: ``mlruns/`` in the directory of a sqlite store (so a store moved
    elsewhere takes its artifacts along); empty for a server, which decides itself."""
    if uri.startswith("sqlite:///"):
        return str(Path(uri.removeprefix("sqlite:///")).parent / "mlruns")
    if uri.startswith("file:"):
        return uri.removeprefix("file:").removeprefix("//")
    return ""


def setup_experiment(uri: str, artifact_root: str, experiment: str) -> str:
    """Point MLflow at ``uri`` and return the id of ``experiment``, creating it if needed
    (artifacts under ``artifact_root``; empty: the store's default)."""
    import mlflow

    mlflow.set_tracking_uri(uri)
    store = open_client(uri)
    found = _retry(store.get_experiment_by_name, experiment)
    if found is not None:
        return found.experiment_id
    location = None
    if artifact_root:
        Path(artifact_root).mkdir(parents=True, exist_ok=True)
        location = Path(artifact_root, experiment).resolve().as_uri()
    try:
        return _retry(store.create_experiment, experiment, artifact_location=location)
    except Exception:  # noqa: BLE001 - another process created it first
        return _retry(store.get_experiment_by_name, experiment).experiment_id


def flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}``; lists stay values (MLflow params are strings)."""
    flat: dict[str, Any] = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.update(flatten(value, f"{name}."))
        else:
            flat[name] = value
    return flat


def job_identity(resolved: Mapping[str, Any]) -> dict[str, Any]:
    """The part of a resolved job config that decides what the job computes."""
    return {k: v for k, v in resolved.items() if k not in NOT_IDENTITY}


def used_params(identity: Mapping[str, Any]) -> dict[str, Any]:
    """The flattened settings a job uses: what its run logs as params, so that MLflow's compare
    view opens on what differs (the whole composed config is the run's ``config/config.yaml``).

    The DRN's settings count only with ``classifier=drn``, the DQN's with ``collect=dqn`` or a
    transfer (its DQNs use them), ``collect.succeed_prob`` with ``collect=mixed``,
    ``transfer.*`` only when the job transfers, ``online.*`` only with the online stage; an env's
    per-scale budgets never (the one the scale picks is ``collect.steps``, ``classifier.drn.steps``).
    """
    stages = set(identity.get("stages") or ())
    transfers = "transfer" in stages and identity.get("transfer", {}).get("method", "none") != "none"
    collector = identity.get("collect", {}).get("name")
    unused = ["env.collect_steps.", "env.drn_steps."]
    if identity.get("classifier", {}).get("name") != "drn":
        unused.append("classifier.drn.")
    if collector != "dqn" and not transfers:
        unused.append("collect.dqn.")
    if collector != "mixed":
        unused.append("collect.succeed_prob")
    if not transfers:
        unused.append("transfer.")
    if "online" not in stages:
        unused.append("online.")
    return {k: v for k, v in flatten(identity).items() if not k.startswith(tuple(unused))}


def config_hash(config: Mapping[str, Any]) -> str:
    """Stable hash of a resolved config (what decides whether two jobs are the same job)."""
    blob = json.dumps(config, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


#: CPU features that change torch's kernels (and so the float rounding of a DQN's learning);
#: AVX-512 BF16 and AMX also decide whether ``collect.dqn.precision=bfloat16`` is native or emulated.
KERNEL_FLAGS = ("avx512f", "avx512_bf16", "amx_tile")
#: Environment variables that cap the instruction set of torch's CPU kernels (ATen's dispatch,
#: oneDNN's convolutions); both at AVX2, a CPU with AVX-512 computes what one without it does.
KERNEL_CAPS = ("ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA")


def cpu_tag(cpuinfo: str | None = None, environ: Mapping[str, str] | None = None) -> dict[str, str]:
    """``opi.cpu``: the CPU model, which of :data:`KERNEL_FLAGS` it has (``/proc/cpuinfo``) and
    the :data:`KERNEL_CAPS` set in the environment.

    Same config and seed give the same trial on one kind of CPU; torch takes other kernel paths
    with AVX-512 or AMX, and a DQN's learning drifts apart from the rounding on, unless the
    kernels are capped (README "Reproducibility"). The tag says which kind ran a run, and how
    ("unknown" where ``/proc/cpuinfo`` cannot be read)."""
    environ = os.environ if environ is None else environ
    caps = " ".join(f"{name}={environ[name]}" for name in KERNEL_CAPS if environ.get(name))
    suffix = f", kernels capped by {caps}" if caps else ""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            return {"opi.cpu": "unknown" + suffix}
    fields = dict((k.strip(), v.strip()) for k, _, v in (line.partition(":") for line in cpuinfo.splitlines()) if v)
    flags = set(fields.get("flags", "").split())
    have = [f for f in KERNEL_FLAGS if f in flags] or ["no " + "/".join(KERNEL_FLAGS)]
    return {"opi.cpu": f"{fields.get('model name', 'unknown')} ({', '.join(have)}){suffix}"}


def git_state(root: Path) -> dict[str, str]:
    """The commit and dirty flag of the project checkout ("unknown" outside a git repo)."""
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
        return {"git.commit": commit, "git.dirty": str(bool(dirty)).lower()}
    except (OSError, subprocess.SubprocessError):
        return {"git.commit": "unknown", "git.dirty": "unknown"}


def find_finished(uri: str, experiment_id: str, digest: str) -> str | None:
    """Id of a FINISHED run with this config hash, if any."""

    client = open_client(uri)
    runs = _retry(
        client.search_runs,
        [experiment_id],
        filter_string=f"tags.`{CONFIG_HASH_TAG}` = '{digest}' and attributes.status = 'FINISHED'",
        max_results=1,
    )
    return runs[0].info.run_id if runs else None


def finished_by_hash(uri: str, experiment_id: str) -> dict[str, Any]:
    """The latest FINISHED run of every config hash in an experiment (one query for a grid)."""

    client = open_client(uri)
    runs = _retry(
        client.search_runs,
        [experiment_id],
        filter_string="attributes.status = 'FINISHED'",
        order_by=["attributes.start_time ASC"],
        max_results=50_000,
    )
    return {r.data.tags[CONFIG_HASH_TAG]: r for r in runs if CONFIG_HASH_TAG in r.data.tags}


def children_of(uri: str, parent_run_id: str) -> list:
    """Every child run of a parent run."""

    client = open_client(uri)
    parent = _retry(client.get_run, parent_run_id)
    return _retry(
        client.search_runs,
        [parent.info.experiment_id],
        filter_string=f"tags.`mlflow.parentRunId` = '{parent_run_id}'",
        max_results=50_000,
    )


def owner_tags() -> dict[str, str]:
    """Who runs this run (``reap_stale_runs`` reads them): process, host, a first heartbeat."""
    from opi_runner.pipeline import liveness

    return {
        liveness.PID_TAG: str(os.getpid()),
        liveness.HOST_TAG: liveness.host(),
        liveness.HEARTBEAT_TAG: str(int(time.time())),
    }


@contextlib.contextmanager
def heartbeat(uri: str, run_id: str) -> Iterator[None]:
    """Refresh the run's heartbeat tag while the block runs."""

    from opi_runner.pipeline import liveness

    client = open_client(uri)
    with liveness.heartbeat(lambda: client.set_tag(run_id, liveness.HEARTBEAT_TAG, str(int(time.time())))):
        yield


def reap_stale_runs(uri: str, experiment_id: str, now: float | None = None) -> list[str]:
    """End KILLED every RUNNING run whose process is gone: a dead pid on this host, or (from
    another host, or without the tags) no heartbeat for ``liveness.STALE_SECONDS``."""

    from opi_runner.pipeline import liveness

    client = open_client(uri)
    now = time.time() if now is None else now
    running = _retry(
        client.search_runs, [experiment_id], filter_string="attributes.status = 'RUNNING'", max_results=50_000
    )
    reaped = []
    for run in running:
        tags = run.data.tags
        dead = None
        if liveness.PID_TAG in tags and liveness.HOST_TAG in tags:
            dead = liveness.owner_dead(int(tags[liveness.PID_TAG]), tags[liveness.HOST_TAG])
        if dead is None:
            last = float(tags.get(liveness.HEARTBEAT_TAG, run.info.start_time / 1000))
            dead = now - last > liveness.STALE_SECONDS
        if dead:
            _retry(client.set_tag, run.info.run_id, ERROR_TAG, "its process died without ending the run")
            _retry(client.set_terminated, run.info.run_id, "KILLED")
            reaped.append(run.info.run_id)
    if reaped:
        log.warning("marked %d stale RUNNING run(s) KILLED: %s", len(reaped), reaped)
    return reaped


def kill_running_children(uri: str, parent_run_id: str) -> list[str]:
    """End KILLED the parent's children still RUNNING (their process was just ended)."""

    client = open_client(uri)
    killed = [r.info.run_id for r in children_of(uri, parent_run_id) if r.info.status == "RUNNING"]
    for run_id in killed:
        _retry(client.set_terminated, run_id, "KILLED")
    return killed


def record_failed_run(
    uri: str,
    experiment_id: str,
    run_name: str,
    tags: Mapping[str, str],
    parent_run_id: str | None,
    error: str,
) -> str:
    """A FAILED run for a job that failed before its run opened (bad value, failed preflight):
    the error as the ``opi.error`` tag and ``error.txt``, nothing computed."""

    client = open_client(uri)
    all_tags = {**tags, ERROR_TAG: error[:5000]}
    if parent_run_id:
        all_tags["mlflow.parentRunId"] = parent_run_id
    run_id = _retry(client.create_run, experiment_id, run_name=run_name, tags=all_tags).info.run_id
    with contextlib.suppress(Exception):
        _retry(client.log_text, run_id, error + "\n", "error.txt")
    _retry(client.set_terminated, run_id, "FAILED")
    return run_id


class Tracker:
    """What the pipeline logs through; the MLflow-backed one and a no-op one share it."""

    run_id: str | None = None

    def log_params(self, params: Mapping[str, Any]) -> None: ...
    def set_tags(self, tags: Mapping[str, Any]) -> None: ...
    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None) -> None: ...
    def log_series(self, name: str, steps: Sequence[int], values: Sequence[float]) -> None: ...
    def log_artifact(self, path: Path, subdir: str | None = None) -> None: ...
    def log_text(self, text: str, name: str) -> None: ...


class MlflowTracker(Tracker):
    """Logs to the active MLflow run, batching per-step series."""

    def __init__(self, uri: str, run_id: str) -> None:

        self.client = open_client(uri)
        self.run_id = run_id

    def log_params(self, params: Mapping[str, Any]) -> None:
        from mlflow.entities import Param

        items = [Param(k[:250], str(v)[:6000]) for k, v in params.items()]
        for i in range(0, len(items), 100):
            _retry(self.client.log_batch, self.run_id, params=items[i : i + 100])

    def set_tags(self, tags: Mapping[str, Any]) -> None:
        from mlflow.entities import RunTag

        _retry(self.client.log_batch, self.run_id, tags=[RunTag(k, str(v)) for k, v in tags.items()])

    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None) -> None:
        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        items = [Metric(k, float(v), now, int(step or 0)) for k, v in metrics.items()]
        if items:
            _retry(self.client.log_batch, self.run_id, metrics=items)

    def log_series(self, name: str, steps: Sequence[int], values: Sequence[float]) -> None:
        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        items = [Metric(name, float(v), now, int(s)) for s, v in zip(steps, values)]
        for i in range(0, len(items), 1000):
            _retry(self.client.log_batch, self.run_id, metrics=items[i : i + 1000])

    def log_artifact(self, path: Path, subdir: str | None = None) -> None:
        _retry(self.client.log_artifact, self.run_id, str(path), subdir)

    def log_text(self, text: str, name: str) -> None:
        _retry(self.client.log_text, self.run_id, text, name)


class NullTracker(Tracker):
    """Tracking disabled (``tracking.enabled=false``): the pipeline runs the same, logs nothing."""


@contextlib.contextmanager
def sigterm_as_exception(
    exception: type[BaseException] = JobTerminated, before: Callable[[], None] | None = None
) -> Iterator[None]:
    """Turn SIGTERM into ``exception`` for the duration (main thread only), calling ``before``
    first (the sweep ends its jobs' processes there)."""

    def handler(signum: int, frame: Any) -> None:
        if before is not None:
            before()
        raise exception(f"signal {signum}")

    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread (some launchers): nothing to install
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextlib.contextmanager
def mlflow_job_run(
    uri: str,
    experiment_id: str,
    run_name: str,
    tags: Mapping[str, str],
    parent_run_id: str | None,
) -> Iterator[MlflowTracker]:
    """One MLflow run for one job: FINISHED on success, FAILED with the traceback as an
    artifact on an exception, KILLED on SIGINT/SIGTERM. The exception is re-raised."""

    client = open_client(uri)
    all_tags = {**tags, **owner_tags()}
    if parent_run_id:
        all_tags["mlflow.parentRunId"] = parent_run_id
    run = _retry(client.create_run, experiment_id, run_name=run_name, tags=all_tags)
    tracker = MlflowTracker(uri, run.info.run_id)
    try:
        with sigterm_as_exception(), heartbeat(uri, run.info.run_id):
            yield tracker
    except (KeyboardInterrupt, JobTerminated):
        _retry(client.set_terminated, run.info.run_id, "KILLED")
        from opi_runner.pipeline import liveness

        if not liveness.is_launcher():
            # A worker process (joblib, submitit, SLURM) would catch the exception and go on
            # to its next job: its sweep or its scheduler is ending it, so it ends now.
            logging.shutdown()
            os._exit(143)
        raise
    except BaseException:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp, "traceback.txt")
            path.write_text(traceback.format_exc())
            with contextlib.suppress(Exception):
                tracker.log_artifact(path)
        _retry(client.set_terminated, run.info.run_id, "FAILED")
        raise
    else:
        _retry(client.set_terminated, run.info.run_id, "FINISHED")


def create_parent_run(uri: str, experiment_id: str, name: str, tags: Mapping[str, str]) -> str:
    """Create the multirun's parent run (left RUNNING until the sweep ends)."""

    client = open_client(uri)
    return _retry(client.create_run, experiment_id, run_name=name, tags={**tags, **owner_tags()}).info.run_id


def finish_parent_run(uri: str, run_id: str, status: str | None = None) -> str:
    """End the parent run with ``status``; by default FAILED if any child failed or was
    killed, else FINISHED."""

    client = open_client(uri)
    if status is None:
        bad = [c for c in children_of(uri, run_id) if c.info.status in ("FAILED", "KILLED")]
        status = "FAILED" if bad else "FINISHED"
    _retry(client.set_terminated, run_id, status)
    return status


def read_parent_run_id(sweep_dir: str | os.PathLike[str]) -> str | None:
    path = Path(sweep_dir, PARENT_RUN_FILE)
    return path.read_text().strip() if path.exists() else None
