"""The transfer settings as Hydra composes them: each scale's epsilon schedule and budget, and
every option setting reaching the objects it configures (SPEC 5)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from stacking import PixelOracle, stacking_quotient

import opi_runner.pipeline  # noqa: F401  (schema and resolvers)
from opi_runner.pipeline.job import load_config
from opi_runner.pipeline.schema import ConfigError, RunConfig
from opi_runner.pipeline.stages import dqn_config
from opi_runner.transfer import TransferConfig
from opi_runner.transfer.train import OptionsDQN, TransferSource, build_agent

CONF = Path(__file__).resolve().parents[2] / "conf"
PAIR = ("env=pucks_stack2", "transfer=stack2_to_stack3", "collect=dqn")

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def compose_run(*overrides: str) -> RunConfig:
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return load_config(compose(config_name="config", overrides=[*PAIR, *overrides]))


def agent_of(cfg: RunConfig, source: TransferSource = TransferSource()):
    """The transfer stage's agent for ``cfg`` (as pipeline.stages builds it), on CPU."""
    target = cfg.transfer.target_env
    assert target is not None
    dqn = dqn_config(cfg, cfg.transfer.steps)
    return build_agent(cfg.transfer.settings(), source, target.id, dict(target.kwargs), dqn, seed=0, device="cpu")


def epsilon_at(agent, steps: int, k: int) -> float:
    """Epsilon of the DQN's schedule after k of ``steps`` env steps (SB3: progress remaining)."""
    return float(agent.exploration_schedule(1.0 - k / steps))


@pytest.mark.parametrize(
    ("scale", "exploration_steps", "min_steps"),
    [("smoke", 100, 300), ("small", 10_000, 20_000), ("paper", 10_000, 400_000)],
)
def test_each_scales_transfer_dqn_anneals_over_the_transfers_own_schedule(scale, exploration_steps, min_steps) -> None:
    cfg = compose_run(f"scale={scale}", "transfer.method=baseline")
    assert cfg.transfer.exploration_steps == exploration_steps
    assert cfg.transfer.steps >= min_steps
    # Not the source collection's schedule (40 000 at paper scale, 2 500 at small).
    assert cfg.collect.dqn.exploration_steps != exploration_steps
    agent = agent_of(cfg)
    steps, start, end = (
        cfg.transfer.steps,
        cfg.collect.dqn.exploration_initial_eps,
        cfg.collect.dqn.exploration_final_eps,
    )
    for k in (0, exploration_steps // 4, exploration_steps // 2, exploration_steps):
        assert epsilon_at(agent, steps, k) == pytest.approx(start + (end - start) * k / exploration_steps)
    assert epsilon_at(agent, steps, exploration_steps + 1) == pytest.approx(end)
    assert epsilon_at(agent, steps, steps) == pytest.approx(end)


def test_every_option_setting_reaches_the_options_and_their_values() -> None:
    cfg = compose_run(
        "scale=smoke",
        "transfer.option_alpha=0.3",
        "transfer.option_epsilon=0.25",
        "transfer.option_gamma=0.8",
        "transfer.option_max_length=7",
    )
    agent = agent_of(cfg, TransferSource(stacking_quotient(), PixelOracle(56), tc=0.5))
    assert isinstance(agent, OptionsDQN)
    values = agent.option_values
    assert (values.alpha, values.epsilon, values.gamma) == (0.3, 0.25, 0.8)
    assert [option.max_length for option in agent.option_set] == [7] * 3
    # The defaults are the paper's; no cap set: the target env's 20-step episode.
    default = agent_of(compose_run("scale=smoke"), TransferSource(stacking_quotient(), PixelOracle(56), tc=0.5))
    assert (default.option_values.alpha, default.option_values.epsilon, default.option_values.gamma) == (0.1, 0.1, 0.9)
    assert [option.max_length for option in default.option_set] == [20] * 3


def test_the_schema_is_the_algorithms_settings() -> None:
    cfg = compose_run("scale=small", "transfer.stop_at_target=true", "transfer.window=20")
    settings = cfg.transfer.settings()
    assert type(settings) is TransferConfig and isinstance(cfg.transfer, TransferConfig)
    assert settings == TransferConfig(
        method="options", steps=20_000, exploration_steps=10_000, window=20, stop_at_target=True
    )


@pytest.mark.parametrize(
    "override",
    [
        "transfer.option_alpha=0",
        "transfer.option_epsilon=1.5",
        "transfer.option_gamma=-0.1",
        "transfer.option_max_length=0",
        "transfer.exploration_steps=0",
        "transfer.steps=0",
        "transfer.rate=0",
        "transfer.method=dqn",
    ],
)
def test_bad_transfer_values_name_their_key(override: str) -> None:
    key = override.split("=")[0]
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        compose_run(override)


def test_the_schedule_is_what_the_dqn_records() -> None:
    """The schedule read above is the one a run goes through (recorded epsilon, smoke budget)."""
    from opi_runner.transfer.train import result, run

    cfg = compose_run("scale=smoke", "transfer.method=baseline", "transfer.steps=40", "transfer.exploration_steps=20")
    agent = agent_of(cfg)
    recorder, wall = run(agent, cfg.transfer.settings())
    trained = result(agent, cfg.transfer.settings(), "target", 0, recorder, wall)
    expected = [epsilon_at(agent, 40, k - 1) for k in trained.epsilon_step]
    np.testing.assert_allclose(trained.epsilon, expected)
    assert trained.epsilon[-1] == pytest.approx(cfg.collect.dqn.exploration_final_eps)
