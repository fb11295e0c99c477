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
    "SOURCE_STAGES",
    "TRANSFER_READS",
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
    "stage_plan",
    "transfer_key",
    "transfer_series",
    "transfer_stage",
]


#: The source stages each transfer method reads: options the source's partition (and its plan
#: stage, whose planning reward the Table 1 report shows beside the trials), share-weights the
#: source's DQN (its collection), a baseline nothing.
TRANSFER_READS: dict[str, frozenset[str]] = {
    "options": frozenset({"collect", "partition", "plan"}),
    "share_weights": frozenset({"collect"}),
    "baseline": frozenset(),
}
SOURCE_STAGES = frozenset({"collect", "partition", "plan"})


def stage_plan(cfg: RunConfig) -> tuple[set[str], set[str]]:
    """What the job computes and what it reads: ``(run, need)``.

    ``run``: ``stages``, less the source stages that a transfer job's method does not read (a
    baseline trial with the default stages runs its transfer alone). ``need``: the source stages
    whose outputs the job reads, its listed ones and their inputs (plan reads the partition, the
    partition the dataset) and what its transfer method reads; one not in ``run`` must be cached.
    """
    run = set(cfg.stages)
    # A transfer job reads its method's source stages; any other job, what it lists.
    reads = TRANSFER_READS.get(cfg.transfer.method) if "transfer" in run else None
    if reads is not None:
        run -= SOURCE_STAGES - reads
    need = (run & SOURCE_STAGES) | (reads or set())
    if "plan" in need:
        need.add("partition")
    if "partition" in need:
        need.add("collect")
    return run, need


def check_cached_inputs(cfg: RunConfig, cache: StageCache) -> None:
    """Before any compute: a stage left out of ``stages`` whose output a selected stage needs
    must already be cached (``online`` needs none)."""
    run, need = stage_plan(cfg)
    key = collect_key(cfg)
    if "collect" in need:
        require_cached("collect", cache, key, "collect" in run)
    if "partition" in need:
        require_cached("partition", cache, partition_key(cfg, key), "partition" in run)
