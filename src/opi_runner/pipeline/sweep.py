"""A multirun as one MLflow parent run: every grid point checked, named and listed.

``OpiSweeper`` (registered with Hydra as ``hydra/sweeper=opi``, the default in conf/config.yaml)
is Hydra's basic sweeper (same ``params``, same grid) that works in the launching process,
before any job is submitted, whatever the launcher (basic, joblib, submitit, ray):

1. composes every grid point; one that does not compose refuses the whole sweep with an
   ``error:`` line and exit status 2, before a parent run exists;
2. validates each; a bad value becomes a FAILED child run carrying its error, never submitted;
3. looks each config hash up in the store; a point that already FINISHED is not submitted and
   is listed in the parent's summary with the earlier run (a rerun of a finished grid submits
   nothing);
4. names each child from the swept values only (``ta=0 tc=0.9``, ``stack2>stack3 options s0``:
   :func:`child_names`) and hands the name and the
   parent's id to the job through ``hydra.job.env_set`` (every launcher applies it in the job);
5. on SIGTERM/SIGINT ends the jobs' processes, marks what was left RUNNING and the parent
   KILLED;
6. ends with one table, one line per grid point, on the console, in ``<sweep dir>/run.log``
   and as the parent's ``summary.csv``/``summary.md`` and description.
"""

from __future__ import annotations

import contextlib
import csv
import io
import logging
import math
import os
import re
import signal
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.plugins.sweeper import Sweeper
from omegaconf import OmegaConf, open_dict

log = logging.getLogger("opi_runner.sweep")

RUN_NAME_ENV = "OPI_RUN_NAME"
PARENT_RUN_ENV = "OPI_PARENT_RUN_ID"
SWEEPER_TARGET = "hydra_plugins.opi_runner_sweeper.OpiSweeper"
# Overrides that say where a job logs or caches, never what it is: kept out of run names.
WHERE = ("tracking.", "cache_dir", "hydra.")
# The summary's columns: (header, metric).
HEADLINE = (
    ("num_blocks", "partition/num_blocks"),
    ("ari", "partition/ari"),
    ("plan reward", "plan/mean_episode_reward"),
)


class SweepTerminated(BaseException):
    """SIGTERM in the launching process (BaseException: no job code catches it as an error)."""


def split_override(override: str) -> tuple[str, str]:
    """``+thresholds.ta=5`` -> (``thresholds.ta``, ``5``); ``~key`` -> (``key``, ``""``)."""
    key, _, value = override.partition("=")
    return key.lstrip("+~"), value


def _short_value(value: str) -> str:
    """A path-like value by its last part (names never carry absolute paths)."""
    if value.startswith("/") or "://" in value:
        return value.rstrip("/").rsplit("/", 1)[-1]
    return value


def varying_keys(grid: Sequence[Sequence[str]]) -> list[str]:
    """Keys whose value differs between grid points, in the order they first appear."""
    values: dict[str, set[str]] = {}
    for job in grid:
        for override in job:
            key, value = split_override(override)
            values.setdefault(key, set()).add(value)
    return [k for k, v in values.items() if len(v) > 1]


def run_name(overrides: Sequence[str], varying: Sequence[str] | None = None) -> str:
    """A short run name: ``ta=0 tc=0.9`` from the varying keys (by their last part where that
    is unambiguous), else from every override but where-to-log ones; ``default`` for none."""
    pairs = [split_override(o) for o in overrides]
    pairs = [(k, v) for k, v in pairs if not k.startswith(WHERE)]
    if varying:
        order = {k: i for i, k in enumerate(varying)}
        pairs = sorted(((k, v) for k, v in pairs if k in order), key=lambda kv: order[kv[0]])
    leaves = [k.rsplit(".", 1)[-1] for k, _ in pairs]
    names = [leaf if leaves.count(leaf) == 1 else k for leaf, (k, _) in zip(leaves, pairs)]
    return " ".join(f"{n}={_short_value(v)}" for n, (_, v) in zip(names, pairs)) or "default"


#: Long words of this project's keys and option values, shortened in child run names.
SHORT_WORDS = (
    ("_to_", ">"),
    ("share_weights", "share"),
    ("two_stacks", "2stacks"),
    ("component", "comp"),
    ("goal_", ""),
    ("table1_pair", "pair"),
)
#: What MLflow's runs table shows of a name before it cuts it off.
NAME_WIDTH = 24


def _is_number(value: str) -> bool:
    if value.lower() in ("true", "false", "null", "none", ""):
        return True
    try:
        float(value)
    except ValueError:
        return False
    return True


def _shared_prefix(values: set[str]) -> str:
    """The leading ``word_`` parts every value shares (``pucks_`` of ``pucks_stack2``, ``pucks_stairs3``)."""
    if len(values) < 2:
        return ""
    words = [v.split("_") for v in values]
    shared = []
    for parts in zip(*(w[:-1] for w in words)):
        if len(set(parts)) > 1:
            break
        shared.append(parts[0])
    return "".join(f"{w}_" for w in shared)


def _shorten(word: str) -> str:
    for long, short in SHORT_WORDS:
        word = word.replace(long, short)
    return word


def child_names(grid: Sequence[Sequence[str]]) -> list[str]:
    """Names of a grid's child runs: what differs between them, short enough for MLflow's runs
    table (~:data:`NAME_WIDTH` characters): ``stack2>stack3 options s0``, ``ta=10 tc=0.9``.

    A seed reads ``s0``; a number ``leaf=value``; a word (a config option, a method) stands
    alone, without the ``word_`` prefix all its values share and with :data:`SHORT_WORDS`
    (``leaf=word`` where another key takes the same word). Should two points get one name,
    the keys are spelled out in full (:func:`run_name`).
    """
    varying = varying_keys(grid)
    values: dict[str, set[str]] = {k: set() for k in varying}
    for job in grid:
        for key, value in map(split_override, job):
            if key in values:
                values[key].add(value)
    leaves = [k.rsplit(".", 1)[-1] for k in varying]
    label = {k: _shorten(leaf) if leaves.count(leaf) == 1 else k for k, leaf in zip(varying, leaves)}

    def word(key: str, value: str) -> str:
        return _shorten(_short_value(value).removeprefix(_shared_prefix(values[key])))

    # A word that two keys can take would not say which key took it: those keep their key.
    words = {k: {word(k, v) for v in vs if not _is_number(v)} for k, vs in values.items()}
    shared = {k for k in varying for other in varying if other != k and words[k] & words[other]}

    def token(key: str, value: str) -> str:
        if label[key] == "seed":
            return f"s{value}"
        if _is_number(value) or key in shared:
            return f"{label[key]}={word(key, value) if key in shared else value}"
        return word(key, value)

    names = []
    for job in grid:
        pairs = dict(map(split_override, job))
        names.append(" ".join(token(k, pairs[k]) for k in varying if k in pairs) or "default")
    if len(set(names)) < len(names):
        return [run_name(job, varying) for job in grid]
    return names


def _quote(value: str) -> str:
    """A Hydra override value quoted so spaces, commas and ``=`` stay one string."""
    return "'" + value.replace("\\", "\\\\").replace("'", "\\'") + "'"


_NOISE = ("full_key:", "object_type=", "reference_type=", "To append to your config", "Set the environment variable")


def compose_error(overrides: Sequence[str], exc: BaseException | None) -> str:
    """Hydra's composition error on one line, naming the grid point (without where-to-log
    overrides); an unknown key gets the config keys it may have meant."""
    point = " ".join(o for o in overrides if not split_override(o)[0].startswith(WHERE))
    parts: list[str] = []
    while exc is not None and len(parts) < 3:
        lines = []
        for line in str(exc).splitlines():
            line = line.strip()
            if line.startswith("Config search path"):
                break
            if line and not line.startswith(_NOISE) and "$VALUE" not in line:
                lines.append(line)
        text = " ".join(lines).replace("': ", "': ", 1)
        if text and text not in parts:
            parts.append(text)
        exc = exc.__cause__ or exc.__context__
    message = "; ".join(parts)
    unknown = re.search(r"Could not override '([^']+)'", message)
    if unknown:
        from opi_runner.pipeline.schema import unknown_key_error

        message = str(unknown_key_error(unknown[1]))
    return f"the grid point '{point}' does not compose: {message}"


@dataclass
class GridPoint:
    """One job of the grid and what became of it."""

    overrides: list[str]
    name: str
    digest: str = ""
    resume: bool = True
    cache_dir: str = ""
    uri: str | None = None  # None: tracking disabled
    artifact_root: str = ""
    experiment: str = ""
    experiment_id: str | None = None
    status: str = "PENDING"  # FINISHED, FAILED, KILLED, SKIPPED (FINISHED before)
    run_id: str | None = None
    error: str | None = None
    metrics: dict[str, float] = field(default_factory=dict)


def _fmt(value: float | None) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return str(int(value)) if float(value).is_integer() else f"{value:.4g}"


def summary_rows(points: Sequence[GridPoint]) -> list[dict[str, str]]:
    """One row per grid point: job, status, the headline metrics, run id, error."""
    rows = []
    for p in points:
        row = {"job": p.name, "status": p.status}
        row.update({head: _fmt(p.metrics.get(key)) for head, key in HEADLINE})
        row["run"] = p.run_id or "-"
        row["overrides"] = " ".join(o for o in p.overrides if not split_override(o)[0].startswith(WHERE))
        row["error"] = p.error or ""
        rows.append(row)
    return rows


def job_line(name: str, status: str, metrics: dict[str, float], run_id: str | None) -> str:
    """A job's one line in a sweep's log: ``job ta=0 tc=0.9: FINISHED num_blocks=15 ari=1 plan
    reward=99.14 (run c6678039)``; its full numbers are in the run and the summary table."""
    numbers = " ".join(f"{head}={_fmt(metrics[key])}" for head, key in HEADLINE if key in metrics)
    return f"job {name}: {status} {numbers}".rstrip() + (f" (run {run_id[:8]})" if run_id else "")


def summary_text(points: Sequence[GridPoint]) -> str:
    """The console table (run ids shortened to 8 characters)."""
    rows = summary_rows(points)
    cols = ["job", "status", *(h for h, _ in HEADLINE), "run"]
    cells = [[r[c][:8] if c == "run" else r[c] for c in cols] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(cols)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(cols, widths)).rstrip()]
    for row, r in zip(cells, rows):
        line = "  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip()
        if r["status"] == "SKIPPED":
            line += "  (FINISHED earlier)"
        if r["error"]:
            line += f"  {r['error'].splitlines()[0][:200]}"
        lines.append(line)
    return "\n".join(lines)


def summary_csv(points: Sequence[GridPoint]) -> str:
    out = io.StringIO()
    rows = summary_rows(points)
    writer = csv.DictWriter(out, fieldnames=list(rows[0]) if rows else ["job"])
    writer.writeheader()
    writer.writerows(rows)
    return out.getvalue()


def summary_markdown(points: Sequence[GridPoint], experiment_id: str | None) -> str:
    """The parent's description: the table with a link to every grid point's run."""
    cols = ["job", "status", *(h for h, _ in HEADLINE), "run"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for p, r in zip(points, summary_rows(points)):
        if p.run_id:
            exp = p.experiment_id or experiment_id
            r["run"] = f"[{p.run_id[:8]}](#/experiments/{exp}/runs/{p.run_id})"
            if p.status == "SKIPPED":
                r["run"] += " (earlier)"
        lines.append("| " + " | ".join(r[c].replace("|", "/") for c in cols) + " |")
    errors = [f"- {p.name}: {p.error}" for p in points if p.error]
    return "\n".join(lines + ([""] + errors if errors else []))


def ui_link(experiment_id: str, run_id: str) -> str:
    """The run's page in ``mlflow ui``. MLflow 3 opens on its GenAI start page otherwise."""
    return f"http://127.0.0.1:5000/#/experiments/{experiment_id}/runs/{run_id}?workflowType=machine_learning"


def _end_jobs_once() -> None:
    """The sweep's SIGTERM: end the jobs' processes, once even if signalled again."""
    from opi_runner.pipeline import liveness

    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    liveness.end_descendants()


class OpiSweeper(Sweeper):
    """Hydra's basic sweeper (its config, its grid) with the checks, skips and bookkeeping of
    this module's docstring. Not a BasicSweeper subclass: Hydra's plugin scan re-executes
    that module, which breaks ``super()`` in subclasses made before the scan."""

    def __init__(self, max_batch_size: int | None = None, params: dict[str, str] | None = None) -> None:
        self.max_batch_size = max_batch_size
        self.params = dict(params or {})
        self.hydra_context: Any = None
        self.config: Any = None
        self.launcher: Any = None
        self._experiments: dict[tuple[str, str], str] = {}

    def setup(self, *, hydra_context: Any, task_function: Any, config: Any) -> None:
        from hydra.core.plugins import Plugins

        self.hydra_context, self.config = hydra_context, config
        self.launcher = Plugins.instance().instantiate_launcher(
            hydra_context=hydra_context, task_function=task_function, config=config
        )

    def sweep(self, arguments: list[str]) -> Any:
        from opi_runner.pipeline import liveness

        assert self.config is not None and self.launcher is not None and self.hydra_context is not None
        liveness.mark_launcher()
        params = [f"{k}={v}" for k, v in self.params.items()] + list(arguments)
        try:
            parsed = OverridesParser.create(config_loader=self.hydra_context.config_loader).parse_overrides(params)
            grid = [job for batch in BasicSweeper.split_arguments(parsed, None) for job in batch]
        except Exception as exc:  # noqa: BLE001 - Hydra's parser and sweep errors
            _refuse(compose_error(params, exc))
        sweep_dir = Path(str(self.config.hydra.sweep.dir))
        varying = varying_keys(grid)
        points = [self._check(job, name) for job, name in zip(grid, child_names(grid))]
        from hydra.core.hydra_config import HydraConfig

        HydraConfig.instance().set_config(self.config)  # _check set each point's in turn

        sweep_dir.mkdir(parents=True, exist_ok=True)
        OmegaConf.save(self.config, sweep_dir / "multirun.yaml")
        handler = logging.FileHandler(sweep_dir / "run.log")
        handler.setFormatter(logging.Formatter("[%(asctime)s][%(name)s][%(levelname)s] - %(message)s"))
        log.addHandler(handler)
        try:
            return self._run(points, varying, sweep_dir)
        finally:
            log.removeHandler(handler)
            handler.close()

    def _experiment(self, uri: str, artifact_root: str, name: str) -> str:
        """The experiment's id, set up once per sweep and store."""
        from opi_runner.pipeline import tracking

        if (uri, name) not in self._experiments:
            self._experiments[(uri, name)] = tracking.setup_experiment(uri, artifact_root, name)
        return self._experiments[(uri, name)]

    def _check(self, overrides: list[str], name: str) -> GridPoint:
        """Compose and validate one grid point (no compute); refuse the sweep if it cannot compose."""
        from hydra.core.hydra_config import HydraConfig

        from opi_runner.pipeline import tracking
        from opi_runner.pipeline.checks import check_tracking
        from opi_runner.pipeline.job import load_config
        from opi_runner.pipeline.schema import ConfigError, load_tracking

        assert self.hydra_context is not None and self.config is not None
        point = GridPoint(list(overrides), name)
        try:
            cfg = self.hydra_context.config_loader.load_sweep_config(self.config, list(overrides))
            HydraConfig.instance().set_config(cfg)
            with open_dict(cfg):
                del cfg["hydra"]
            resolved = OmegaConf.to_container(cfg, resolve=True)
        except Exception as exc:  # noqa: BLE001 - composition errors of every kind
            _refuse(compose_error(overrides, exc))
        point.digest = tracking.config_hash(tracking.job_identity(resolved))
        t = cfg.tracking
        if t.enabled:
            point.uri, point.artifact_root, point.experiment = str(t.uri), str(t.artifact_root), str(t.experiment)
            # Where the point logs must hold before anything is logged there (its FAILED run too).
            try:
                check_tracking(load_tracking(t))
            except ConfigError as exc:
                _refuse(str(exc))
        point.resume, point.cache_dir = bool(cfg.resume), str(cfg.cache_dir)
        try:
            load_config(cfg)
        except ConfigError as exc:
            point.status, point.error = "FAILED", f"error: {exc}"
        except Exception as exc:  # noqa: BLE001 - structural errors omegaconf finds late
            _refuse(compose_error(overrides, exc))
        return point

    def _run(self, points: list[GridPoint], varying: list[str], sweep_dir: Path) -> Any:
        from opi_runner.pipeline import liveness, tracking
        from opi_runner.pipeline.cache import StageCache
        from opi_runner.project import project_root

        assert self.config is not None and self.launcher is not None
        t = self.config.tracking
        uri = str(t.uri) if t.enabled else None
        parent = experiment_id = None
        for cache_dir in sorted({p.cache_dir for p in points}):
            StageCache(cache_dir).remove_stale_temp_dirs()
        if uri:
            experiment_id = self._experiment(uri, str(t.artifact_root), str(t.experiment))
            for p in points:
                if p.uri:
                    p.experiment_id = self._experiment(p.uri, p.artifact_root, p.experiment)
            for store in sorted({(p.uri, p.experiment_id) for p in points if p.uri}):
                tracking.reap_stale_runs(*store)
            done = {s: tracking.finished_by_hash(*s) for s in {(p.uri, p.experiment_id) for p in points if p.uri}}
            for p in points:
                run = done.get((p.uri, p.experiment_id), {}).get(p.digest) if p.uri else None
                if p.status == "PENDING" and p.resume and run is not None:
                    p.status, p.run_id, p.metrics = "SKIPPED", run.info.run_id, dict(run.data.metrics)
            swept = " x ".join(_shorten(run_name([f"{k}="], None).rstrip("=")) for k in varying) or "1 job"
            overrides = " ".join(o for o in self.config.hydra.overrides.task if not o.startswith(WHERE))
            tags = {"opi.kind": "sweep", "opi.overrides": overrides, **tracking.git_state(project_root())}
            parent = tracking.create_parent_run(uri, experiment_id, f"sweep {swept}", tags)
            (sweep_dir / tracking.PARENT_RUN_FILE).write_text(parent)
            log.info("MLflow parent run %s (experiment %s), %d jobs", parent, t.experiment, len(points))
            for p in points:
                if p.status == "FAILED" and p.uri:
                    tags = {tracking.CONFIG_HASH_TAG: p.digest, "opi.overrides": " ".join(p.overrides)}
                    p.run_id = tracking.record_failed_run(p.uri, p.experiment_id, p.name, tags, parent, p.error or "")
        for p in points:
            if p.status == "SKIPPED":
                log.info("skipping %s: an identical config already FINISHED as MLflow run %s", p.name, p.run_id)
            elif p.status == "FAILED":
                log.info("not submitting %s: %s", p.name, p.error)
        pending = [p for p in points if p.status == "PENDING"]
        interrupted: str | None = None
        returns = []
        beat = tracking.heartbeat(uri, parent) if parent else contextlib.nullcontext()
        try:
            with tracking.sigterm_as_exception(SweepTerminated, before=_end_jobs_once), beat:
                returns = self._launch(pending, parent)
        except (SweepTerminated, KeyboardInterrupt, tracking.JobTerminated) as exc:
            interrupted = "SIGINT" if isinstance(exc, KeyboardInterrupt) else "SIGTERM"
            liveness.end_descendants()
        self._collect(points, pending, returns, parent, interrupted)
        self._finish(points, parent, experiment_id, interrupted)
        if interrupted:
            print(f"error: the sweep was interrupted ({interrupted}); its parent run ended KILLED", file=sys.stderr)
            # Told to stop: no exit handlers (the launcher's pools would wait on their dead
            # workers for seconds); the resource trackers clean up once we are gone.
            logging.shutdown()
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(130 if interrupted == "SIGINT" else 143)
        failed = [p for p in points if p.status in ("FAILED", "KILLED")]
        if failed:
            print(f"error: {len(failed)} of {len(points)} jobs failed:", file=sys.stderr)
            for p in failed:
                print(f"  {p.name}: {(p.error or p.status).splitlines()[0].removeprefix('error: ')}", file=sys.stderr)
            raise SystemExit(1)
        return returns

    def _launch(self, pending: list[GridPoint], parent: str | None) -> list:
        """Submit the pending points, ``max_batch_size`` at a time, naming each run."""
        assert self.launcher is not None
        size = self.max_batch_size if self.max_batch_size and self.max_batch_size > 0 else max(len(pending), 1)
        returns: list = []
        for start in range(0, len(pending), size):
            chunk = pending[start : start + size]
            batch = []
            for p in chunk:
                # `hydra.` first: launchers leave such overrides out of what they print.
                extra = [f"hydra.job.env_set.{RUN_NAME_ENV}={_quote(p.name)}"]
                if parent:
                    extra.append(f"hydra.job.env_set.{PARENT_RUN_ENV}={parent}")
                batch.append([*p.overrides, *extra])
            returns.extend(self.launcher.launch(batch, initial_job_idx=start))
        return returns

    def _collect(
        self,
        points: list[GridPoint],
        pending: list[GridPoint],
        returns: list,
        parent: str | None,
        interrupted: str | None,
    ) -> None:
        """Each launched point's status, run and metrics: from its run under the parent, else
        from what the launcher returned."""
        from hydra.core.utils import JobStatus

        from opi_runner.pipeline import tracking

        if parent:
            assert self.config is not None
            uri = str(self.config.tracking.uri)
            if interrupted:
                tracking.kill_running_children(uri, parent)
            kids = {r.data.tags.get(tracking.CONFIG_HASH_TAG): r for r in tracking.children_of(uri, parent)}
        else:
            kids = {}
        for i, p in enumerate(pending):
            ret = returns[i] if i < len(returns) else None
            run = kids.get(p.digest)
            if run is not None:
                p.status, p.run_id, p.metrics = run.info.status, run.info.run_id, dict(run.data.metrics)
                p.error = run.data.tags.get(tracking.ERROR_TAG)
            elif ret is None:
                p.status = "KILLED" if interrupted else "FAILED"
            elif ret.status == JobStatus.COMPLETED:
                p.status = "FINISHED"
                if isinstance(ret.return_value, float | int):
                    p.metrics = {"plan/mean_episode_reward": float(ret.return_value)}
            else:
                p.status = "FAILED"
            if ret is not None and ret.status == JobStatus.FAILED and not p.error:
                p.error = f"{type(ret._return_value).__name__}: {ret._return_value}"

    def _finish(
        self, points: list[GridPoint], parent: str | None, experiment_id: str | None, interrupted: str | None
    ) -> str:
        """Print the table, log it on the parent, end the parent."""

        from opi_runner.pipeline import tracking

        counts = {s: sum(p.status == s for p in points) for s in ("FINISHED", "SKIPPED", "FAILED", "KILLED")}
        head = f"sweep of {len(points)} jobs: " + ", ".join(f"{n} {s.lower()}" for s, n in counts.items() if n)
        log.info("%s\n%s", head, summary_text(points))
        if parent is None:
            return "FINISHED" if not counts["FAILED"] + counts["KILLED"] else "FAILED"
        assert self.config is not None
        uri = str(self.config.tracking.uri)
        client = tracking.open_client(uri)
        tracking._retry(client.log_text, parent, summary_csv(points), "summary.csv")
        tracking._retry(client.log_text, parent, summary_markdown(points, experiment_id) + "\n", "summary.md")
        tracking._retry(client.set_tag, parent, "mlflow.note.content", summary_markdown(points, experiment_id))
        tracker = tracking.MlflowTracker(uri, parent)
        tracker.log_metrics({f"sweep/{s.lower()}": n for s, n in counts.items()} | {"sweep/jobs": len(points)})
        status = "KILLED" if interrupted else ("FAILED" if counts["FAILED"] + counts["KILLED"] else "FINISHED")
        tracking.finish_parent_run(uri, parent, status)
        log.info("MLflow parent run %s ended %s; look at it: %s", parent, status, ui_link(str(experiment_id), parent))
        return status


def _refuse(message: str) -> None:
    """A sweep that cannot start: the message, exit status 2, nothing in the store."""
    print(f"error: {message}", file=sys.stderr)
    raise SystemExit(2)
