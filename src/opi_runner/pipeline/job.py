"""One Hydra job: validate, open its MLflow run, run the selected stages, log, report."""

from __future__ import annotations

import logging
import random
import sys
import time
from typing import Any

from omegaconf import DictConfig, OmegaConf

from opi_runner.pipeline import tracking
from opi_runner.pipeline.checks import ERROR_TAG, WARNING_TAG, load_config, preflight, result_warnings
from opi_runner.pipeline.paths import project_root
from opi_runner.pipeline.schema import ConfigError, RunConfig

log = logging.getLogger("opi_runner")


def _hydra_runtime() -> dict[str, Any]:
    """Mode, output dir, sweep dir and the job's overrides (empty outside Hydra)."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    if not HydraConfig.initialized():
        return {"multirun": False, "output_dir": None, "sweep_dir": None, "overrides": [], "name": "default"}
    hc = HydraConfig.get()
    overrides = list(hc.overrides.task)
    return {
        "multirun": hc.mode == RunMode.MULTIRUN,
        "output_dir": hc.runtime.output_dir,
        "sweep_dir": hc.sweep.dir if hc.mode == RunMode.MULTIRUN else None,
        "overrides": overrides,
        "name": hc.job.override_dirname or "default",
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
        _config_error(exc, runtime["multirun"])

    seed_everything(
        run_cfg.seed, run_cfg.threads, uses_torch=run_cfg.classifier.name == "drn" or run_cfg.collect.name == "dqn"
    )
    resolved = OmegaConf.to_container(cfg, resolve=True)
    assert isinstance(resolved, dict)
    identity = {k: v for k, v in resolved.items() if k not in ("tracking", "pictures", "resume")}
    digest = tracking.config_hash(identity)

    from opi_runner.pipeline.pipeline import run_pipeline

    if not run_cfg.tracking.enabled:
        summary = run_pipeline(run_cfg, tracking.NullTracker(), runtime["output_dir"])
        for warning in warnings + result_warnings(run_cfg, summary):
            print(f"warning: {warning}", file=sys.stderr)
        return summary

    t = run_cfg.tracking
    experiment_id = tracking.setup_experiment(t.uri, t.artifact_root, t.experiment)
    if runtime["multirun"] and run_cfg.resume:
        done = tracking.find_finished(t.uri, experiment_id, digest)
        if done:
            log.info("skipping %s: an identical config already FINISHED as MLflow run %s", runtime["name"], done)
            return {}
    parent = tracking.read_parent_run_id(runtime["sweep_dir"]) if runtime["multirun"] else None
    tags = {
        tracking.CONFIG_HASH_TAG: digest,
        "opi.seed": str(run_cfg.seed),
        "opi.env": run_cfg.env.name,
        "opi.classifier": run_cfg.classifier.name,
        "opi.scale": run_cfg.scale.name,
        **tracking.git_state(project_root()),
    }
    started = time.time()
    with tracking.mlflow_job_run(t.uri, experiment_id, runtime["name"], tags, parent) as tracker:
        tracker.log_params(tracking.flatten(identity))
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
    _report(run_cfg, summary, t.uri, experiment_id, tracker.run_id)
    for warning in warnings:
        print(f"warning: {warning}", file=sys.stderr)
    return summary


def _config_error(exc: ConfigError, multirun: bool) -> None:
    """A single run exits with status 2 and one ``error:`` line; a multirun fails this job only."""
    if multirun:
        raise exc
    print(f"error: {exc}", file=sys.stderr)
    raise SystemExit(2) from None


def _report(cfg: RunConfig, summary: dict[str, float], uri: str, experiment_id: str, run_id: str | None) -> None:
    """Print the result and where to look at it."""
    lines = [f"{k:36s} {int(v) if float(v).is_integer() else round(v, 4)}" for k, v in sorted(summary.items())]
    print("\n".join(["", f"opi-runner: env={cfg.env.name} classifier={cfg.classifier.name} seed={cfg.seed}", *lines]))
    print(f"MLflow run {run_id} (experiment {experiment_id}) in {uri}")
    print(f"  look at it: make ui, then http://127.0.0.1:5000/#/experiments/{experiment_id}/runs/{run_id}")
    sys.stdout.flush()
