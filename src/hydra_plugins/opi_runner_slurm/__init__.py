"""``hydra/launcher=slurm`` (conf/hydra/launcher/slurm.yaml): submitit on SLURM, waiting for every job.

hydra-submitit-launcher collects the jobs' results in order and raises at the first job that ended
without one (``scancel``, a time limit, out of memory): the launching process then quits while
later jobs still run, and the sweep's parent run ends before them. Here such a job comes back as
a FAILED job return carrying submitit's error, and the sweep waits for the others.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any
from unittest import mock

from hydra.core.utils import JobReturn, JobStatus
from hydra_plugins.hydra_submitit_launcher.submitit_launcher import SlurmLauncher as SubmititSlurmLauncher

log = logging.getLogger(__name__)


class _Settled:
    """A submitit job whose ``results()`` returns a FAILED job return instead of raising."""

    def __init__(self, job: Any, overrides: Sequence[str]) -> None:
        self.job = job
        self.overrides = list(overrides)

    def results(self) -> list[Any]:
        from submitit.core.utils import UncompletedJobError

        try:
            return self.job.results()
        except UncompletedJobError as exc:
            log.error(
                "SLURM job %s ended without a result (state %s); its log: %s",
                self.job.job_id,
                self.job.state,
                self.job.paths.stderr,
            )
            return [JobReturn(overrides=self.overrides, status=JobStatus.FAILED, _return_value=exc)]


class SlurmLauncher(SubmititSlurmLauncher):
    def launch(self, job_overrides: Sequence[Sequence[str]], initial_job_idx: int) -> Sequence[JobReturn]:
        import submitit

        submit = submitit.AutoExecutor.map_array

        def map_array(executor: Any, fn: Any, *iterables: Any) -> list[_Settled]:
            return [_Settled(job, o) for job, o in zip(submit(executor, fn, *iterables), job_overrides)]

        # The plugin builds its executor inside launch(): wrap what it gets back, for this call only.
        with mock.patch.object(submitit.AutoExecutor, "map_array", map_array):
            return super().launch(job_overrides, initial_job_idx)
