"""Sweeps with the Ray launcher (`make test-cluster` runs these in .venv-ray: the `ray` extra
pins cloudpickle<3 and an older joblib, which the project's .venv must not get)."""

from __future__ import annotations

import pytest
from clusterlib import BLOCKS, by_param, children, needs_sweeper, parents, ray_processes

pytestmark = pytest.mark.ray

SWEEP_TIMEOUT = 300  # Ray's start alone takes ~20 s on 2 cores
RAY = (
    "hydra/launcher=ray",
    "++hydra.launcher.ray.init.num_cpus=2",
    "++hydra.launcher.ray.init.include_dashboard=false",
)


@pytest.fixture(autouse=True)
def _ray_installed() -> None:
    try:
        import ray  # noqa: F401
    except ImportError:
        pytest.fail("ray is not installed here: run `make test-cluster` (it builds .venv-ray with `.[ray]`)")


@pytest.mark.timeout(2 * SWEEP_TIMEOUT + 60)
def test_ray_grid_finishes_a_rerun_skips_and_ray_ends(runner) -> None:
    before = ray_processes()
    runner("-m", *BLOCKS, "seed=0,1", *RAY, timeout=SWEEP_TIMEOUT)
    runs = runner.runs()
    (parent,) = parents(runs)
    kids = by_param(runs, "seed")
    assert set(kids) == {"0", "1"} and all(k.info.status == "FINISHED" for k in kids.values())
    assert parent.info.status == "FINISHED"
    assert ray_processes() - before == set()  # the sweep's Ray cluster ended with it

    runner("-m", *BLOCKS, "seed=0,1", *RAY, timeout=SWEEP_TIMEOUT)
    ran = [k.info.run_id for k in children(runner.runs()) if "job/seconds" in k.data.metrics]
    assert sorted(ran) == sorted(k.info.run_id for k in kids.values())  # nothing ran again
    assert ray_processes() - before == set()


@pytest.mark.timeout(SWEEP_TIMEOUT + 60)
def test_ray_bad_value_fails_in_mlflow(runner) -> None:
    proc = runner("-m", *BLOCKS, "seed=0,-1", *RAY, timeout=SWEEP_TIMEOUT, check=False)
    assert proc.returncode != 0
    kids = by_param(runner.runs(), "seed")
    assert kids["0"].info.status == "FINISHED"
    needs_sweeper("a FAILED child for a job that fails before its run opens")
    assert kids["-1"].info.status == "FAILED"
    (parent,) = parents(runner.runs())
    assert parent.info.status == "FAILED"
