"""Stage 2, partition: Online Partition Iteration (Algorithms 2-4) on the collected dataset,
scored against the exact minimal partition or the dataset's ground-truth labels."""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from opi_runner.pipeline.cache import StageCache, stage_key
from opi_runner.pipeline.cached_classifier import CachedFitClassifier
from opi_runner.pipeline.registry import CLASSIFIERS, ClassifierFactory, exact_model_for
from opi_runner.pipeline.schema import ConfigError, RunConfig
from opi_runner.pipeline.stages.common import StageResult, config_dict, make_env, require_cached


def partition_key(cfg: RunConfig, collected_key: str) -> str:
    """Cache key of the partition stage: the classifier (only its own settings), thresholds,
    seed, device and the dataset."""
    spec = {
        "classifier": config_dict(cfg.classifier),
        "thresholds": config_dict(cfg.thresholds),
        "seed": cfg.seed,
        "device": cfg.device,
    }
    if cfg.partition_from != "opi":
        spec["partition_from"] = cfg.partition_from
    own = CLASSIFIERS[cfg.classifier.name].settings
    for name in {s.settings for s in CLASSIFIERS.values()} - {None, own}:
        spec["classifier"].pop(name, None)
    return stage_key("partition", spec, {"collect": collected_key})


def classifier_factory(
    cfg: RunConfig, env: gym.Env, cache: StageCache | None = None, dataset_key: str | None = None
) -> ClassifierFactory:
    """Fresh classifiers of the configured kind; their fits go through the cache where the kind
    allows it, ``classifier.cache_fits`` asks for it and a cache and dataset key are given."""
    spec = CLASSIFIERS[cfg.classifier.name]
    make = spec.make(cfg, env)
    if not (spec.cacheable_fits and cfg.classifier.cache_fits and cache is not None and dataset_key is not None):
        return make
    settings = {"classifier": config_dict(cfg.classifier), "device": cfg.device}
    return lambda: CachedFitClassifier(make(), cache, settings, dataset_key)


def opi_config(cfg: RunConfig):
    """``thresholds``, the library's OPIConfig (its projection batch is the classifier's, by
    interpolation in conf/thresholds)."""
    return cfg.thresholds


def partition_stage(cfg: RunConfig, cache: StageCache, collected: StageResult, allowed: bool = True) -> StageResult:
    """OPI on the collected dataset; the result (with its final classifier) is ``partition.pkl``."""
    key = partition_key(cfg, collected.key)
    require_cached("partition", cache, key, allowed)

    def compute(out: Path) -> None:
        from opi_runner.diagnosis import key_diagnosis
        from opi_runner.experience import TransitionStore
        from opi_runner.opi import online_partition_iteration

        store = TransitionStore.load(collected.path / "dataset.npz")
        env = make_env(cfg.env)
        make_classifier = classifier_factory(cfg, env, cache, collected.key)
        truth = ground_truth(env, store)
        fixed = minimal_labels(cfg, env, store, truth) if cfg.partition_from == "minimal" else None
        result = online_partition_iteration(
            store,
            make_classifier,
            opi_config(cfg),
            seed=cfg.seed,
            progress=True,
            diagnose=None if truth is None else key_diagnosis(truth.blocks, truth.next_offered),
            fixed_labels=fixed,
        )
        env.close()
        with open(out / "partition.pkl", "wb") as fh:
            pickle.dump(result, fh)

    path, cached = cache.get_or_compute(key, compute)
    return StageResult(key, path, cached)


def ground_truth(env: gym.Env, store: Any, offered: bool = True):
    """The dataset's :class:`~opi_runner.envs.pucks_abstraction.DatasetTruth`, or None where
    there is none: not a pucks env, a dataset without layouts, a task not derived."""
    from opi_runner.envs.pucks_abstraction import dataset_truth, task_of

    if task_of(env) is None or store.next_layouts is None:
        return None
    return dataset_truth(env.unwrapped, store.next_layouts, store.rewards, offered=offered)


def minimal_labels(cfg: RunConfig, env: gym.Env, store: Any, truth: Any) -> np.ndarray:
    """The minimal partition's block of every transition: the env's exact model's, else the
    pucks task's (``partition_from=minimal``; preflight checked that one of them exists)."""
    from opi_runner.homomorphism import minimal_partition, store_pair_labels

    model = exact_model_for(cfg.env.id, env)
    if model is not None:
        return store_pair_labels(store, model, minimal_partition(model))
    if truth is None:
        raise ConfigError(f"partition_from=minimal: the dataset of {cfg.env.id} has no layouts to label")
    return truth.blocks


def state_keys(cfg: RunConfig, cache: StageCache, partitioned: StageResult, collected: StageResult):
    """The key of every transition's state under the partition's final classifier, at T_c
    (:func:`opi_runner.quotient.project_state_keys`): one pass of the classifier over the
    dataset, cached, so that the plan stage and every options trial of a source share it."""
    key = stage_key("state_keys", {"tc": cfg.thresholds.tc}, {"partition": partitioned.key})

    def compute(out: Path) -> None:
        from opi_runner.experience import TransitionStore
        from opi_runner.quotient import project_state_keys

        store = TransitionStore.load(collected.path / "dataset.npz")
        batch = cfg.thresholds.projection_batch_size
        keys, of_state = project_state_keys(load_partition(partitioned), store.observations, cfg.thresholds.tc, batch)
        np.savez(out / "state_keys.npz", keys=keys, of_state=of_state)

    path, _ = cache.get_or_compute(key, compute)
    with np.load(path / "state_keys.npz") as saved:
        return saved["keys"], saved["of_state"]


def load_partition(result: StageResult):
    """The stage's :class:`opi_runner.opi.OPIResult`."""
    with open(result.path / "partition.pkl", "rb") as fh:
        return pickle.load(fh)


def partition_metrics(cfg: RunConfig, collected: StageResult, result: Any, env: gym.Env) -> dict[str, float]:
    """Blocks found, and agreement with the exact minimal partition or the ground truth."""
    from opi_runner.experience import TransitionStore
    from opi_runner.homomorphism import minimal_partition, score_partition, store_pair_labels

    metrics = {
        "partition/num_blocks": float(result.num_blocks),
        "partition/num_state_blocks": float(result.num_state_blocks),
        "partition/iterations": float(len(result.trace)),
        "partition/converged": float(result.converged),
    }
    # The last classifier's fit metrics (accuracy, best step, ...): the one the partition keeps.
    last = result.trace[-1] if result.trace else {}
    for name, value in last.items():
        if name not in ("iteration", "num_blocks", "num_state_blocks") and isinstance(value, (int, float)):
            metrics[f"partition/{name}"] = float(value)
    # Seconds of the whole OPI, every iteration's fit and projection, not the last one's alone.
    metrics["partition/seconds"] = float(sum(entry.get("seconds", 0.0) for entry in result.trace))
    metrics["partition/last_iteration_seconds"] = float(last.get("seconds", 0.0))
    store = TransitionStore.load(collected.path / "dataset.npz")
    model = exact_model_for(cfg.env.id, env)
    reference = None
    truth = ground_truth(env, store, offered=False)
    if model is not None:
        exact = minimal_partition(model)
        metrics["partition/minimal_blocks"] = float(exact.num_blocks)
        metrics["partition/minimal_state_blocks"] = float(exact.num_state_blocks)
        reference = store_pair_labels(store, model, exact)
    elif truth is not None:
        metrics["partition/minimal_blocks"] = float(truth.homomorphism.num_blocks)
        metrics["partition/minimal_state_blocks"] = float(truth.homomorphism.num_classes)
        reference = truth.blocks
    if reference is not None:
        scores = score_partition(result.block_labels, reference)
        metrics["partition/ari"] = scores["ari"]
        metrics["partition/nmi"] = scores["nmi"]
        metrics["partition/purity"] = scores["purity"]
        metrics["partition/reference_blocks_visited"] = float(scores["reference_blocks"])
    # The env's action types (stack, two stacks): a reward-respecting labelling, not a minimal
    # homomorphism (the minimal stack-3 partition itself scores 0.41-0.49 on it), kept apart.
    if store.labels is not None and np.all(store.labels >= 0):
        metrics["partition/ari_action_types"] = score_partition(result.block_labels, store.labels)["ari"]
    return metrics
