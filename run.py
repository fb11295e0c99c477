#!/usr/bin/env python
"""opi-runner: collect -> partition -> plan -> transfer, configured by Hydra (conf/).

python run.py                                   # blocks world, decision tree, < 1 min
python run.py env=grid_pucks
python run.py -m thresholds.ta=0,50 thresholds.tc=0.9,0.99 env=pucks_stack2 classifier=drn
python run.py --help                            # every group and option
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig

ROOT = Path(__file__).resolve().parent
os.environ.setdefault("OPI_PROJECT_ROOT", str(ROOT))  # inherited by launcher workers

from opi_runner.pipeline import cli  # noqa: E402  (registers the schema and resolvers)
from opi_runner.pipeline.job import run_job  # noqa: E402


@hydra.main(version_base="1.3", config_path="conf", config_name="config")
def main(cfg: DictConfig) -> float | None:
    summary = run_job(cfg)
    # A sweeper that optimises (e.g. Optuna) reads the return value.
    return summary.get("plan/mean_episode_reward")


if __name__ == "__main__":
    cli.check_argv(sys.argv[1:])
    main()
