"""What the stages look up by name: an env's exact model and a classifier's factory.

A new env with an enumerable model registers its builder in :data:`EXACT_MODELS` (keyed by
Gymnasium id); a new classifier registers a :class:`ClassifierSpec` in :data:`CLASSIFIERS` (keyed
by its ``classifier.name``). The stages only look the names up, so neither needs a stage edit.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import gymnasium as gym

from opi_runner.pipeline.schema import ConfigError, RunConfig
from opi_runner.progress import interactive as show_progress

if TYPE_CHECKING:
    from opi_runner.classifiers.base import StateActionClassifier
    from opi_runner.envs.exact_model import ExactModel


# ----------------------------------------------------------------------------- env settings
# (Gymnasium id, kwarg) -> another way to give a setting the env refused, which its own error
# does not say (stages.common.env_error adds it to the refusal).
ENV_KWARG_HINTS: dict[tuple[str, str], str] = {
    ("FrozenLake-v1", "map_name"): "or draw the map with +env.kwargs.desc=[SFFF,FHFH,FFFH,HFFG] (S start, F frozen, "
    "H hole, G goal)",
}


# ----------------------------------------------------------------------------- exact models
# Gymnasium id -> builder of the enumerated (deterministic or stochastic) model from the unwrapped env (None:
# this configuration has none). Unlisted envs with a toy-text ``P`` table get one from it.
EXACT_MODELS: dict[str, Callable[[Any], ExactModel | None]] = {
    "opi/BlocksWorld-v0": lambda base: base.exact_model(),
    "opi/GridPucks-v0": lambda base: base.exact_model(),
}


def exact_model_for(env_id: str, env: gym.Env) -> ExactModel | None:
    """The env's exact model (what partitions and plans are scored against), or None."""
    from opi_runner.envs.exact_model import from_toy_text

    base = env.unwrapped
    if env_id in EXACT_MODELS:
        return EXACT_MODELS[env_id](base)
    if hasattr(base, "P"):
        return from_toy_text(env)  # stochastic P too (slippery FrozenLake)
    return None


# ----------------------------------------------------------------------------- classifiers
ClassifierFactory = Callable[[], "StateActionClassifier"]


@dataclass(frozen=True)
class ClassifierSpec:
    """How to build one kind of classifier.

    :ivar make: ``make(cfg, env)`` returns a zero-argument factory of fresh classifiers (OPI
        trains a new one every iteration); it raises :class:`ConfigError` for an env it cannot
        classify.
    :ivar settings: the ``classifier.<settings>`` sub-config that belongs to this kind (part of
        the partition's cache key only for this kind), or None.
    :ivar cacheable_fits: whether ``classifier.cache_fits`` applies (fits worth caching).
    """

    make: Callable[[RunConfig, gym.Env], ClassifierFactory]
    settings: str | None = None
    cacheable_fits: bool = False


def _tree(cfg: RunConfig, env: gym.Env) -> ClassifierFactory:
    from opi_runner.classifiers import DecisionTreeBlockClassifier

    n, space = int(env.action_space.n), env.observation_space
    return lambda: DecisionTreeBlockClassifier(n, observation_space=space)


def _knn(cfg: RunConfig, env: gym.Env) -> ClassifierFactory:
    from opi_runner.classifiers import NearestNeighbourBlockClassifier

    n, space = int(env.action_space.n), env.observation_space
    return lambda: NearestNeighbourBlockClassifier(n, observation_space=space)


def _drn(cfg: RunConfig, env: gym.Env) -> ClassifierFactory:
    from opi_runner.classifiers import DRNBlockClassifier

    if not isinstance(env.observation_space, gym.spaces.Dict) or "image" not in env.observation_space.spaces:
        raise ConfigError(f"classifier=drn needs an image observation (the pucks world); env={cfg.env.name} has none")
    return lambda: DRNBlockClassifier(
        cfg.classifier.drn,
        predict_batch_size=cfg.classifier.projection_batch_size,
        device=cfg.device,
        verbose=show_progress(),
    )


CLASSIFIERS: dict[str, ClassifierSpec] = {
    "decision_tree": ClassifierSpec(_tree),
    "knn": ClassifierSpec(_knn),
    "drn": ClassifierSpec(_drn, settings="drn", cacheable_fits=True),
}
