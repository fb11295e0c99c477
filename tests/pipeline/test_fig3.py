"""`make reproduce-fig3 SCALE=smoke`: the outputs have the right shape (not their values)."""

from __future__ import annotations

import csv

from opi_runner.pipeline import fig3


def test_fig3_smoke_outputs(tmp_path) -> None:
    assert fig3.main(["--scale", "smoke", "--out", str(tmp_path), "--jobs", "1"]) == 0
    spec = fig3.SCALES["smoke"]
    curve = list(csv.DictReader(open(tmp_path / "fig3.csv")))
    assert len(curve) == spec["total_steps"] // spec["bin_steps"]
    assert [int(r["step"]) for r in curve] == list(range(spec["bin_steps"], spec["total_steps"] + 1, spec["bin_steps"]))
    assert {float(r["wolfe_reward_per_step"]) for r in curve} == {fig3.WOLFE_REWARD_PER_STEP}
    blocks = list(csv.DictReader(open(tmp_path / "fig3_blocks.csv")))
    rebuilds = spec["total_steps"] // spec["rebuild_every"] - 1
    assert len(blocks) == spec["runs"] * rebuilds
    assert {(int(r["goal_position"]), int(r["goal_height"])) for r in blocks} == {
        fig3.task_of_run(i) for i in range(spec["runs"])
    }
    assert (tmp_path / "fig3.png").stat().st_size > 10_000


def test_optimal_reward_per_step_is_the_renewal_rate() -> None:
    # Goal at height 2 needs the most moves, so its optimal rate is the lowest of the tasks.
    rates = {(p, h): fig3.optimal_reward_per_step(p, h, samples=2000) for p in (0,) for h in (0, 1, 2)}
    assert rates[(0, 0)] > rates[(0, 1)] > rates[(0, 2)] > 0
    assert rates[(0, 0)] <= 100.0
