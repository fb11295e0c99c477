"""run.py's argument helpers (the bad-input table itself is tests/pipeline/test_bad_input.py)."""

from __future__ import annotations

from opi_runner.pipeline.cli import joined_sweep_hint


def test_joined_sweep_hint_spells_out_the_grid() -> None:
    hint = joined_sweep_hint(["-m", "thresholds.ta=1,2,tc=0.5,0.9"])
    assert hint is not None and "python run.py -m thresholds.ta=1,2 thresholds.tc=0.5,0.9" in hint
    # Full key names, and the user's other arguments kept in place.
    hint = joined_sweep_hint(["env=grid_pucks", "thresholds.ta=1,2,thresholds.tc=0.5,0.9", "seed=3"])
    assert hint is not None and "python run.py -m env=grid_pucks thresholds.ta=1,2 thresholds.tc=0.5,0.9 seed=3" in hint
    assert joined_sweep_hint(["-m", "thresholds.ta=1,2", "thresholds.tc=0.5,0.9"]) is None
    assert joined_sweep_hint(["stages=[collect,partition]"]) is None
