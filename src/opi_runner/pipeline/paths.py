"""Where the project lives: the root holds conf/, mlflow.db, mlruns/ and the stage cache."""

from __future__ import annotations

import os
from pathlib import Path

from omegaconf import OmegaConf

ROOT_ENV = "OPI_PROJECT_ROOT"


def project_root() -> Path:
    """``$OPI_PROJECT_ROOT`` (set by run.py for its workers), else the checkout this package is in."""
    if ROOT_ENV in os.environ:
        return Path(os.environ[ROOT_ENV])
    return Path(__file__).resolve().parents[3]


def register_resolvers() -> None:
    """``${project_root:}``, ``${artifacts_beside:URI}``, ``${mod:a,b}`` and ``${floordiv:a,b}`` in
    configs; registered wherever configs are resolved (workers too)."""
    if not OmegaConf.has_resolver("project_root"):
        OmegaConf.register_new_resolver("project_root", lambda: str(project_root()))
    if not OmegaConf.has_resolver("artifacts_beside"):
        from opi_runner.pipeline.tracking import artifacts_beside

        OmegaConf.register_new_resolver("artifacts_beside", artifacts_beside)
    # Integer arithmetic for configs derived from the seed (+experiment=fig3: run i, task i mod 12).
    if not OmegaConf.has_resolver("mod"):
        OmegaConf.register_new_resolver("mod", lambda a, b: int(a) % int(b))
        OmegaConf.register_new_resolver("floordiv", lambda a, b: int(a) // int(b))
