"""The configs' own resolvers (``${project_root:}`` and the rest), registered where configs resolve."""

from __future__ import annotations

from omegaconf import OmegaConf

from opi_runner.project import project_root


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
