#!/usr/bin/env python
"""opi-runner: collect -> partition -> plan -> transfer, configured by Hydra (conf/).

source .venv/bin/activate                       # once per shell (`make install` makes .venv)
python run.py                                   # blocks world, decision tree, < 1 min
python run.py env=grid_pucks
python run.py -m thresholds.ta=0,50 thresholds.tc=0.9,0.99 env=pucks_stack2 classifier=drn
python run.py --help                            # every group and option
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent
os.environ.setdefault("OPI_PROJECT_ROOT", str(ROOT))  # inherited by launcher workers

try:
    import hydra
    from omegaconf import DictConfig

    from opi_runner.pipeline import cli  # (registers the schema and resolvers)
    from opi_runner.pipeline.job import run_job
except ModuleNotFoundError as exc:
    # A Python outside the project's environment (the system's `python`): one line saying
    # which environment to use instead of a traceback.
    def _shown(path: Path) -> str:
        relative = os.path.relpath(path)
        return str(path) if relative.startswith("..") else relative

    venv = ROOT / ".venv"
    fix = f"source {_shown(venv)}/bin/activate, or run {_shown(venv / 'bin' / 'python')} {_shown(ROOT / 'run.py')}"
    if not (venv / "bin" / "python").exists():
        where = "" if _shown(ROOT) == "." else f" in {ROOT}"
        fix = f"run `make install`{where} first (it makes .venv), then {fix}"
    sys.exit(f"error: {sys.executable} has no module {exc.name!r}; run.py needs the project's environment: {fix}")


@hydra.main(version_base="1.3", config_path="conf", config_name="config")
def main(cfg: DictConfig) -> float | None:
    summary = run_job(cfg)
    # A sweeper that optimises (e.g. Optuna) reads the return value.
    return summary.get("plan/mean_episode_reward")


if __name__ == "__main__":
    cli.check_argv(sys.argv[1:])
    main()
