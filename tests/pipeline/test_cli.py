"""run.py's argument helpers (the bad-input table itself is tests/pipeline/test_bad_input.py)."""

from __future__ import annotations

from opi_runner.pipeline.cli import _job_overrides, joined_sweep_hint


def test_joined_sweep_hint_spells_out_the_grid() -> None:
    hint = joined_sweep_hint(["-m", "thresholds.ta=1,2,tc=0.5,0.9"])
    assert hint is not None and "python run.py -m thresholds.ta=1,2 thresholds.tc=0.5,0.9" in hint
    # Full key names, and the user's other arguments kept in place.
    hint = joined_sweep_hint(["env=grid_pucks", "thresholds.ta=1,2,thresholds.tc=0.5,0.9", "seed=3"])
    assert hint is not None and "python run.py -m env=grid_pucks thresholds.ta=1,2 thresholds.tc=0.5,0.9 seed=3" in hint
    assert joined_sweep_hint(["-m", "thresholds.ta=1,2", "thresholds.tc=0.5,0.9"]) is None
    assert joined_sweep_hint(["stages=[collect,partition]"]) is None


def test_a_sweep_is_checked_once_per_swept_value() -> None:
    jobs = _job_overrides(["env=grid_pucks", "thresholds.ta=0,5", "+thresholds.tc=0.1,0.2,0.3", "seed=range(2)"], True)
    first = ["env=grid_pucks", "thresholds.ta=0", "+thresholds.tc=0.1", "seed=0"]
    assert jobs[0] == first
    # Every value appears once, the other swept keys at their first value: 1 + 1 + 2 + 1 jobs.
    assert jobs[1:] == [
        ["env=grid_pucks", "thresholds.ta=5", "+thresholds.tc=0.1", "seed=0"],
        ["env=grid_pucks", "thresholds.ta=0", "+thresholds.tc=0.2", "seed=0"],
        ["env=grid_pucks", "thresholds.ta=0", "+thresholds.tc=0.3", "seed=0"],
        ["env=grid_pucks", "thresholds.ta=0", "+thresholds.tc=0.1", "seed=1"],
    ]
    assert _job_overrides(["~env.kwargs.is_slippery", "stages=[collect]"], False) == [
        ["~env.kwargs.is_slippery", "stages=[collect]"]
    ]
