"""scripts/options_diagnostics.py: the option lengths it reports, on the hand-built stacking options."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from stacking import EMPTY, FULL, GOAL, PixelOracle, stacking_quotient

import opi_runner  # noqa: F401  (registers the opi/ envs)
from opi_runner.transfer.options import OptionSet


def test_option_lengths_in_the_three_puck_task(load_script) -> None:
    options = OptionSet.from_quotient(stacking_quotient(), PixelOracle(56), tc=0.5, rng=0)
    env = gym.make("opi/PucksStack3-v0", num_cells=2, cell_size=28)
    lengths = {
        target: load_script("options_diagnostics").option_lengths(options[target], env, episodes=5, seed=0)
        for target in (EMPTY, FULL, GOAL)
    }
    np.testing.assert_array_equal(lengths[EMPTY], 0)  # its target holds at the start
    np.testing.assert_array_equal(lengths[FULL], 1)  # pick a puck
    np.testing.assert_array_equal(lengths[GOAL], 2)  # pick, then place it on a puck: a 2-stack
