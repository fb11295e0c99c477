"""`env=frozen_lake`: FrozenLake's keyword arguments are overridden as plain keys."""

from __future__ import annotations

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from opi_runner.pipeline.checks import load_config
from opi_runner.pipeline.stages.common import make_env

CONF = Path(__file__).resolve().parents[2] / "conf"


def _env(*overrides: str):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = load_config(compose(config_name="config", overrides=["env=frozen_lake", *overrides]))
    return make_env(cfg.env).unwrapped


def test_frozen_lake_map_and_slipperiness_are_plain_overrides() -> None:
    env = _env("env.kwargs.map_name=8x8", "env.kwargs.is_slippery=true")
    assert env.nrow == env.ncol == 8 and env.observation_space.n == 64
    # Slippery: a move goes where it was meant with probability 1/3, or to either side.
    assert [p for p, *_ in env.P[9][1]] == pytest.approx([1 / 3, 1 / 3, 1 / 3])
    default = _env()
    assert default.observation_space.n == 16 and [p for p, *_ in default.P[4][1]] == [1.0]
