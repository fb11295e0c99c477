"""Structured configs: the typed schema every composed config is validated against.

The algorithm's own settings dataclasses are the schema of their config groups:
``collect.dqn`` is :class:`~opi_runner.dqn.config.DQNConfig`, ``classifier.drn`` is
:class:`~opi_runner.classifiers.drn_config.DRNConfig`, ``thresholds`` is
:class:`~opi_runner.opi.OPIConfig`; the dataclasses below hold only what the pipeline adds.
A setting is declared once: its dataclass field (type, default, range check in
``__post_init__``) and its line in the group's yaml.

Types are checked by OmegaConf while Hydra composes (``thresholds.ta=abc`` fails there, naming
the key); ranges by each dataclass's ``__post_init__`` when :func:`load` builds the typed config,
before any compute; :func:`load` turns their ValueError into :class:`ConfigError` naming the full
key (``collect.dqn.gamma``) and what is allowed. Nothing here imports torch.
"""

from __future__ import annotations

import dataclasses
import difflib
import re
import typing
from dataclasses import dataclass, field, fields
from typing import Any, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from opi_runner.classifiers.drn_config import DRNConfig
from opi_runner.dqn.config import DQNConfig
from opi_runner.opi import OPIConfig
from opi_runner.transfer.config import METHODS, TransferConfig

SCALES = ("smoke", "small", "paper")
STAGES = ("collect", "partition", "plan", "transfer", "online")
COLLECTORS = ("random", "mixed", "dqn")
CLASSIFIERS = ("decision_tree", "knn", "drn")
TRANSFER_METHODS = ("none", *METHODS)
DEVICES = ("auto", "cpu", "cuda")


PARTITION_SOURCES = ("opi", "minimal")
QUOTIENTS = ("block", "state_block")


class ConfigError(ValueError):
    """A config value out of range; the message names the key and what is allowed."""


def _one_of(name: str, value: Any, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ValueError(f"{name} must be one of {', '.join(allowed)}, got {value!r}")


def _at_least(name: str, value: float, low: float) -> None:
    if value < low:
        raise ValueError(f"{name} must be >= {low}, got {value!r}")


def _within(name: str, value: float, low: float, high: float) -> None:
    if not low <= value <= high:
        raise ValueError(f"{name} must be in [{low}, {high}], got {value!r}")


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
    # DRN training steps per OPI iteration where this env needs more than its scale gives
    # (conf/scale/<scale>.yaml reads env.drn_steps.<scale>, else its own default).
    drn_steps: dict[str, int] = field(default_factory=dict)
    max_blocks: int = 10

    def __post_init__(self) -> None:
        if self.goal_height is not None:
            _within("goal_height", self.goal_height, 0, int(self.kwargs.get("num_blocks", 3)) - 1)
        if self.goal_position is not None:
            _within("goal_position", self.goal_position, 0, int(self.kwargs.get("num_positions", 4)) - 1)
        if sorted(self.collect_steps) != sorted(SCALES) or min(self.collect_steps.values()) < 1:
            raise ValueError(
                f"collect_steps must map each of {', '.join(SCALES)} to >= 1 steps, got {self.collect_steps}"
            )
        if not set(self.drn_steps) <= set(SCALES) or min(self.drn_steps.values(), default=1) < 1:
            raise ValueError(f"drn_steps must map some of {', '.join(SCALES)} to >= 1 steps, got {self.drn_steps}")
        _at_least("max_blocks", self.max_blocks, 2)


@dataclass
class CollectConfig:
    name: str = "random"
    steps: int = 3000
    # The OPI dataset is the last `last_n` transitions (SPEC 2: the last 20 000 of the DQN buffer).
    last_n: int = 20_000
    # `mixed`: probability of a uniformly random state-changing action instead of any action.
    succeed_prob: float = 0.5
    # The DQN of collect=dqn and of the transfer stage (whose budget is transfer.steps).
    dqn: DQNConfig = field(default_factory=DQNConfig)

    def __post_init__(self) -> None:
        _one_of("name", self.name, COLLECTORS)
        _at_least("steps", self.steps, 1)
        _at_least("last_n", self.last_n, 1)
        _within("succeed_prob", self.succeed_prob, 0.0, 1.0)


@dataclass
class ClassifierConfig:
    name: str = "decision_tree"
    # States per predict_all_actions call in State Projection (large for trees: call overhead);
    # OPI reads it as thresholds.projection_batch_size.
    projection_batch_size: int = 4096
    # DRN: reuse a fit of the same dataset, labels, seed and settings (a threshold grid shares most).
    cache_fits: bool = True
    drn: DRNConfig = field(default_factory=DRNConfig)

    def __post_init__(self) -> None:
        _one_of("name", self.name, CLASSIFIERS)
        _at_least("projection_batch_size", self.projection_batch_size, 1)


@dataclass
class PlanConfig:
    episodes: int = 50
    gamma: float = 0.99
    # "block": the paper's quotient (Definition 6: each block leads to its transitions' majority
    # key); "state_block": transitions estimated per abstract state and block from counts
    # (opi_runner.quotient's module docstring).
    quotient: str = "state_block"

    def __post_init__(self) -> None:
        _at_least("episodes", self.episodes, 1)
        _within("gamma", self.gamma, 0.0, 1.0)
        _one_of("quotient", self.quotient, QUOTIENTS)


@dataclass
class OnlineConfig:
    # Stage `online` (Figure 3): steps per run, a rebuild every `rebuild_every` steps, and the
    # logged reward per time step averaged over bins of `bin_steps` (it must divide total_steps).
    total_steps: int = 15_000
    rebuild_every: int = 3000
    bin_steps: int = 500

    def __post_init__(self) -> None:
        for name in ("total_steps", "rebuild_every", "bin_steps"):
            _at_least(name, getattr(self, name), 1)
        if self.total_steps % self.bin_steps:
            raise ValueError(f"bin_steps must divide total_steps={self.total_steps}, got {self.bin_steps}")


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
        _one_of("method", self.method, TRANSFER_METHODS)
        self.check_settings()  # messages start with the field's name: load names the full key

    def settings(self) -> TransferConfig:
        """The algorithm's settings alone (no pair), for :func:`opi_runner.transfer.train.train_on_target`."""
        return TransferConfig(**{f.name: getattr(self, f.name) for f in fields(TransferConfig)})


@dataclass
class ScaleConfig:
    name: str = "small"
    # Pucks world image = pucks_cells * 28 pixels (SPEC 8: 112 at paper scale).
    pucks_cells: int = 2

    def __post_init__(self) -> None:
        _one_of("name", self.name, SCALES)
        _at_least("pucks_cells", self.pucks_cells, 1)


@dataclass
class TrackingConfig:
    enabled: bool = True
    uri: str = MISSING
    experiment: str = "opi-runner"
    artifact_root: str = MISSING

    def __post_init__(self) -> None:
        # uri and artifact_root are checked against the filesystem by checks.preflight.
        if not self.experiment.strip():
            raise ValueError("experiment must be a non-empty MLflow experiment name, got ''")
        # The name is a directory under artifact_root: `../../etc` or `/abs` would put the
        # artifacts outside it.
        if set(self.experiment) & set("/\\\0") or self.experiment.strip() in (".", ".."):
            raise ValueError(
                "experiment must be a name, not a path (no '/', '\\', '.' or '..'; it names the directory "
                f"<tracking.artifact_root>/<experiment>), e.g. table1-smoke, got {self.experiment!r}"
            )


@dataclass
class RunConfig:
    env: EnvConfig = field(default_factory=EnvConfig)
    collect: CollectConfig = field(default_factory=CollectConfig)
    classifier: ClassifierConfig = field(default_factory=ClassifierConfig)
    thresholds: OPIConfig = field(default_factory=OPIConfig)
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
    # "opi": the partition stage runs OPI; "minimal": it fits the classifier on the minimal
    # homomorphism's labels instead (pucks tasks), whose plan is the dataset's planning ceiling.
    partition_from: str = "opi"

    def __post_init__(self) -> None:
        if not self.stages:
            raise ValueError(f"stages must list at least one of {', '.join(STAGES)}, got []")
        for stage in self.stages:
            _one_of("stages", stage, STAGES)
        # numpy seeds are 32-bit unsigned.
        _within("seed", self.seed, 0, 2**32 - 1)
        _one_of("device", self.device, DEVICES)
        _at_least("threads", self.threads, 1)
        _one_of("partition_from", self.partition_from, PARTITION_SOURCES)


def _writable(node: DictConfig) -> DictConfig:
    """Clear the read-only flag OmegaConf puts on the nodes of frozen dataclasses (the
    algorithm's settings are frozen; Hydra must still merge yaml and overrides into them)."""
    OmegaConf.set_readonly(node, None)
    for key in node:
        child = node._get_node(key)
        if isinstance(child, DictConfig):
            _writable(child)
    return node


def register_configs() -> None:
    """Register the schema so ``conf/config.yaml`` can extend it."""
    store = ConfigStore.instance()
    store.store(name="run_schema", node=_writable(OmegaConf.structured(RunConfig)))


def _schema_type(node: DictConfig) -> type | None:
    kind = OmegaConf.get_type(node)
    return kind if isinstance(kind, type) and dataclasses.is_dataclass(kind) else None


def _fields(schema: type) -> dict[str, Any]:
    """Field name -> its dataclass type (Optional unwrapped), or None for a plain value."""
    out: dict[str, Any] = {}
    for name, hint in typing.get_type_hints(schema).items():
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        kind = args[0] if typing.get_origin(hint) is typing.Union and len(args) == 1 else hint
        out[name] = kind if dataclasses.is_dataclass(kind) else None
    return out


def setting_keys(schema: type = RunConfig, prefix: str = "") -> list[str]:
    """Every full key of the schema (``collect.dqn.gamma``, ...)."""
    keys = []
    for name, kind in _fields(schema).items():
        keys += setting_keys(kind, f"{prefix}{name}.") if kind is not None else [f"{prefix}{name}"]
    return keys


def unknown_key_error(key: str) -> ConfigError:
    """The error for a key outside the schema: the valid keys of its group, and the full keys
    that end like it (``tc`` -> ``thresholds.tc``)."""
    schema, group = RunConfig, []
    for part in key.split("."):
        kind = _fields(schema).get(part, False)
        if kind is False or kind is None:
            break
        schema = kind
        group.append(part)
    where = f"{'.'.join(group)} has" if group else "the top-level settings are"
    message = f"{key} is not a setting; {where}: {', '.join(_fields(schema))}"
    last = key.rsplit(".", 1)[-1]
    keys = setting_keys()
    similar = [k for k in keys if k.rsplit(".", 1)[-1] == last and k != key] or difflib.get_close_matches(key, keys, 3)
    if similar:
        message += f" (did you mean {' or '.join(similar)}?)"
    return ConfigError(message)


def check_known_keys(cfg: DictConfig, schema: type = RunConfig, prefix: str = "") -> None:
    """Every key must be a field of its node's dataclass (``+foo=1`` adds one Hydra lets in).

    :raises ConfigError: naming the key and listing the valid keys of its group.
    """
    fields = _fields(schema)
    for key in cfg:
        if key == "hydra" and not prefix:
            continue
        if key not in fields:
            raise unknown_key_error(f"{prefix}{key}")
        child = cfg._get_node(key)
        if fields[key] is not None and isinstance(child, DictConfig) and not child._is_none():
            check_known_keys(child, fields[key], f"{prefix}{key}.")


_REQUIREMENT = re.compile(r"^(?P<name>[A-Za-z_]\w*)(?P<rest>.*?)(, got .*)?$", re.S)


def _setting_error(node: DictConfig, error: ValueError, prefix: str = "") -> ConfigError:
    """The ConfigError for the deepest dataclass under ``node`` whose ``__post_init__`` fails
    (their messages start with the field's name: ``gamma must be in [0, 1], got 1.5``)."""
    for key in node:
        child = node._get_node(key)
        if isinstance(child, DictConfig) and not child._is_none() and _schema_type(child) is not None:
            try:
                OmegaConf.to_object(child)
            except ValueError as inner:
                return _setting_error(child, inner, f"{prefix}{key}.")
            except OmegaConfBaseException:
                pass  # not this node's range check: load reports it
    match = _REQUIREMENT.match(str(error))
    names = {f.name for f in dataclasses.fields(_schema_type(node) or RunConfig)}
    if match is None or match["name"] not in names:
        return ConfigError(f"{prefix.rstrip('.') or 'config'}: {error}")
    name, rest = match["name"], match["rest"].lstrip(":").strip()
    value = OmegaConf.to_container(node, resolve=True)[name]
    rest = f"is not allowed; it {rest}" if rest.startswith("must") else f"is not allowed: {rest}"
    got = (match[3] or "")[len(", got ") :]
    if got and got != repr(value):  # the offending element of a list
        rest += f" (got {got})"
    return ConfigError(f"{prefix}{name}={value!r} {rest}")


def load_tracking(node: DictConfig) -> TrackingConfig:
    """The typed ``tracking`` settings alone: a sweep checks where it logs before its points.

    :raises ConfigError: naming the full key and what is allowed.
    """
    try:
        obj = OmegaConf.to_object(node)
    except ValueError as error:
        raise _setting_error(node, error, "tracking.") from None
    assert isinstance(obj, TrackingConfig)
    return obj


def load(cfg: DictConfig) -> RunConfig:
    """The typed config: keys checked against the schema, every range by its dataclass.

    :raises ConfigError: naming the full key and what is allowed.
    """
    check_known_keys(cfg)
    try:
        obj = OmegaConf.to_object(cfg)
    except ValueError as error:
        raise _setting_error(cfg, error) from None
    except OmegaConfBaseException as error:
        key = getattr(error, "full_key", None) or "config"
        raise ConfigError(f"{key}: {getattr(error, 'msg', error)}") from None
    assert isinstance(obj, RunConfig)
    return obj
