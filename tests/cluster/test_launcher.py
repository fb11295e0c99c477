"""The SLURM launcher's wrapper, without a cluster (runs in `make test`)."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
from hydra.core.utils import JobReturn, JobStatus
from submitit.core.utils import UncompletedJobError

from hydra_plugins.opi_runner_slurm import _Settled


class FakeJob:
    job_id = "7_1"
    state = "CANCELLED by 0"
    paths = SimpleNamespace(stderr="/sweep/.submitit/7_1/7_1_0_log.err")

    def __init__(self, result: list | None) -> None:
        self.result = result

    def results(self) -> list:
        if self.result is None:
            raise UncompletedJobError("Job 7_1 (task: 0) has not produced any output (state: CANCELLED by 0)")
        return self.result


def test_a_job_without_a_result_comes_back_failed(caplog) -> None:
    (ret,) = _Settled(FakeJob(None), ["seed=1"]).results()
    assert ret.status == JobStatus.FAILED and ret.overrides == ["seed=1"]
    with pytest.raises(UncompletedJobError, match="CANCELLED"):
        ret.return_value  # what a sweeper reads: the job's error, raised there
    assert "SLURM job 7_1 ended without a result (state CANCELLED by 0)" in caplog.text


def test_a_job_with_a_result_is_passed_through() -> None:
    done = JobReturn(overrides=["seed=0"], status=JobStatus.COMPLETED, _return_value=1.0)
    assert _Settled(FakeJob([done]), ["seed=0"]).results() == [done]
