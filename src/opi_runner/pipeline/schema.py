"""Structured configs: the typed schema every composed config is validated against.

Types are checked by OmegaConf while Hydra composes (``thresholds.ta=abc`` fails there, naming
the key); ranges are checked by :func:`validate`, which runs before any compute and raises
:class:`ConfigError` naming the key and what is allowed.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any, List, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING

from opi_runner.transfer.config import METHODS, TransferConfig

SCALES = ("smoke", "small", "paper")
STAGES = ("collect", "partition", "plan", "transfer", "online")
COLLECTORS = ("random", "mixed", "dqn")
CLASSIFIERS = ("decision_tree", "knn", "drn")
TRANSFER_METHODS = ("none", *METHODS)
DEVICES = ("auto", "cpu", "cuda")


class ConfigError(ValueError):
    """A config value out of range; the message names the key and what is allowed."""


@dataclass
class EnvConfig:
    name: str = MISSING
    # A Gymnasium id; the opi/ ids are the paper's envs, anything else needs a Discrete action space.
    id: str = MISSING
    kwargs: dict[str, Any] = field(default_factory=dict)
    # Blocks world task (SPEC 1.3); None for the other envs.
    goal_position: Optional[int] = None
    goal_height: Optional[int] = None
    # Environment steps collected for OPI at each scale.
    collect_steps: dict[str, int] = field(default_factory=lambda: {"smoke": 300, "small": 3000, "paper": 3000})
    max_blocks: int = 10


@dataclass
class DQNSettings:
    optimizer: str = "adam"
    learning_rate: float = 1e-4
    momentum: float = 0.9
    buffer_size: int = 10_000
    batch_size: int = 32
    gamma: float = 0.9
    learning_starts: int = 60
    target_update_interval: int = 100
    train_freq: int = 1
    gradient_steps: int = 1
    exploration_initial_eps: float = 1.0
    exploration_final_eps: float = 0.1
    exploration_steps: int = 40_000
    n_envs: int = 1
    # Stride of the second conv: 2 is the paper's net (1/8 maps); 1 keeps 1/4 maps for small images.
    second_stride: int = 2
    # [[filters, kernel, stride], ...] replacing the paper's layers (and second_stride); null keeps them.
    conv_layers: Optional[List[List[int]]] = None
    # Collection only: probability that an exploratory action is a random state-changing one.
    explore_succeed_prob: float = 0.0


@dataclass
class CollectConfig:
    name: str = "random"
    steps: int = 3000
    # The OPI dataset is the last `last_n` transitions (SPEC 2: the last 20 000 of the DQN buffer).
    last_n: int = 20_000
    # `mixed`: probability of a uniformly random state-changing action instead of any action.
    succeed_prob: float = 0.5
    dqn: DQNSettings = field(default_factory=DQNSettings)


@dataclass
class DRNSettings:
    steps: int = 1500
    batch_size: int = 64
    learning_rate: float = 0.1
    weight_decay: float = 1e-4
    width: int = 32
    eval_every: int = 100


@dataclass
class ClassifierConfig:
    name: str = "decision_tree"
    # States per predict_all_actions call in State Projection (large for trees: call overhead).
    projection_batch_size: int = 4096
    # DRN: reuse a fit of the same dataset, labels, seed and settings (a threshold grid shares most).
    cache_fits: bool = True
    drn: DRNSettings = field(default_factory=DRNSettings)


@dataclass
class ThresholdsConfig:
    # T_a: a split is kept only when both new blocks hold more than `ta` transitions.
    ta: int = 0
    # T_c: predictions less confident than `tc` are left out of a state's key.
    tc: float = 0.0
    max_blocks: int = 10
    max_iterations: int = 50
    ta_counts: str = "all"
    split: str = "exact"  # "test": OPI's split test for stochastic dynamics (opi.OPIConfig)
    alpha: float = 1.0e-6  # level of the split test


@dataclass
class PlanConfig:
    episodes: int = 50
    gamma: float = 0.99


@dataclass
class OnlineConfig:
    # Stage `online` (Figure 3): steps per run, a rebuild every `rebuild_every` steps, and the
    # logged reward per time step averaged over bins of `bin_steps` (it must divide total_steps).
    total_steps: int = 15_000
    rebuild_every: int = 3000
    bin_steps: int = 500


@dataclass
class TransferGroupConfig(TransferConfig):
    """The ``transfer`` group: a Table 1 pair (conf/transfer/<pair>.yaml) and the transfer
    settings, which are the fields of :class:`opi_runner.transfer.TransferConfig` (declared,
    documented and range-checked there only). ``method=none``: no transfer stage."""

    name: str = "none"
    method: str = "none"
    source: Optional[str] = None
    target: Optional[str] = None
    # The target task's env config, composed from conf/env by the pair's defaults list.
    target_env: Optional[EnvConfig] = None

    def __post_init__(self) -> None:
        _one_of("transfer.method", self.method, TRANSFER_METHODS)
        try:
            self.check_settings()
        except ValueError as error:  # the message starts with the field's name
            raise ConfigError(f"transfer.{error}") from None

    def settings(self) -> TransferConfig:
        """The algorithm's settings alone (no pair), for :func:`opi_runner.transfer.train.train_on_target`."""
        return TransferConfig(**{f.name: getattr(self, f.name) for f in fields(TransferConfig)})


@dataclass
class ScaleConfig:
    name: str = "small"
    # Pucks world image = pucks_cells * 28 pixels (SPEC 8: 112 at paper scale).
    pucks_cells: int = 2


@dataclass
class TrackingConfig:
    enabled: bool = True
    uri: str = MISSING
    experiment: str = "opi-runner"
    artifact_root: str = MISSING


@dataclass
class RunConfig:
    env: EnvConfig = field(default_factory=EnvConfig)
    collect: CollectConfig = field(default_factory=CollectConfig)
    classifier: ClassifierConfig = field(default_factory=ClassifierConfig)
    thresholds: ThresholdsConfig = field(default_factory=ThresholdsConfig)
    plan: PlanConfig = field(default_factory=PlanConfig)
    transfer: TransferGroupConfig = field(default_factory=TransferGroupConfig)
    online: OnlineConfig = field(default_factory=OnlineConfig)
    scale: ScaleConfig = field(default_factory=ScaleConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    stages: list[str] = field(default_factory=lambda: list(STAGES))
    seed: int = 0
    device: str = "auto"
    threads: int = 1
    cache_dir: str = MISSING
    # Pictures and learning curves (off in tests that only count runs).
    pictures: bool = True
    # In a multirun, skip a job whose identical config already FINISHED in the same experiment.
    resume: bool = True


def register_configs() -> None:
    """Register the schema so ``conf/config.yaml`` can extend it."""
    store = ConfigStore.instance()
    store.store(name="run_schema", node=RunConfig)


def _one_of(key: str, value: Any, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ConfigError(f"{key}={value!r} is not allowed; choose one of {', '.join(allowed)}")


def _at_least(key: str, value: float, low: float) -> None:
    if value < low:
        raise ConfigError(f"{key}={value} is out of range; it must be >= {low}")


def _within(key: str, value: float, low: float, high: float) -> None:
    if not low <= value <= high:
        raise ConfigError(f"{key}={value} is out of range; it must be in [{low}, {high}]")


def validate(cfg: RunConfig) -> None:
    """Check every range the schema's types cannot express. Raises ConfigError naming the key."""
    t = cfg.thresholds
    _within("thresholds.tc", t.tc, 0.0, 1.0)
    _at_least("thresholds.ta", t.ta, 0)
    _at_least("thresholds.max_blocks", t.max_blocks, 2)
    _at_least("thresholds.max_iterations", t.max_iterations, 1)
    _one_of("thresholds.ta_counts", t.ta_counts, ("all", "confident"))
    _one_of("thresholds.split", t.split, ("exact", "test"))
    if not 0.0 < t.alpha < 1.0:
        raise ConfigError(f"thresholds.alpha={t.alpha} is out of range; it must be in (0, 1)")
    _one_of("scale.name", cfg.scale.name, SCALES)
    _at_least("scale.pucks_cells", cfg.scale.pucks_cells, 1)
    for stage in cfg.stages:
        _one_of("stages[]", stage, STAGES)
    _one_of("collect.name", cfg.collect.name, COLLECTORS)
    _at_least("collect.steps", cfg.collect.steps, 1)
    _at_least("collect.last_n", cfg.collect.last_n, 1)
    _within("collect.succeed_prob", cfg.collect.succeed_prob, 0.0, 1.0)
    d = cfg.collect.dqn
    _one_of("collect.dqn.optimizer", d.optimizer, ("adam", "momentum"))
    _at_least("collect.dqn.n_envs", d.n_envs, 1)
    _one_of("collect.dqn.second_stride", str(d.second_stride), ("1", "2"))
    if d.conv_layers is not None:
        from opi_runner.dqn.layers import validate_conv_layers

        try:
            validate_conv_layers(d.conv_layers)
        except ValueError as error:
            raise ConfigError(f"collect.dqn.{error}") from None
    _within("collect.dqn.gamma", d.gamma, 0.0, 1.0)
    _within("collect.dqn.explore_succeed_prob", d.explore_succeed_prob, 0.0, 1.0)
    _one_of("classifier.name", cfg.classifier.name, CLASSIFIERS)
    _at_least("classifier.drn.steps", cfg.classifier.drn.steps, 1)
    _at_least("classifier.projection_batch_size", cfg.classifier.projection_batch_size, 1)
    _at_least("plan.episodes", cfg.plan.episodes, 1)
    _within("plan.gamma", cfg.plan.gamma, 0.0, 1.0)
    _one_of("transfer.method", cfg.transfer.method, TRANSFER_METHODS)
    for name in ("total_steps", "rebuild_every", "bin_steps"):
        _at_least(f"online.{name}", getattr(cfg.online, name), 1)
    if cfg.online.total_steps % cfg.online.bin_steps:
        raise ConfigError(
            f"online.bin_steps={cfg.online.bin_steps} must divide online.total_steps={cfg.online.total_steps}"
        )
    _one_of("device", cfg.device, DEVICES)
    _at_least("threads", cfg.threads, 1)
    if cfg.env.goal_height is not None:
        num_blocks = int(cfg.env.kwargs.get("num_blocks", 3))
        _within("env.goal_height", cfg.env.goal_height, 0, num_blocks - 1)
    if cfg.env.goal_position is not None:
        num_positions = int(cfg.env.kwargs.get("num_positions", 4))
        _within("env.goal_position", cfg.env.goal_position, 0, num_positions - 1)
