"""Figure 3 as a pipeline stage: what a run logs, what the report makes of it, the optimal rate."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from fake_store import make_store

import opi_runner  # noqa: F401  (registers the opi/ envs)
from opi_runner.envs.exact_model import ExactModel, stochastic_model
from opi_runner.online import optimal_episode_lengths, optimal_policy, optimal_reward_per_step, run_online_abstraction
from opi_runner.opi import OPIConfig
from opi_runner.reports import fig3
from opi_runner.reports.store import finished_runs


def _chain() -> ExactModel:
    """0 -> 1 -> 2 (goal, +10) under action 0; action 1 stays (-1). Start states 0 and 1."""
    next_state = np.array([[1, 0], [2, 1], [-1, -1]])
    reward = np.array([[-1.0, -1.0], [10.0, -1.0], [0.0, 0.0]])
    return ExactModel(
        observations=np.array([[0], [1], [2]]),
        next_state=next_state,
        reward=reward,
        terminal=np.array([False, False, True]),
        start_states=np.array([0, 1]),
    )


class _Starts(gym.Env):
    """Resets to state 0 or 1 alternately (so the start distribution is known)."""

    observation_space = gym.spaces.Box(0, 2, (1,), np.int64)
    action_space = gym.spaces.Discrete(2)

    def __init__(self) -> None:
        self.count = 0

    def reset(self, *, seed=None, options=None):
        self.count += 1
        return np.array([(self.count + 1) % 2]), {}


def test_optimal_rate_is_mean_return_over_mean_length() -> None:
    model = _chain()
    np.testing.assert_array_equal(optimal_episode_lengths(model), [2.0, 1.0, 0.0])
    # Starts 0 (return 9, 2 steps) and 1 (return 10, 1 step) equally often: 9.5 / 1.5.
    assert optimal_reward_per_step(model, _Starts(), samples=10) == pytest.approx(9.5 / 1.5)


def test_blocks_world_optimal_lengths_follow_its_rewards() -> None:
    # +100 on entering the goal and -1 for every other step: an optimal episode of L steps
    # returns 101 - L, so the lengths the exact model's greedy policy takes must say the same.
    from opi_runner.envs.blocks_world import blocks_world_exact_model

    model = blocks_world_exact_model(1, 2)
    live = ~model.terminal
    np.testing.assert_array_equal(optimal_episode_lengths(model)[live], 101.0 - model.optimal_values()[live])


def _risky() -> ExactModel:
    """State 0: action 0 reaches the goal (+10) with probability 0.6 and else stays (-1);
    action 1 moves to state 1 (-1). State 1: action 0 reaches the goal (+10), action 1 stays (-1).

    By hand: V(1) = 10. From 0, action 1 is worth -1 + 10 = 9; action 0 is worth V with
    V = 0.6 * 10 + 0.4 * (-1 + V), so V = 5.6 / 0.6 = 28/3 > 9: the optimal policy takes action 0
    in both states. Its expected episode lengths are 1 / 0.6 = 5/3 from state 0 and 1 from state 1.
    """
    outcomes = [
        [[(0.6, 2, 10.0), (0.4, 0, -1.0)], [(1.0, 1, -1.0)]],
        [[(1.0, 2, 10.0)], [(1.0, 1, -1.0)]],
        None,
    ]
    return stochastic_model(np.array([[0], [1], [2]]), outcomes, 2, np.array([0, 1]))


def test_exact_stochastic_optimum_by_hand() -> None:
    model = _risky()
    np.testing.assert_array_equal(optimal_policy(model), [[1.0, 0.0], [1.0, 0.0], [0.0, 0.0]])
    np.testing.assert_allclose(optimal_episode_lengths(model), [5 / 3, 1.0, 0.0], atol=1e-6)
    # Starts 0 and 1 equally often: (28/3 + 10) / 2 over (5/3 + 1) / 2 = 58/8.
    assert optimal_reward_per_step(model, _Starts(), samples=10) == pytest.approx(58 / 8, abs=1e-6)
    # Within a 1-step limit: from 0, 0.6 * 10 - 0.4 = 5.6 in one step; from 1, 10 in one step.
    assert optimal_reward_per_step(model, _Starts(), samples=10, horizon=1) == pytest.approx(15.6 / 2)


def test_blocks_world_with_failures_takes_the_deterministic_paths_a_quarter_longer() -> None:
    """Every move fails (a no-op costing -1) with probability 0.2, so the shortest path of L moves
    takes L / 0.8 steps in expectation, and it stays optimal: an episode of N steps that reaches
    the goal returns 101 - N."""
    from opi_runner.envs.blocks_world import blocks_world_exact_model

    exact = blocks_world_exact_model(1, 2)
    noisy = blocks_world_exact_model(1, 2, failure_probability=0.2)
    np.testing.assert_array_equal(noisy.terminal, exact.terminal)
    live = ~noisy.terminal
    lengths = optimal_episode_lengths(noisy)
    np.testing.assert_allclose(lengths, optimal_episode_lengths(exact) / 0.8, atol=1e-6)
    np.testing.assert_allclose(lengths[live], 101.0 - noisy.optimal_values()[live], atol=1e-6)


def _online(run: int, curve: list[float], blocks: list[int], task=(0, 0), minimal=15, optimal=40.0):
    width = 100
    return {
        "params": {"seed": run, "env.goal_position": task[0], "env.goal_height": task[1]},
        "metrics": {"online/minimal_blocks": minimal, "online/optimal_reward_per_step": optimal},
        "history": {
            "online/reward_per_step": [((i + 1) * width, v) for i, v in enumerate(curve)],
            "online/num_blocks": [((i + 1) * 200, b) for i, b in enumerate(blocks)],
        },
    }


def test_report_averages_the_logged_curves_over_runs(tmp_path) -> None:
    runs = [
        _online(1, [0.0, 2.0, 4.0], [20], task=(1, 0), minimal=17, optimal=50.0),
        _online(0, [1.0, 1.0, 1.0], [30], optimal=40.0),
        _online(1, [0.0, 4.0, 8.0], [21], task=(1, 0), minimal=17, optimal=50.0),  # a later run of seed 1
        {"params": {"seed": 2}, "metrics": {}},  # the sweep's parent: no curve
    ]
    uri = make_store(tmp_path, "fig3-smoke", runs)
    assert fig3.main(["--scale", "smoke", "--tracking-uri", uri, "--out", str(tmp_path / "out")]) == 0
    curve = list(csv.reader(open(tmp_path / "out" / "fig3.csv")))
    assert curve == [
        ["step", "mean_reward_per_step", "std", "optimal_reward_per_step", "wolfe_reward_per_step"],
        ["100", "0.5000", "0.5000", "45.0000", "22.368"],
        ["200", "2.5000", "1.5000", "45.0000", "22.368"],
        ["300", "4.5000", "3.5000", "45.0000", "22.368"],
    ]
    blocks = list(csv.reader(open(tmp_path / "out" / "fig3_blocks.csv")))
    assert blocks[1:] == [["0", "0", "0", "200", "30", "15"], ["1", "1", "0", "200", "21", "17"]]


def test_curves_of_different_protocols_are_refused() -> None:
    a = fig3.OnlineRun(0, 0, 0, [100, 200], [1.0, 2.0], [], [], 15, 40.0)
    b = fig3.OnlineRun(1, 1, 0, [250], [1.0], [], [], 15, 40.0)
    with pytest.raises(SystemExit, match="bins differ"):
        fig3.curve([a, b])


@pytest.mark.slow
def test_experiment_fig3_is_the_online_library_run_and_the_report_reads_it(runner, tmp_path) -> None:
    """Two jobs of `+experiment=fig3` (seeds 0 and 5: tasks 0 and 5) at a toy budget: each logs
    the binned reward of exactly the steps `run_online_abstraction` takes for that seed and
    task, and the report's curve is their mean."""
    from opi_runner.classifiers import DecisionTreeBlockClassifier
    from opi_runner.online import run_online_abstraction
    from opi_runner.opi import OPIConfig

    budget = ["online.total_steps=1200", "online.rebuild_every=400", "online.bin_steps=300"]
    runner("-m", "+experiment=fig3", "seed=0,5", "pictures=false", "tracking.experiment=fig3-toy", *budget)
    expected = []
    for seed, (position, height) in ((0, (0, 0)), (5, (1, 1))):
        env = gym.make("opi/BlocksWorld-v0", goal_position=position, goal_height=height).unwrapped
        online = run_online_abstraction(
            env,
            lambda: DecisionTreeBlockClassifier(16, observation_space=env.observation_space),
            OPIConfig(ta=0, tc=0.0, max_blocks=100, projection_batch_size=4096),
            total_steps=1200,
            rebuild_every=400,
            seed=seed,
            deterministic=True,  # the stage knows from the exact model
        )
        expected.append((online.rewards.reshape(4, 300).mean(axis=1), online.rebuild_steps, online.num_blocks))
    out = tmp_path / "report"
    assert fig3.main(["--experiment", "fig3-toy", "--tracking-uri", runner.uri, "--out", str(out)]) == 0
    logged = fig3.online_runs(finished_runs(runner.uri, "fig3-toy", fig3.HISTORY))
    assert [(r.run, r.goal_position, r.goal_height) for r in logged] == [(0, 0, 0), (5, 1, 1)]
    for run, (bins, steps, blocks) in zip(logged, expected):
        np.testing.assert_array_equal(run.reward_per_step, bins)
        assert (run.rebuild_steps, run.num_blocks) == (steps, blocks)
    rows = list(csv.DictReader(open(out / "fig3.csv")))
    assert [r["mean_reward_per_step"] for r in rows] == [f"{m:.4f}" for m in np.mean([e[0] for e in expected], 0)]
    cached = [json.loads(p.read_text()) for p in Path(tmp_path / "cache").glob("online-*/rebuilds.json")]
    assert sorted(c["num_blocks"] for c in cached) == sorted(e[2] for e in expected)


def test_report_draws_one_curve_per_split_rule(tmp_path) -> None:
    """Wolfe's setting (`--name fig3_wolfe`): the runs of both split rules in one experiment give
    one curve each, the split test first, and the files are named after the figure."""
    runs = []
    for split, curve in (("exact", [1.0, 3.0]), ("test", [2.0, 6.0])):
        for seed, scale in ((0, 1.0), (1, 2.0)):
            run = _online(seed, [v * scale for v in curve], [60], minimal=62, optimal=42.0)
            run["params"].update({"thresholds.split": split, "env.kwargs.failure_probability": 0.2})
            runs.append(run)
    uri = make_store(tmp_path, "fig3_wolfe-smoke", runs)
    out = tmp_path / "out"
    assert fig3.main(["--scale", "smoke", "--name", "fig3_wolfe", "--tracking-uri", uri, "--out", str(out)]) == 0
    rows = list(csv.reader(open(out / "fig3_wolfe.csv")))
    assert rows[0][:3] == ["split", "step", "mean_reward_per_step"]
    assert [r[:3] for r in rows[1:]] == [
        ["test", "100", "3.0000"],
        ["test", "200", "9.0000"],
        ["exact", "100", "1.5000"],
        ["exact", "200", "4.5000"],
    ]
    assert (out / "fig3_wolfe.png").is_file() and not (out / "fig3.csv").exists()
    blocks = list(csv.reader(open(out / "fig3_wolfe_blocks.csv")))
    assert [r[0] for r in blocks[1:]] == ["exact", "exact", "test", "test"]


def test_online_stage_on_a_tiny_stochastic_blocks_world(tmp_path) -> None:
    """`+experiment=fig3_wolfe` on a 2-block, 3-position world whose moves fail with probability
    0.2: the stage keeps every transition (the env's exact model is stochastic), runs OPI with
    the split test, and after two rebuilds the agent earns close to the exact optimal reward per
    step of the stochastic task, which the stage reports."""
    from hydra import compose, initialize_config_dir

    from opi_runner.classifiers import DecisionTreeBlockClassifier
    from opi_runner.envs.blocks_world import BlocksWorldEnv
    from opi_runner.online import run_online_abstraction
    from opi_runner.opi import OPIConfig
    from opi_runner.pipeline.cache import StageCache
    from opi_runner.pipeline.checks import load_config
    from opi_runner.pipeline.stages.online import online_stage

    world = {"goal_position": 1, "goal_height": 0, "num_blocks": 2, "num_positions": 3, "failure_probability": 0.2}
    overrides = [
        "+experiment=fig3_wolfe",
        "seed=1",  # task 1: goal position 1, height 0
        "env.kwargs.num_blocks=2",
        "env.kwargs.num_positions=3",
        "online.total_steps=3000",
        "online.rebuild_every=1000",
        "online.bin_steps=500",
        f"cache_dir={tmp_path}",
    ]
    with initialize_config_dir(config_dir=str(Path(__file__).resolve().parents[2] / "conf"), version_base="1.3"):
        cfg = load_config(compose(config_name="config", overrides=overrides))
    assert cfg.thresholds.split == "test" and cfg.env.kwargs["failure_probability"] == 0.2
    result = online_stage(cfg, StageCache(tmp_path))
    rewards = np.load(result.path / "rewards.npy")
    env = BlocksWorldEnv(**world)
    model = env.exact_model()
    optimal = optimal_reward_per_step(model, BlocksWorldEnv(**world), horizon=env.max_steps)
    assert result.metrics["online/optimal_reward_per_step"] == pytest.approx(optimal)
    assert rewards[2000:].mean() >= 0.9 * optimal
    # The same steps as the library's run on every transition (not one per pair).
    direct = run_online_abstraction(
        env,
        lambda: DecisionTreeBlockClassifier(9, observation_space=env.observation_space),
        OPIConfig(ta=0, tc=0.0, max_blocks=100, projection_batch_size=4096, split="test"),
        total_steps=3000,
        rebuild_every=1000,
        seed=1,
    )
    np.testing.assert_array_equal(rewards, direct.rewards)


def test_only_a_deterministic_run_refuses_a_block_size_threshold() -> None:
    env = gym.make("opi/BlocksWorld-v0").unwrapped
    config = OPIConfig(ta=5, max_blocks=100, split="test")
    with pytest.raises(ValueError, match="ta must be 0"):
        run_online_abstraction(env, _tree(env), config, total_steps=10, deterministic=True)
    assert len(run_online_abstraction(env, _tree(env), config, total_steps=10).rewards) == 10


def _tree(env):
    from opi_runner.classifiers import DecisionTreeBlockClassifier

    return lambda: DecisionTreeBlockClassifier(int(env.action_space.n), observation_space=env.observation_space)
