"""The config tree against its schema: every option loads, every yaml key is a setting, every
algorithm setting is in its group's yaml and range-checked, scales set what they say."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf, open_dict

import opi_runner.pipeline  # noqa: F401  (schema and resolvers)
from opi_runner.classifiers.drn_config import DRNConfig
from opi_runner.dqn.config import DQNConfig
from opi_runner.opi import OPIConfig
from opi_runner.pipeline import schema
from opi_runner.pipeline.checks import load_config, preflight
from opi_runner.pipeline.schema import ConfigError, RunConfig

CONF = Path(__file__).resolve().parents[2] / "conf"
GROUPS = ["env", "collect", "classifier", "thresholds", "plan", "transfer", "scale", "tracking"]


def options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF / group).glob("*.yaml"))


def compose_run(*overrides: str) -> RunConfig:
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(config_name="config", overrides=list(overrides))
    return load_config(cfg)


def source_env(transfer: str) -> list[str]:
    return [f"env={OmegaConf.load(CONF / 'transfer' / f'{transfer}.yaml').source}"] if transfer != "none" else []


CASES = [(g, o) for g in GROUPS for o in options(g)]


@pytest.mark.parametrize(("group", "option"), CASES, ids=[f"{g}={o}" for g, o in CASES])
def test_every_option_loads_and_passes_preflight(group: str, option: str, tmp_path: Path) -> None:
    extra = source_env(option) if group == "transfer" else []
    cfg = compose_run(f"{group}={option}", "scale=smoke", f"cache_dir={tmp_path}", *extra)
    # The algorithm's own dataclasses come out of the config, ready for the library.
    assert isinstance(cfg.collect.dqn, DQNConfig) and isinstance(cfg.classifier.drn, DRNConfig)
    assert isinstance(cfg.thresholds, OPIConfig)
    assert cfg.collect.steps == cfg.env.collect_steps["smoke"]
    if group == "transfer" and option != "none":
        assert cfg.transfer.target_env is not None and cfg.transfer.target_env.name == cfg.transfer.target
    cfg = dataclasses.replace(cfg, tracking=dataclasses.replace(cfg.tracking, enabled=False))
    if group not in ("classifier", "collect") or option in ("decision_tree", "knn", "random"):
        preflight(cfg)  # envs build; the DRN and the DQN need a pucks env (test_bad_input.py)


def _paths(tree: Any, prefix: str) -> list[str]:
    if not isinstance(tree, dict) or not tree:
        return [prefix]
    return [p for key, value in tree.items() for p in _paths(value, f"{prefix}.{key}" if prefix else str(key))]


def _yaml_keys(group: str, option: str) -> list[str]:
    """Full keys an option file sets (``# @package _global_`` files set them from the root)."""
    path = CONF / group / f"{option}.yaml"
    tree = OmegaConf.to_container(OmegaConf.load(path), resolve=False)
    tree.pop("defaults", None)
    prefix = "" if path.read_text().startswith("# @package _global_") else group
    return _paths(tree, prefix)


def test_every_yaml_key_is_a_setting() -> None:
    keys = set(schema.setting_keys())
    free = ("env.kwargs.", "env.collect_steps.", "env.drn_steps.", "transfer.target_env.kwargs.", "hydra.")
    for group in GROUPS:
        for option in options(group):
            for key in _yaml_keys(group, option):
                assert key in keys or key.startswith(free), f"conf/{group}/{option}.yaml: {key}"


@pytest.mark.parametrize(
    ("config", "files"),
    [
        (DQNConfig, ["collect/dqn"]),
        (DRNConfig, ["classifier/drn"]),
        (OPIConfig, ["thresholds/default", "thresholds/pucks"]),
    ],
    ids=["DQNConfig", "DRNConfig", "OPIConfig"],
)
def test_every_algorithm_setting_is_in_its_yaml(config: type, files: list[str]) -> None:
    """A setting is one dataclass field plus one yaml line: the yaml line must not be forgotten."""
    for file in files:
        group, option = file.split("/")
        prefix = {"collect": "collect.dqn.", "classifier": "classifier.drn.", "thresholds": "thresholds."}[group]
        written = {key[len(prefix) :] for key in _yaml_keys(group, option) if key.startswith(prefix)}
        assert {f.name for f in dataclasses.fields(config)} <= written, file


NUMERIC = [
    key
    for key in schema.setting_keys()
    if not key.startswith("transfer.target_env.")  # None unless a pair is chosen
    and isinstance(OmegaConf.select(OmegaConf.structured(RunConfig), key), (int, float))
    and not isinstance(OmegaConf.select(OmegaConf.structured(RunConfig), key), bool)
]


@pytest.mark.parametrize("key", NUMERIC)
def test_every_numeric_setting_refuses_minus_one_naming_its_key(key: str) -> None:
    """Every numeric setting has a range check, and its error names the full key."""
    with pytest.raises(ConfigError, match=rf"^{key.replace('.', '[.]')}=-1"):
        compose_run(f"{key}=-1")


def test_the_numeric_settings_are_all_found() -> None:
    assert {"collect.dqn.gamma", "classifier.drn.filters", "thresholds.ta", "plan.gamma", "seed"} <= set(NUMERIC)
    assert {
        f"collect.dqn.{f.name}"
        for f in dataclasses.fields(DQNConfig)
        if f.name not in ("conv_layers", "optimizer", "precision")
    } <= set(NUMERIC)


@pytest.mark.parametrize("classifier", options("classifier"))
@pytest.mark.parametrize("thresholds", options("thresholds"))
def test_projection_batch_is_the_classifiers(classifier: str, thresholds: str) -> None:
    cfg = compose_run(f"classifier={classifier}", f"thresholds={thresholds}")
    assert cfg.thresholds.projection_batch_size == cfg.classifier.projection_batch_size


@pytest.mark.parametrize("scale", options("scale"))
def test_scales_set_what_their_yaml_says(scale: str) -> None:
    """Each value a scale file sets is the composed value (no group or _self_ overrides it),
    on the job that uses it (collect=dqn, classifier=drn, a pucks env)."""
    cfg = compose_run("env=pucks_stack3", "collect=dqn", "classifier=drn", f"scale={scale}")
    raw = OmegaConf.to_container(OmegaConf.load(CONF / "scale" / f"{scale}.yaml"), resolve=False)
    as_dict = OmegaConf.to_container(OmegaConf.structured(cfg))
    for key in _paths(raw, ""):
        parent, _, leaf = key.rpartition(".")
        if OmegaConf.is_interpolation(OmegaConf.select(OmegaConf.create(raw), parent), leaf):
            continue  # read from the env (test_drn_steps_are_the_scales_unless_the_env_asks_for_more)
        expected = OmegaConf.select(OmegaConf.create(raw), key)
        actual = OmegaConf.select(OmegaConf.create(as_dict), key)
        if key == "collect.dqn.conv_layers" and expected is not None:
            expected = [list(layer) for layer in expected]
            actual = [list(layer) for layer in actual]
        assert actual == expected, key
    # and they differ where the scales are meant to differ
    assert cfg.env.kwargs["num_cells"] == cfg.scale.pucks_cells
    assert cfg.collect.dqn.total_steps == cfg.collect.steps == cfg.env.collect_steps[scale]


@pytest.mark.parametrize("scale,default", [("smoke", 30), ("small", 300), ("paper", 1500)])
def test_drn_steps_are_the_scales_unless_the_env_asks_for_more(scale: str, default: int) -> None:
    """3-puck images need a longer DRN fit at small than 2-puck ones (conf/env/pucks_*3.yaml);
    every other env and scale keeps the scale's own budget."""
    for env in ("pucks_stack2", "blocks_world", "pucks_stack3", "pucks_component3", "pucks_stairs3"):
        cfg = compose_run(f"env={env}", "classifier=drn", f"scale={scale}")
        three_pucks = env.endswith("3")
        assert cfg.classifier.drn.steps == (1000 if three_pucks and scale == "small" else default), (env, scale)


def test_env_drn_steps_out_of_range_names_the_key() -> None:
    with pytest.raises(ConfigError, match=r"^env.drn_steps=.*must map some of smoke, small, paper to >= 1"):
        compose_run("env=pucks_stack3", "+env.drn_steps.huge=5")
    with pytest.raises(ConfigError, match=r"^env.drn_steps"):
        compose_run("env=pucks_stack3", "env.drn_steps.small=0")


def test_scales_differ_in_budget() -> None:
    smoke, small, paper = (
        compose_run("env=pucks_stack3", "collect=dqn", "classifier=drn", f"scale={s}")
        for s in ("smoke", "small", "paper")
    )
    assert smoke.collect.steps < small.collect.steps < paper.collect.steps == 800_000
    assert smoke.classifier.drn.steps < small.classifier.drn.steps < paper.classifier.drn.steps == 1500
    assert paper.collect.dqn.second_stride == 2 and paper.collect.dqn.conv_layers is None
    assert smoke.transfer.steps < small.transfer.steps < paper.transfer.steps


def test_validating_a_blocks_world_job_imports_no_torch(tmp_path: Path) -> None:
    code = (
        "import sys; from opi_runner.pipeline import cli, checks; "
        f"(cfg,) = cli.check_overrides(['cache_dir={tmp_path}/c', 'tracking.uri=sqlite:///{tmp_path}/m.db']); "
        "checks.preflight(cfg); assert 'torch' not in sys.modules, 'torch imported'"
    )
    root = CONF.parent
    proc = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=60,
        env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(root / "src"), "OPI_PROJECT_ROOT": str(root)},
    )
    assert proc.returncode == 0, proc.stderr


def test_transfer_pair_composes_target_env() -> None:
    cfg = compose_run("env=pucks_stack2", "transfer=stack2_to_stack3", "scale=paper")
    assert cfg.transfer.target_env is not None
    assert cfg.transfer.target_env.id == "opi/PucksStack3-v0"
    # Paper scale: 112x112 images for source and target alike.
    assert cfg.env.kwargs["num_cells"] * cfg.env.kwargs["cell_size"] == 112
    assert cfg.transfer.target_env.kwargs["num_cells"] == 4


def test_blocks_world_task_reaches_env_kwargs() -> None:
    cfg = compose_run("env.goal_position=3", "env.goal_height=2")
    assert cfg.env.kwargs["goal_position"] == 3 and cfg.env.kwargs["goal_height"] == 2


TEMPLATES = sorted(p.stem for p in (CONF.parent / "multirun_templates" / "sweep").glob("*.yaml"))


@pytest.mark.parametrize("name", TEMPLATES)
def test_multirun_templates_compose(name: str, monkeypatch) -> None:
    monkeypatch.setenv("OPI_PROJECT_ROOT", str(CONF.parent))
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        extra = ["env=pucks_stack2", "transfer=stack2_to_stack3"] if name.startswith("table1") else []
        cfg = compose(
            config_name="config", overrides=[f"+sweep={name}", "scale=smoke", *extra], return_hydra_config=True
        )
    params = cfg.hydra.sweeper.params
    assert len(params) >= 1
    for key in params:
        if not key.startswith("+"):  # `+group` adds a config group (multirun_templates/table1_pair)
            assert OmegaConf.select(cfg, key) is not None, key  # every swept key exists in the schema
    with open_dict(cfg):
        del cfg["hydra"]
    load_config(cfg)


@pytest.mark.parametrize("scale", ["smoke", "small", "paper"])
def test_every_scales_dqn_has_a_greedy_pixel_on_every_puck(scale: str) -> None:
    """SPEC 8: the Q-maps are upsampled, so only some pixels can be greedy; each scale's
    network must still reach every puck of the image size that scale gives the env."""
    from opi_runner.dqn.policy import FCNQNetwork, pucks_hit, reachable_action_mask
    from opi_runner.envs.pucks_world import PucksWorldEnv
    from opi_runner.pipeline.stages import dqn_config

    cfg = compose_run("env=pucks_stack3", "collect=dqn", f"scale={scale}")
    kwargs = dict(cfg.env.kwargs)
    env = PucksWorldEnv(task="stack", num_pucks=3, num_cells=kwargs["num_cells"], cell_size=kwargs["cell_size"])
    mask = reachable_action_mask(FCNQNetwork(env.size, dqn_config(cfg, 1).network_layers()))
    for seed in range(100):
        env.reset(seed=seed)
        pucks = np.array([puck for stack in env.get_layout().stacks for puck in stack])
        assert pucks_hit(mask, pucks[:, :2], pucks[:, 2]).all(), f"seed {seed}"
