"""The stages collect -> partition -> plan -> transfer, composed from the library.

Each stage reads its inputs from the stage cache, writes its output into a fresh cache
directory and returns the metrics it wants logged. Nothing here knows Hydra; MLflow is reached
only through :class:`opi_runner.pipeline.tracking.Tracker`.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import pickle
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from opi_runner.pipeline.cache import CachedFitClassifier, StageCache, stage_key
from opi_runner.pipeline.schema import ConfigError, EnvConfig, RunConfig
from opi_runner.progress import interactive as show_progress
from opi_runner.spaces_util import obs_stack

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- environments
def make_env(env_cfg: EnvConfig, **extra: Any):
    """``gymnasium.make`` of the configured env (the opi/ ids are registered on import)."""
    import opi_runner  # noqa: F401  (registers opi/ ids)

    return gym.make(env_cfg.id, **{**dict(env_cfg.kwargs), **extra})


def _key_for_env_error(env_cfg: EnvConfig, message: str) -> str:
    """The config key an env's ValueError is about (the env names the parameter)."""
    for name in ("goal_position", "goal_height"):
        if getattr(env_cfg, name) is not None and re.search(rf"\b{name}\b", message):
            return f"env.{name}"
    for name in env_cfg.kwargs:
        if re.search(rf"\b{re.escape(str(name))}\b", message):
            return f"env.kwargs.{name}"
    return "env"


def check_env(env_cfg: EnvConfig, key: str = "env") -> None:
    """Build the env once before any compute: unknown ids, bad kwargs and non-Discrete action
    spaces become :class:`ConfigError` naming the key."""

    import opi_runner  # noqa: F401

    if env_cfg.id not in gym.registry:
        ours = ", ".join(sorted(i for i in gym.registry if i.startswith("opi/")))
        raise ConfigError(
            f"{key}.id={env_cfg.id!r} is not a registered Gymnasium id; use one of {ours}, "
            "or any registered id with a Discrete action space (e.g. FrozenLake-v1)"
        )
    try:
        env = make_env(env_cfg)
    except ValueError as exc:
        raise ConfigError(f"{_key_for_env_error(env_cfg, str(exc)).replace('env', key, 1)}: {exc}") from None
    except TypeError as exc:
        raise ConfigError(f"{key}.kwargs: {exc}") from None
    try:
        if not isinstance(env.action_space, gym.spaces.Discrete):
            raise ConfigError(
                f"{key}.id={env_cfg.id!r} has action space {env.action_space}; OPI needs a Discrete action space"
            )
    finally:
        env.close()


def exact_model_for(env_cfg: EnvConfig, env: Any):
    """The env's enumerated (deterministic or stochastic) model, or None where there is none."""
    from opi_runner.envs.exact_model import from_toy_text

    base = env.unwrapped
    kwargs = dict(env_cfg.kwargs)
    if env_cfg.id == "opi/BlocksWorld-v0":
        from opi_runner.envs.blocks_world import blocks_world_exact_model

        return blocks_world_exact_model(
            base.goal_position,
            base.goal_height,
            base.num_blocks,
            base.num_positions,
            num_distractor_colors=int(kwargs.get("num_distractor_colors", 0)),
            failure_probability=base.failure_probability,
        )
    if env_cfg.id == "opi/GridPucks-v0":
        from opi_runner.envs.grid_pucks import grid_pucks_exact_model

        return grid_pucks_exact_model(base.num_cells, base.num_pucks, base.failure_probability)
    if hasattr(base, "P"):
        return from_toy_text(env)
    return None


# ----------------------------------------------------------------------------- stage outputs
@dataclass
class StageResult:
    """What a stage hands on: its cache key and directory, and its metrics and series."""

    key: str
    path: Path
    cached: bool
    metrics: dict[str, float] = field(default_factory=dict)


def require_cached(stage: str, cache: StageCache, key: str, allowed: bool) -> None:
    """A stage left out of ``stages`` may only be read from the cache."""
    if not allowed and not cache.has(key):
        raise ConfigError(
            f"stages skips {stage}, but its output for this config is not cached ({key}); add {stage} to stages"
        )


def _config_dict(obj: Any) -> dict[str, Any]:
    return dataclasses.asdict(obj)


def episode_series(rewards: np.ndarray, done: np.ndarray) -> dict[str, list[float]]:
    """Per-episode return and length, keyed by the environment step at which each ended."""
    ends = np.flatnonzero(done)
    returns = np.add.reduceat(rewards, np.r_[0, ends[:-1] + 1]) if len(ends) else np.array([])
    lengths = np.diff(np.r_[-1, ends])
    return {"step": (ends + 1).tolist(), "episode_reward": returns.tolist(), "episode_length": lengths.tolist()}


# ----------------------------------------------------------------------------- collect
def _mixed_policy(env: Any, succeed_prob: float):
    """Uniform random, but with probability ``succeed_prob`` a random state-changing action."""
    base = env.unwrapped
    if not hasattr(base, "successful_action_mask"):
        raise ConfigError(f"collect=mixed needs an env with successful_action_mask(); {env.spec.id} has none")

    def policy(obs: Any, rng: np.random.Generator) -> int:
        if rng.random() < succeed_prob:
            candidates = np.flatnonzero(base.successful_action_mask())
            if len(candidates):
                return int(rng.choice(candidates))
        return int(rng.integers(env.action_space.n))

    return policy


def dqn_config(cfg: RunConfig, total_steps: int):
    """The library's DQNConfig from ``collect.dqn`` (collection and transfer share it)."""
    from opi_runner.dqn import DQNConfig

    d = cfg.collect.dqn
    return DQNConfig(
        total_steps=total_steps,
        optimizer=d.optimizer,
        learning_rate=d.learning_rate,
        momentum=d.momentum,
        buffer_size=d.buffer_size,
        batch_size=d.batch_size,
        gamma=d.gamma,
        learning_starts=d.learning_starts,
        target_update_interval=d.target_update_interval,
        train_freq=d.train_freq,
        gradient_steps=d.gradient_steps,
        exploration_initial_eps=d.exploration_initial_eps,
        exploration_final_eps=d.exploration_final_eps,
        exploration_steps=d.exploration_steps,
        n_envs=d.n_envs,
        second_stride=d.second_stride,
        conv_layers=None if d.conv_layers is None else tuple(tuple(layer) for layer in d.conv_layers),
        explore_succeed_prob=d.explore_succeed_prob,
    )


def collect_key(cfg: RunConfig) -> str:
    """Cache key of the collect stage: the env, the collector (only its own settings) and the seed."""
    spec = {"env": _config_dict(cfg.env), "collect": _config_dict(cfg.collect), "seed": cfg.seed}
    if cfg.collect.name != "dqn":
        spec["collect"].pop("dqn")
    if cfg.collect.name != "mixed":
        spec["collect"].pop("succeed_prob")
    return stage_key("collect", spec)


def partition_key(cfg: RunConfig, collected_key: str) -> str:
    """Cache key of the partition stage: classifier, thresholds, seed, device and the dataset."""
    spec = {
        "classifier": _config_dict(cfg.classifier),
        "thresholds": _config_dict(cfg.thresholds),
        "seed": cfg.seed,
        "device": cfg.device,
    }
    if cfg.classifier.name != "drn":
        spec["classifier"].pop("drn")
    return stage_key("partition", spec, {"collect": collected_key})


def plan_key(cfg: RunConfig, partitioned_key: str) -> str:
    """Cache key of the plan stage: planning settings, T_c (acting), seed and the partition."""
    spec = {"plan": _config_dict(cfg.plan), "tc": cfg.thresholds.tc, "seed": cfg.seed}
    return stage_key("plan", spec, {"partition": partitioned_key})


def transfer_key(cfg: RunConfig, collected_key: str, partitioned_key: str) -> str:
    """Cache key of the transfer stage: the pair, the method, the DQN, the seed and the source."""
    spec = {
        "transfer": _config_dict(cfg.transfer),
        "dqn": _config_dict(cfg.collect.dqn),
        "tc": cfg.thresholds.tc,
        "seed": cfg.seed,
        "device": cfg.device,
    }
    return stage_key("transfer", spec, {"collect": collected_key, "partition": partitioned_key})


def check_cached_inputs(cfg: RunConfig, cache: StageCache) -> None:
    """Before any compute: a stage left out of ``stages`` whose output a selected stage needs
    must already be cached."""
    stages = set(cfg.stages)
    key = collect_key(cfg)
    if stages - {"collect"}:
        require_cached("collect", cache, key, "collect" in stages)
    key = partition_key(cfg, key)
    if stages & {"plan", "transfer"}:
        require_cached("partition", cache, key, "partition" in stages)


def collect_stage(cfg: RunConfig, cache: StageCache, allowed: bool = True) -> StageResult:
    """Collect experience (random, mixed or DQN) and keep the last ``collect.last_n`` transitions."""
    key = collect_key(cfg)
    require_cached("collect", cache, key, allowed)

    def compute(out: Path) -> None:
        from opi_runner.experience import collect_random

        series: dict[str, list[float]] = {}
        if cfg.collect.name == "dqn":
            from opi_runner.dqn import collect_with_dqn

            dqn_cfg = dqn_config(cfg, cfg.collect.steps)
            store, model, info = collect_with_dqn(
                cfg.env.id,
                dict(cfg.env.kwargs),
                dqn_cfg,
                seed=cfg.seed,
                last_n=cfg.collect.last_n,
                device=cfg.device,
                progress=show_progress(),
            )
            model.save(out / "dqn.zip")
            series = {k: list(map(float, v)) for k, v in info.items() if isinstance(v, (list, tuple, np.ndarray))}
        else:
            env = make_env(cfg.env)
            policy = _mixed_policy(env, cfg.collect.succeed_prob) if cfg.collect.name == "mixed" else None
            full = collect_random(env, cfg.collect.steps, seed=cfg.seed, progress=show_progress(), policy=policy)
            env.close()
            series = episode_series(full.rewards, full.terminated | full.truncated)
            store = full.last(cfg.collect.last_n)
        store.save(out / "dataset.npz")
        (out / "series.json").write_text(json.dumps(series))

    path, cached = cache.get_or_compute(key, compute)
    from opi_runner.experience import TransitionStore

    store = TransitionStore.load(path / "dataset.npz", expect_env_id=cfg.env.id)
    metrics = {
        "collect/dataset_size": float(len(store)),
        "collect/rewarded_transitions": float(np.sum(store.rewards != np.median(store.rewards))),
        "collect/goal_transitions": float(np.sum(store.terminated)),
        "collect/episodes": float(len(json.loads((path / "series.json").read_text()).get("step", []))),
    }
    return StageResult(key, path, cached, metrics)


def collect_series(result: StageResult) -> dict[str, list[float]]:
    path = result.path / "series.json"
    return json.loads(path.read_text()) if path.exists() else {}


# ----------------------------------------------------------------------------- partition
def make_classifier_factory(cfg: RunConfig, env: Any):
    """A zero-argument factory of fresh classifiers (OPI trains a new one every iteration)."""

    from opi_runner import classifiers

    num_actions = int(env.action_space.n)
    if cfg.classifier.name == "decision_tree":
        return lambda: classifiers.DecisionTreeBlockClassifier(num_actions, observation_space=env.observation_space)
    if cfg.classifier.name == "knn":
        return lambda: classifiers.NearestNeighbourBlockClassifier(num_actions, observation_space=env.observation_space)
    if not isinstance(env.observation_space, gym.spaces.Dict) or "image" not in env.observation_space.spaces:
        raise ConfigError(f"classifier=drn needs an image observation (the pucks world); env={cfg.env.name} has none")
    d = cfg.classifier.drn
    return lambda: classifiers.DRNBlockClassifier(
        filters=d.width,
        steps=d.steps,
        batch_size=d.batch_size,
        learning_rate=d.learning_rate,
        weight_decay=d.weight_decay,
        eval_every=d.eval_every,
        predict_batch_size=cfg.classifier.projection_batch_size,
        device=cfg.device,
        verbose=show_progress(),
    )


def partition_stage(cfg: RunConfig, cache: StageCache, collected: StageResult, allowed: bool = True) -> StageResult:
    """Online Partition Iteration on the collected dataset."""
    key = partition_key(cfg, collected.key)
    require_cached("partition", cache, key, allowed)

    def compute(out: Path) -> None:
        from opi_runner.experience import TransitionStore
        from opi_runner.opi import OPIConfig, online_partition_iteration

        store = TransitionStore.load(collected.path / "dataset.npz")
        env = make_env(cfg.env)
        t = cfg.thresholds
        opi_cfg = OPIConfig(
            ta=t.ta,
            tc=t.tc,
            max_blocks=t.max_blocks,
            max_iterations=t.max_iterations,
            ta_counts=t.ta_counts,
            projection_batch_size=cfg.classifier.projection_batch_size,
            split=t.split,
            alpha=t.alpha,
        )
        make_classifier = make_classifier_factory(cfg, env)
        if cfg.classifier.name == "drn" and cfg.classifier.cache_fits:
            settings = {"classifier": _config_dict(cfg.classifier), "device": cfg.device}
            make_plain = make_classifier

            def make_classifier() -> CachedFitClassifier:
                return CachedFitClassifier(make_plain(), cache, settings, collected.key)

        result = online_partition_iteration(store, make_classifier, opi_cfg, seed=cfg.seed, progress=show_progress())
        if isinstance(result.classifier, CachedFitClassifier):
            result.classifier = result.classifier.inner
        env.close()
        with open(out / "partition.pkl", "wb") as fh:
            pickle.dump(result, fh)

    path, cached = cache.get_or_compute(key, compute)
    return StageResult(key, path, cached)


def load_partition(result: StageResult):
    with open(result.path / "partition.pkl", "rb") as fh:
        return pickle.load(fh)


def partition_metrics(cfg: RunConfig, collected: StageResult, result: Any, env: Any) -> dict[str, float]:
    """Blocks found, and agreement with the exact minimal partition or the ground truth."""
    from opi_runner.experience import TransitionStore
    from opi_runner.homomorphism import minimal_partition, score_partition, store_pair_labels

    metrics = {
        "partition/num_blocks": float(result.num_blocks),
        "partition/num_state_blocks": float(result.num_state_blocks),
        "partition/iterations": float(len(result.trace)),
        "partition/converged": float(result.converged),
    }
    last = result.trace[-1] if result.trace else {}
    for name, value in last.items():
        if name not in ("iteration", "num_blocks", "num_state_blocks") and isinstance(value, (int, float)):
            metrics[f"partition/{name}"] = float(value)
    store = TransitionStore.load(collected.path / "dataset.npz")
    model = exact_model_for(cfg.env, env)
    reference = None
    if model is not None:
        exact = minimal_partition(model)
        metrics["partition/minimal_blocks"] = float(exact.num_blocks)
        metrics["partition/minimal_state_blocks"] = float(exact.num_state_blocks)
        reference = store_pair_labels(store, model, exact)
    elif store.labels is not None and np.all(store.labels >= 0):
        reference = store.labels
    if reference is not None:
        scores = score_partition(result.block_labels, reference)
        metrics["partition/ari"] = scores["ari"]
        metrics["partition/nmi"] = scores["nmi"]
        metrics["partition/purity"] = scores["purity"]
        metrics["partition/reference_blocks_visited"] = float(scores["reference_blocks"])
    return metrics


class StartRecorder(gym.Wrapper):
    """Remembers the first observation of every episode (to score against exact optima)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.starts: list[Any] = []

    def reset(self, **kwargs: Any):
        obs, info = self.env.reset(**kwargs)
        self.starts.append(obs)
        return obs, info


def plan_stage(cfg: RunConfig, cache: StageCache, partitioned: StageResult) -> StageResult:
    """Quotient MDP, value iteration, and evaluation episodes in the real env."""
    key = plan_key(cfg, partitioned.key)

    def compute(out: Path) -> None:
        from opi_runner.quotient import QuotientMDP, QuotientPolicy, evaluate

        result = load_partition(partitioned)
        quotient = QuotientMDP.from_partition(result)
        q_values = quotient.value_iteration(gamma=cfg.plan.gamma)
        env = StartRecorder(make_env(cfg.env))
        policy = QuotientPolicy(
            quotient, result.classifier, tc=cfg.thresholds.tc, rng=np.random.default_rng(cfg.seed), q_values=q_values
        )
        evaluation = evaluate(env, policy, episodes=cfg.plan.episodes, seed=cfg.seed, progress=show_progress())
        metrics = {
            "plan/mean_episode_reward": float(evaluation.mean_reward),
            "plan/success_rate": float(evaluation.success_rate),
            "plan/mean_episode_length": float(np.mean(evaluation.episode_lengths)),
            "plan/abstract_states": float(quotient.num_states),
            "plan/abstract_actions": float(quotient.num_abstract_actions),
        }
        model = exact_model_for(cfg.env, env)
        if model is not None:
            # The best return from the very start states the evaluation episodes had.
            starts = model.state_indices(obs_stack(env.starts[: cfg.plan.episodes]))
            metrics["plan/optimal_episode_reward"] = float(model.optimal_values()[starts].mean())
        env.close()
        (out / "metrics.json").write_text(json.dumps(metrics))
        (out / "episodes.json").write_text(
            json.dumps(
                {
                    "reward": list(map(float, evaluation.episode_rewards)),
                    "length": list(map(int, evaluation.episode_lengths)),
                }
            )
        )
        with open(out / "quotient.pkl", "wb") as fh:
            pickle.dump(quotient, fh)

    path, cached = cache.get_or_compute(key, compute)
    metrics = json.loads((path / "metrics.json").read_text())
    return StageResult(key, path, cached, metrics)


def transfer_stage(cfg: RunConfig, cache: StageCache, collected: StageResult, partitioned: StageResult) -> StageResult:
    """Learn the target task with options from the source's quotient MDP, or a DQN baseline."""
    key = transfer_key(cfg, collected.key, partitioned.key)
    target = cfg.transfer.target_env
    assert target is not None  # preflight checks it

    def compute(out: Path) -> None:
        from opi_runner.quotient import QuotientMDP
        from opi_runner.transfer import TransferSource, train_on_target

        result = load_partition(partitioned)
        source_dqn = collected.path / "dqn.zip"
        source = TransferSource(
            QuotientMDP.from_partition(result),
            result.classifier,
            cfg.thresholds.tc,
            source_dqn if source_dqn.exists() else None,
        )
        dqn = dqn_config(cfg, cfg.transfer.steps)
        trained = train_on_target(
            cfg.transfer.settings(),
            source,
            target.id,
            dict(target.kwargs),
            dqn,
            seed=cfg.seed,
            device=cfg.device,
            progress=show_progress(),
        )
        metrics = {f"transfer/{k}": v for k, v in trained.summary().items()}
        (out / "metrics.json").write_text(json.dumps(metrics))
        series = {
            "step": trained.episode_end_steps.tolist(),
            "episode_reward": trained.episode_returns.tolist(),
            "episode_length": trained.episode_lengths.tolist(),
            "success": trained.episode_successes.astype(float).tolist(),
            "option": trained.episode_options.tolist(),
        }
        (out / "series.json").write_text(json.dumps(series))

    path, cached = cache.get_or_compute(key, compute)
    return StageResult(key, path, cached, json.loads((path / "metrics.json").read_text()))
