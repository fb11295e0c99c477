"""Checks before any compute, and the warnings of runs that finish but mean little.

:func:`load_config` builds the typed config (keys and ranges, :mod:`opi_runner.pipeline.schema`);
:func:`preflight` checks what needs the world: the tracking store and the cache directory are
writable, the device exists, the envs build, the chosen stages fit together. Both raise
:class:`ConfigError` naming the key and what is allowed, before an MLflow run is opened.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import gymnasium as gym
from omegaconf import DictConfig

from opi_runner.pipeline import schema, sqlite_store
from opi_runner.pipeline.schema import ConfigError, RunConfig
from opi_runner.project import project_root

# Tracking stores MLflow opens by URI scheme ("" is a plain path: a file store).
_TRACKING_SCHEMES = ("sqlite", "file", "", "http", "https", "postgresql", "mysql", "mssql", "databricks")
_SQLITE_HEADER = b"SQLite format 3\x00"
WARNING_TAG = "opi.warning"
ERROR_TAG = "opi.error"


def load_config(cfg: DictConfig) -> RunConfig:
    """Typed config object (types were checked at composition) with every key and range checked."""
    return schema.load(cfg)


def transfer_pairs() -> list[str]:
    """The transfer pairs of ``conf/transfer`` (every option but ``none``)."""
    return sorted(p.stem for p in (project_root() / "conf" / "transfer").glob("*.yaml") if p.stem != "none")


# ----------------------------------------------------------------------------- filesystem
def _writable_dir(key: str, value: str, path: Path) -> None:
    """``path`` is, or can be made, a writable directory: probed by creating a file in its
    nearest existing ancestor (root passes ``os.access`` even where it cannot write)."""
    existing = path
    while not existing.exists() and existing.parent != existing:
        existing = existing.parent
    if not existing.is_dir():
        raise ConfigError(f"{key}={value!r}: {existing} is a file, not a directory; choose another path")
    try:
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as exc:
        raise ConfigError(
            f"{key}={value!r}: cannot write in {existing} ({exc.strerror}); choose a writable directory"
        ) from None


def _writable_store(key: str, value: str, path: Path) -> None:
    """An existing sqlite file opens for reading and writing (nothing is written) and its pages
    are sound, else its directory exists and is writable (the store is created there: a
    directory that does not exist is more likely a typo than a wish to make it)."""
    if path.is_dir():
        raise ConfigError(f"{key}={value!r}: {path} is a directory; name an sqlite file, e.g. {path}/mlflow.db")
    if not path.exists():
        if not path.parent.exists():
            _writable_dir(key, value, path.parent)  # a file on the way is the clearer error
            raise ConfigError(
                f"{key}={value!r}: the directory {path.parent} does not exist; create it (mkdir -p {path.parent}) "
                "or name a store in an existing directory"
            )
        _writable_dir(key, value, path.parent)
        return
    try:
        with open(path, "rb") as fh:
            header = fh.read(16)
        os.close(os.open(path, os.O_RDWR))
    except OSError as exc:
        raise ConfigError(
            f"{key}={value!r}: the store {path} is not writable ({exc.strerror}); use another file"
        ) from None
    if header and header != _SQLITE_HEADER:
        raise ConfigError(f"{key}={value!r}: {path} is not an sqlite database; name a new or an MLflow sqlite file")
    sqlite_store.check_pages(path, key)


def check_tracking(t: schema.TrackingConfig) -> None:
    """The tracking URI names a store MLflow can open, and a local store is writable."""
    scheme = urlparse(t.uri).scheme
    if len(scheme) == 1:  # a Windows drive letter, i.e. a path
        scheme = ""
    scheme = scheme.split("+")[0]  # postgresql+psycopg2://
    if scheme not in _TRACKING_SCHEMES:
        raise ConfigError(
            f"tracking.uri={t.uri!r}: {scheme}:// is not an MLflow tracking store; use sqlite:////ABS/PATH/mlflow.db "
            "(the default, a local file), file:///ABS/DIR, or http(s)://HOST:PORT of an MLflow server"
        )
    if scheme == "sqlite":
        if not t.uri.startswith("sqlite:///") or t.uri == "sqlite:///:memory:":
            raise ConfigError(
                f"tracking.uri={t.uri!r} is not an sqlite file; use sqlite:////ABS/PATH/mlflow.db (four slashes)"
            )
        _writable_store("tracking.uri", t.uri, Path(t.uri[len("sqlite:///") :].split("?")[0]))
    elif scheme in ("file", ""):
        _writable_dir("tracking.uri", t.uri, Path(urlparse(t.uri).path if scheme else t.uri))
    if urlparse(t.artifact_root).scheme in ("", "file"):
        _writable_dir("tracking.artifact_root", t.artifact_root, Path(urlparse(t.artifact_root).path))


def check_device(device: str) -> None:
    """``device=cuda`` needs a GPU torch can see (imports torch only then)."""
    if device != "cuda":
        return
    import torch

    if not torch.cuda.is_available():
        raise ConfigError("device=cuda, but torch sees no CUDA GPU here; use device=cpu or device=auto")


# ----------------------------------------------------------------------------- the job
def _finite_observations(space: gym.Space) -> bool:
    if isinstance(space, gym.spaces.Dict):
        return all(_finite_observations(s) for s in space.spaces.values())
    if isinstance(space, gym.spaces.Tuple):
        return all(_finite_observations(s) for s in space.spaces)
    return isinstance(space, (gym.spaces.Discrete, gym.spaces.MultiDiscrete, gym.spaces.MultiBinary))


# Spaces whose observations are numpy arrays: what the online stage keys its transitions by.
_ARRAY_SPACES = (gym.spaces.Box, gym.spaces.MultiDiscrete, gym.spaces.MultiBinary)


def preflight(cfg: RunConfig) -> list[str]:
    """Every check that needs no compute: store, cache, device, envs, and that the choices fit
    together. Returns warnings for a run that will work but mean little.

    :raises ConfigError: naming the key and what is allowed.
    """
    from opi_runner.envs.pucks_abstraction import task_of
    from opi_runner.pipeline.cache import StageCache
    from opi_runner.pipeline.registry import exact_model_for
    from opi_runner.pipeline.stages import check_cached_inputs, check_env, make_env

    if cfg.tracking.enabled:
        check_tracking(cfg.tracking)
    _writable_dir("cache_dir", cfg.cache_dir, Path(cfg.cache_dir))
    check_device(cfg.device)
    check_env(cfg.env)
    if set(cfg.stages) == {"transfer"} and cfg.transfer.method == "none":
        raise ConfigError(
            f"stages=[transfer] with transfer.method=none (transfer={cfg.transfer.name}) does nothing; pick a "
            f"transfer, e.g. env=pucks_stack2 transfer=stack2_to_stack3 (pairs: {', '.join(transfer_pairs())}), "
            "or add collect, partition, plan to stages"
        )
    if cfg.transfer.method != "none" and "transfer" in cfg.stages:
        if cfg.transfer.target_env is None:
            raise ConfigError(
                f"transfer.method={cfg.transfer.method} needs a transfer pair, but transfer={cfg.transfer.name}; "
                f"pick one, e.g. env=pucks_stack2 transfer=stack2_to_stack3 (pairs: {', '.join(transfer_pairs())})"
            )
        if cfg.transfer.source != cfg.env.name:
            raise ConfigError(
                f"transfer={cfg.transfer.name} transfers from {cfg.transfer.source}, but env={cfg.env.name}; "
                f"run it with env={cfg.transfer.source}"
            )
        check_env(cfg.transfer.target_env, key="transfer.target_env")
        if cfg.transfer.method == "share_weights" and cfg.collect.name != "dqn":
            raise ConfigError("transfer.method=share_weights starts from the source DQN's weights: use collect=dqn")
    pucks = cfg.env.id.startswith("opi/Pucks")
    if cfg.classifier.name == "drn" and not pucks:
        raise ConfigError(f"classifier=drn needs the pucks world's image observations; env={cfg.env.name} has none")
    if cfg.collect.name == "dqn" and not pucks:
        raise ConfigError(
            f"collect=dqn is the pucks world's fully convolutional DQN; env={cfg.env.name} is not a pucks env"
        )
    env = make_env(cfg.env)
    has_mask = hasattr(env.unwrapped, "successful_action_mask")
    space = env.observation_space
    # Trees and 1-NN do generalise over real-valued observations, so such a run is legitimate;
    # but without an exact model nothing scores its partition, and OPI's guarantee (Lemma 2)
    # is for finite state spaces.
    unscored_continuous = not _finite_observations(space) and exact_model_for(cfg.env.id, env) is None
    if cfg.partition_from == "minimal" and exact_model_for(cfg.env.id, env) is None and task_of(env) is None:
        raise ConfigError(
            f"partition_from=minimal fits the classifier on the minimal homomorphism, which env={cfg.env.name} "
            "lacks: it needs an exact model (blocks_world, grid_pucks, frozen_lake) or a pucks task with a "
            "derived one (pucks_stack2, pucks_stack3, pucks_two_stacks, pucks_component3, pucks_stairs3)"
        )
    env.close()
    if "online" in cfg.stages and not isinstance(space, _ARRAY_SPACES):
        raise ConfigError(
            f"stages=[online] (Figure 3's online abstraction) needs array observations (a Box, MultiDiscrete or "
            f"MultiBinary space), as env=blocks_world and env=grid_pucks have; env={cfg.env.name} has {space}"
        )
    if cfg.collect.name == "mixed" and not has_mask:
        raise ConfigError(f"collect=mixed needs an env with successful_action_mask(); env={cfg.env.name} has none")
    check_cached_inputs(cfg, StageCache(cfg.cache_dir))
    warnings = []
    if cfg.classifier.name != "drn" and unscored_continuous:
        warnings.append(
            f"env.id={cfg.env.id} has continuous observations ({space}); OPI's guarantees need a finite "
            f"observation space with classifier={cfg.classifier.name}, and the partition is not scored"
        )
    return warnings


def check_collected(cfg: RunConfig, metrics: dict[str, float]) -> None:
    """After collection: OPI's first split is by reward, so it needs a rewarded or terminating
    transition (Algorithm 2's SplitRewards).

    :raises ConfigError: saying how to collect one.
    """
    if metrics.get("collect/rewarded_transitions", 1) or metrics.get("collect/terminal_transitions", 1):
        return
    raise ConfigError(
        f"the {int(metrics.get('collect/dataset_size', 0))} collected transitions (collect={cfg.collect.name}, "
        f"collect.steps={cfg.collect.steps}, env={cfg.env.name}) have no rewarded or terminating transition, "
        "so OPI has nothing to split; collect more (collect.steps=N, or a larger scale) or with a collector "
        "that reaches the goal (collect=mixed, or collect=dqn)"
    )


def result_warnings(cfg: RunConfig, summary: dict[str, Any]) -> list[str]:
    """What makes a finished run's numbers mean little (console and the ``opi.warning`` tag)."""
    warnings = []
    if "collect/episodes" in summary and summary["collect/episodes"] == 0:
        warnings.append(
            f"no episode ended in the {int(summary.get('collect/dataset_size', 0))} collected steps "
            f"(env={cfg.env.name}, env.id={cfg.env.id}); the dataset never reaches a goal: raise collect.steps"
        )
    if summary.get("partition/converged", 1) == 0:
        cap = cfg.thresholds.max_blocks
        reason = (
            f"hit the block cap thresholds.max_blocks={cap}"
            if summary.get("partition/num_blocks", 0) >= cap
            else f"ran out of thresholds.max_iterations={cfg.thresholds.max_iterations}"
        )
        minimal = summary.get("partition/minimal_blocks")
        need = f" (the minimal partition has {int(minimal)} blocks)" if minimal else ""
        warnings.append(f"OPI did not converge: it {reason}{need}; the quotient MDP is not a homomorphic image")
    return warnings
