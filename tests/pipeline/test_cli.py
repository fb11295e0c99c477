"""run.py as a user meets it: bad input exits non-zero with the key named and no traceback."""

from __future__ import annotations

import pytest

from opi_runner.pipeline.cli import joined_sweep_hint


@pytest.mark.parametrize(
    ("overrides", "expected"),
    [
        (["thresholds.tc=1.5"], "thresholds.tc"),
        (["thresholds.ta=-1"], "thresholds.ta"),
        (["env.goal_height=5"], "env.goal_height"),
        (["env=gym", "env.id=Pendulum-v1", "~env.kwargs.is_slippery"], "Discrete action space"),
        (["env=gym", "env.id=NoSuchEnv-v0"], "env.id"),
        (["env=pucks_stack2", "env.kwargs.num_pucks=40"], "num_pucks"),
        (["thresholds.ta=abc"], "thresholds.ta"),
        (["env=no_such_env"], "Available options in 'env'"),
        (["thresholds.ta=0,50,tc=0.9,0.99"], "thresholds.ta=0,50 thresholds.tc=0.9,0.99"),
    ],
    ids=lambda v: v if isinstance(v, str) else " ".join(v),
)
def test_user_errors_are_clear(runner, overrides: list[str], expected: str) -> None:
    proc = runner(*overrides, timeout=120, check=False)
    output = proc.stdout + proc.stderr
    assert proc.returncode != 0
    assert expected in output, output
    assert "Traceback" not in output, output
    # Nothing was computed or logged.
    assert not (runner.tmp / "cache").exists()


def test_joined_sweep_hint_spells_out_the_grid() -> None:
    hint = joined_sweep_hint(["-m", "thresholds.ta=1,2,tc=0.5,0.9"])
    assert hint is not None and "python run.py -m thresholds.ta=1,2 thresholds.tc=0.5,0.9" in hint
    assert joined_sweep_hint(["-m", "thresholds.ta=1,2", "thresholds.tc=0.5,0.9"]) is None
    assert joined_sweep_hint(["stages=[collect,partition]"]) is None
