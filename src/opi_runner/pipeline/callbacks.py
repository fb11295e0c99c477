"""Hydra callback: one MLflow parent run per multirun, for sweepers other than ours.

The default sweeper (``hydra/sweeper=opi``, opi_runner/pipeline/sweep.py) creates and ends
the parent itself, after every grid point composed; with another sweeper (e.g. Optuna) this
callback gives the jobs a parent, and each job then skips itself if it already FINISHED.
"""

from __future__ import annotations

import atexit
import logging
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig

from opi_runner.pipeline import tracking
from opi_runner.project import project_root

log = logging.getLogger(__name__)


class MlflowSweepCallback(Callback):
    """Creates the store, the experiment and the parent run in the launching process.

    The parent's id goes into a file in the sweep directory, where every job (a local
    process, a joblib worker, a SLURM task on a shared filesystem) finds it.
    """

    def __init__(self) -> None:
        self.parent_run_id: str | None = None
        self.uri: str | None = None

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        from opi_runner.pipeline.sweep import SWEEPER_TARGET, run_name

        if not config.tracking.enabled or config.hydra.sweeper.get("_target_") == SWEEPER_TARGET:
            return
        self.uri = str(config.tracking.uri)
        experiment_id = tracking.setup_experiment(
            self.uri, str(config.tracking.artifact_root), str(config.tracking.experiment)
        )
        sweep_dir = Path(str(config.hydra.sweep.dir))
        overrides = run_name(list(config.hydra.overrides.task))
        tags = {"opi.kind": "sweep", "opi.overrides": overrides, **tracking.git_state(project_root())}
        self.parent_run_id = tracking.create_parent_run(self.uri, experiment_id, f"sweep {overrides}".strip(), tags)
        sweep_dir.mkdir(parents=True, exist_ok=True)
        (sweep_dir / tracking.PARENT_RUN_FILE).write_text(self.parent_run_id)
        # Hydra skips on_multirun_end when a job raised; end the parent at exit then.
        atexit.register(self._finish)
        log.info("MLflow parent run %s (experiment %s) at %s", self.parent_run_id, config.tracking.experiment, self.uri)

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        self._finish()

    def _finish(self) -> None:
        if self.parent_run_id and self.uri:
            status = tracking.finish_parent_run(self.uri, self.parent_run_id)
            log.info("MLflow parent run %s ended %s", self.parent_run_id, status)
            self.parent_run_id = None
