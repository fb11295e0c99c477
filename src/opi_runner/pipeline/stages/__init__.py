"""The stages, one module each: collect -> partition -> plan -> transfer, and ``online``
(Figure 3's act-and-rebuild loop, on its own).

Each stage reads its inputs from the stage cache, writes its output into a fresh cache directory
(:class:`opi_runner.pipeline.cache.StageCache`) and returns a :class:`StageResult` with the
metrics it wants logged. Nothing here knows Hydra or MLflow; what an env or a classifier brings
(its exact model, its factory) is looked up in :mod:`opi_runner.pipeline.registry`.
"""

from __future__ import annotations

from opi_runner.pipeline.cache import StageCache
from opi_runner.pipeline.schema import RunConfig
from opi_runner.pipeline.stages.collect import collect_key, collect_series, collect_stage
from opi_runner.pipeline.stages.common import StageResult, check_env, dqn_config, make_env, require_cached
from opi_runner.pipeline.stages.online import online_key, online_series, online_stage
from opi_runner.pipeline.stages.partition import load_partition, partition_key, partition_metrics, partition_stage
from opi_runner.pipeline.stages.plan import load_quotient, plan_key, plan_stage
from opi_runner.pipeline.stages.transfer import transfer_key, transfer_series, transfer_stage

__all__ = [
    "StageResult",
    "check_cached_inputs",
    "check_env",
    "collect_key",
    "collect_series",
    "collect_stage",
    "dqn_config",
    "load_partition",
    "load_quotient",
    "make_env",
    "online_key",
    "online_series",
    "online_stage",
    "partition_key",
    "partition_metrics",
    "partition_stage",
    "plan_key",
    "plan_stage",
    "transfer_key",
    "transfer_series",
    "transfer_stage",
]


def check_cached_inputs(cfg: RunConfig, cache: StageCache) -> None:
    """Before any compute: a stage left out of ``stages`` whose output a selected stage needs
    must already be cached (``online`` needs none)."""
    stages = set(cfg.stages)
    key = collect_key(cfg)
    if stages & {"partition", "plan", "transfer"}:
        require_cached("collect", cache, key, "collect" in stages)
    key = partition_key(cfg, key)
    if stages & {"plan", "transfer"}:
        require_cached("partition", cache, key, "partition" in stages)
