"""Every config group option composes at scale=smoke and passes validation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf, open_dict

import opi_runner.pipeline  # noqa: F401  (schema and resolvers)
from opi_runner.pipeline.job import load_config
from opi_runner.pipeline.schema import ConfigError, RunConfig

CONF = Path(__file__).resolve().parents[2] / "conf"
GROUPS = ["env", "collect", "classifier", "thresholds", "plan", "transfer", "scale", "tracking"]


def options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF / group).glob("*.yaml"))


def compose_run(*overrides: str) -> RunConfig:
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(config_name="config", overrides=list(overrides))
    return load_config(cfg)


CASES = [(g, o) for g in GROUPS for o in options(g)]


@pytest.mark.parametrize(("group", "option"), CASES, ids=[f"{g}={o}" for g, o in CASES])
def test_every_option_composes_at_smoke(group: str, option: str) -> None:
    extra = []
    if group == "transfer" and option != "none":
        source = OmegaConf.load(CONF / "transfer" / f"{option}.yaml").source
        extra = [f"env={source}"]
    cfg = compose_run(f"{group}={option}", "scale=smoke", *extra)
    assert cfg.scale.name == "smoke"
    if group in ("env", "collect", "classifier", "transfer"):
        assert getattr(cfg, group).name == option
    # Budgets resolve from the env's per-scale table.
    assert cfg.collect.steps == cfg.env.collect_steps["smoke"]


def test_transfer_pair_composes_target_env() -> None:
    cfg = compose_run("env=pucks_stack2", "transfer=stack2_to_stack3", "scale=paper")
    assert cfg.transfer.target_env is not None
    assert cfg.transfer.target_env.id == "opi/PucksStack3-v0"
    # Paper scale: 112x112 images for source and target alike.
    assert cfg.env.kwargs["num_cells"] * cfg.env.kwargs["cell_size"] == 112
    assert cfg.transfer.target_env.kwargs["num_cells"] == 4


def test_scales_set_budgets() -> None:
    smoke = compose_run("env=pucks_stack3", "collect=dqn", "classifier=drn", "scale=smoke")
    paper = compose_run("env=pucks_stack3", "collect=dqn", "classifier=drn", "scale=paper")
    assert smoke.collect.steps < paper.collect.steps == 800_000
    assert paper.classifier.drn.steps == 1500 and paper.collect.dqn.exploration_steps == 40_000
    assert paper.collect.dqn.second_stride == 2 and smoke.collect.dqn.second_stride == 1


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("thresholds.tc=1.5", "thresholds.tc"),
        ("thresholds.ta=-1", "thresholds.ta"),
        ("thresholds.max_blocks=1", "thresholds.max_blocks"),
        ("env.goal_height=5", "env.goal_height"),
        ("env.goal_position=4", "env.goal_position"),
        ("plan.episodes=0", "plan.episodes"),
        ("device=tpu", "device"),
        ("collect.dqn.conv_layers=[[16,8,4],[3,1,1]]", "collect.dqn.conv_layers"),
        ("collect.dqn.conv_layers=[[16,8,0],[2,1,1]]", "collect.dqn.conv_layers"),
    ],
)
def test_out_of_range_values_name_their_key(override: str, key: str) -> None:
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        compose_run(override)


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
