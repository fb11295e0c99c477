"""One Hydra job: validate, open its MLflow run, run the selected stages, log, report."""

from __future__ import annotations

import logging
import os
import random
import sys
import time
from typing import Any

from omegaconf import DictConfig, OmegaConf

from opi_runner.pipeline import sweep, tracking
from opi_runner.pipeline.cache import StageCache
from opi_runner.pipeline.checks import ERROR_TAG, WARNING_TAG, check_tracking, load_config, preflight, result_warnings
from opi_runner.pipeline.schema import ConfigError, RunConfig, load_tracking
from opi_runner.project import project_root

log = logging.getLogger("opi_runner")


def _hydra_runtime() -> dict[str, Any]:
    """Mode, output dir, sweep dir and the job's overrides (empty outside Hydra)."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    if not HydraConfig.initialized():
        return {"multirun": False, "output_dir": None, "sweep_dir": None, "overrides": [], "name": "default"}
    hc = HydraConfig.get()
    overrides = list(hc.overrides.task)
    multirun = hc.mode == RunMode.MULTIRUN
    return {
        "multirun": multirun,
        "output_dir": hc.runtime.output_dir,
        "sweep_dir": hc.sweep.dir if multirun else None,
        "overrides": overrides,
        # The sweeper names a grid point from what varies; a single run from its overrides.
        "name": (os.environ.get(sweep.RUN_NAME_ENV) if multirun else None) or sweep.run_name(overrides),
    }


def seed_everything(seed: int, threads: int, uses_torch: bool) -> None:
    """Seed Python, numpy and (when the job uses it; it is slow to import) torch."""
    import numpy as np

    random.seed(seed)
    np.random.seed(seed)
    if uses_torch or "torch" in sys.modules:
        import torch

        torch.manual_seed(seed)
        torch.set_num_threads(threads)


def run_job(cfg: DictConfig) -> dict[str, float]:
    """Entry of every Hydra job. Config errors exit with status 2 and no traceback in a single
    run; in a multirun they fail that job only (the sweep goes on)."""
    runtime = _hydra_runtime()
    try:
        run_cfg = load_config(cfg)
        warnings = preflight(run_cfg)
    except ConfigError as exc:
        if runtime["multirun"]:
            _record_failed(cfg, runtime, f"error: {exc}")
        _config_error(exc, runtime["multirun"])

    try:
        seed_everything(
            run_cfg.seed, run_cfg.threads, uses_torch=run_cfg.classifier.name == "drn" or run_cfg.collect.name == "dqn"
        )
    except Exception as exc:
        if runtime["multirun"]:
            _record_failed(cfg, runtime, f"{type(exc).__name__}: {exc}")
        raise
    identity = _identity(cfg)
    digest = tracking.config_hash(identity)

    from opi_runner.pipeline.pipeline import run_pipeline

    if not runtime["multirun"]:  # a sweep does these once, in the launching process
        log.info(
            "%s: env=%s classifier=%s seed=%s",
            _label(runtime["name"]),
            run_cfg.env.name,
            run_cfg.classifier.name,
            run_cfg.seed,
        )
        StageCache(run_cfg.cache_dir).remove_stale_temp_dirs()
    if not run_cfg.tracking.enabled:
        summary = run_pipeline(run_cfg, tracking.NullTracker(), runtime["output_dir"])
        for warning in warnings + result_warnings(run_cfg, summary):
            print(f"warning: {warning}", file=sys.stderr)
        return summary

    t = run_cfg.tracking
    experiment_id = tracking.setup_experiment(t.uri, t.artifact_root, t.experiment)
    if not runtime["multirun"]:
        tracking.reap_stale_runs(t.uri, experiment_id)
    # Our sweeper submits no finished job; another sweeper's job skips itself here.
    if runtime["multirun"] and run_cfg.resume:
        done = tracking.find_finished(t.uri, experiment_id, digest)
        if done:
            log.info("skipping %s: an identical config already FINISHED as MLflow run %s", runtime["name"], done)
            return {}
    parent = _parent_run(runtime)
    tags = {
        "opi.overrides": " ".join(o for o in runtime["overrides"] if not o.startswith(sweep.WHERE)),
        tracking.CONFIG_HASH_TAG: digest,
        "opi.seed": str(run_cfg.seed),
        "opi.env": run_cfg.env.name,
        "opi.classifier": run_cfg.classifier.name,
        "opi.scale": run_cfg.scale.name,
        **tracking.git_state(project_root()),
        **tracking.cpu_tag(),
    }
    started = time.time()
    with tracking.mlflow_job_run(t.uri, experiment_id, runtime["name"], tags, parent) as tracker:
        tracker.log_params(tracking.used_params(identity))
        tracker.log_text(OmegaConf.to_yaml(cfg, resolve=True), "config/config.yaml")
        tracker.log_text("\n".join(runtime["overrides"]) + "\n", "config/overrides.txt")
        try:
            summary = run_pipeline(run_cfg, tracker, runtime["output_dir"])
        except ConfigError as exc:  # found after compute started (e.g. a dataset OPI cannot split)
            tracker.set_tags({ERROR_TAG: str(exc)})
            _config_error(exc, runtime["multirun"])
        summary["job/seconds"] = time.time() - started
        tracker.log_metrics({"job/seconds": summary["job/seconds"]})
        warnings += result_warnings(run_cfg, summary)
        if warnings:
            tracker.set_tags({WARNING_TAG: "; ".join(warnings)})
    if runtime["multirun"]:  # the sweep ends with the table of every job's numbers
        log.info("%s", sweep.job_line(runtime["name"], "FINISHED", summary, tracker.run_id))
    else:
        _report(run_cfg, runtime["name"], summary, t.uri, experiment_id, tracker.run_id)
    for warning in warnings:
        print(f"warning: {warning}", file=sys.stderr)
    return summary


def _config_error(exc: ConfigError, multirun: bool) -> None:
    """A single run exits with status 2 and one ``error:`` line; a multirun fails this job only."""
    if multirun:
        raise exc
    print(f"error: {exc}", file=sys.stderr)
    raise SystemExit(2) from None


def _identity(cfg: DictConfig) -> dict[str, Any]:
    resolved = OmegaConf.to_container(cfg, resolve=True)
    assert isinstance(resolved, dict)
    return tracking.job_identity(resolved)


def _parent_run(runtime: dict[str, Any]) -> str | None:
    """The sweep's parent run: from our sweeper's env_set, else from the callback's file."""
    if not runtime["multirun"]:
        return None
    return os.environ.get(sweep.PARENT_RUN_ENV) or tracking.read_parent_run_id(runtime["sweep_dir"])


def _record_failed(cfg: DictConfig, runtime: dict[str, Any], error: str) -> None:
    """A job of a sweep that fails before its run opens still shows, as a FAILED child."""
    try:
        t = cfg.tracking
        if not t.enabled:
            return
        check_tracking(load_tracking(t))  # a bad store or experiment name is the error itself
        experiment_id = tracking.setup_experiment(str(t.uri), str(t.artifact_root), str(t.experiment))
        tags = {tracking.CONFIG_HASH_TAG: tracking.config_hash(_identity(cfg))}
        tracking.record_failed_run(str(t.uri), experiment_id, runtime["name"], tags, _parent_run(runtime), error)
    except Exception as exc:  # noqa: BLE001 - the job's own error is the one to report
        log.warning("could not record the failed job in MLflow: %s", exc)


def _label(name: str) -> str:
    """``job ta=0 tc=0.9`` in a sweep, ``job`` for a run without overrides."""
    return "job" if name == "default" else f"job {name}"


def _ui_hint(uri: str) -> str:
    """How to open the UI over this store."""
    from opi_runner.project import project_root

    if uri == f"sqlite:///{project_root() / 'mlflow.db'}":
        return "make ui"
    return f".venv/bin/mlflow ui --backend-store-uri {uri} --port 5000"


def _report(
    cfg: RunConfig, name: str, summary: dict[str, float], uri: str, experiment_id: str, run_id: str | None
) -> None:
    """Log the result (console and the job's run.log) and where to look at it."""
    lines = [f"{k:36s} {int(v) if float(v).is_integer() else round(v, 4)}" for k, v in sorted(summary.items())]
    head = f"opi-runner {_label(name)}: env={cfg.env.name} classifier={cfg.classifier.name} seed={cfg.seed}"
    where = [
        f"MLflow run {run_id} (experiment {experiment_id}) in {uri}",
        f"  look at it: {_ui_hint(uri)}, then {sweep.ui_link(experiment_id, str(run_id))}",
    ]
    log.info("\n".join(["", head, *lines, *where]))
    sys.stdout.flush()
