"""The continuous pucks world: every rule of SPEC 1.1 on hand-built configurations."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import opi_runner  # noqa: F401  (registers the opi/ ids)
from opi_runner.envs import ENV_SPECS
from opi_runner.envs.pucks_world import (
    DO_NOTHING,
    GOAL_REWARD,
    LABEL_NAMES,
    PICK_GROUND,
    PICK_TOP,
    PLACE_COMPLETING_TWO_STACKS,
    PLACE_GROUND,
    PLACE_STACK,
    PucksLayout,
    PucksWorldEnv,
    default_link_slack,
    default_radius_range,
    label_names,
)

PUCKS_IDS = [env_id for env_id, (entry, _) in ENV_SPECS.items() if entry.endswith("pucks_world:PucksWorldEnv")]


def make(task: str = "stack", num_pucks: int = 2, **kwargs) -> PucksWorldEnv:
    env = PucksWorldEnv(task=task, num_pucks=num_pucks, **kwargs)
    env.reset(seed=0)
    return env


def act(env: PucksWorldEnv, y: int, x: int) -> int:
    return y * env.size + x


def label(env: PucksWorldEnv, name: str) -> int:
    return env.label_names.index(name)


# ---------------------------------------------------------------- construction and spaces


def test_spaces_follow_the_size():
    env = make()
    assert env.size == 112
    assert env.action_space.n == 112 * 112
    assert env.observation_space["image"].shape == (1, 112, 112)
    assert env.observation_space["image"].dtype == np.float32
    assert env.observation_space["hand"].n == 2
    assert env.radius_range == (7, 11) and env.link_slack == 8.0
    small = make(num_cells=2)
    assert small.size == 56 and small.action_space.n == 56 * 56
    assert small.radius_range == default_radius_range(56) == (4, 6)
    assert small.link_slack == default_link_slack(56) == 4.0
    obs, _ = small.reset(seed=1)
    assert small.observation_space.contains(obs)


@pytest.mark.parametrize(
    ("kwargs", "param"),
    [
        ({"task": "tower"}, "task"),
        ({"num_pucks": 0}, "num_pucks"),
        ({"num_pucks": 17}, "num_pucks"),  # > num_cells**2
        ({"num_pucks": 5, "num_cells": 2}, "num_pucks"),
        ({"task": "two_stacks", "num_pucks": 3}, "num_pucks"),
        ({"task": "stairs", "num_pucks": 4}, "num_pucks"),
        ({"task": "stack", "num_pucks": 2, "goal_size": 3}, "goal_size"),
        ({"task": "component", "num_pucks": 3, "goal_size": 1}, "goal_size"),
        ({"task": "two_stacks", "num_pucks": 4, "goal_size": 2}, "goal_size"),
        ({"radius_range": (7, 15)}, "radius_range"),  # 2 * 15 > 28: larger than a cell
        ({"radius_range": (9, 7)}, "radius_range"),
        ({"radius_range": (0, 5)}, "radius_range"),
        ({"radius_range": (7.5, 9)}, "radius_range"),
        ({"num_cells": 8}, "radius_range"),  # default radii scale with size 224 to (14, 22): > a cell
        ({"num_cells": 0}, "num_cells"),
        ({"cell_size": 0}, "cell_size"),
        ({"height_noise": -0.1}, "height_noise"),
        ({"height_noise": float("nan")}, "height_noise"),
        ({"link_slack": -1.0}, "link_slack"),
        ({"max_steps": 0}, "max_steps"),
        ({"render_mode": "human"}, "render_mode"),
    ],
)
def test_bad_parameters_raise_naming_the_parameter(kwargs, param):
    with pytest.raises(ValueError, match=f"^{param}"):
        PucksWorldEnv(**kwargs)


@pytest.mark.parametrize(
    ("stacks", "held", "needle"),
    [
        ([[(50, 50, 10)]], None, "num_pucks"),  # one puck for a two-puck world
        ([[(5, 50, 10)], [(80, 80, 10)]], None, "inside"),  # out of the image
        ([[(50, 50, 10)], [(50, 69, 10)]], None, "touch"),  # ground pucks overlap
        ([[(50, 50, 10), (50, 61, 10)]], None, "unstable"),  # centre outside the bottom
        ([[(50, 50, 10)]], 20, "radius"),  # held puck larger than a cell allows
    ],
)
def test_bad_layouts_raise(stacks, held, needle):
    env = make()
    with pytest.raises(ValueError, match=needle):
        env.set_layout(stacks, held=held)


def test_layout_round_trip_and_reset_option():
    env = make(num_pucks=3, task="stack")
    stacks = [[(50, 50, 10), (52, 55, 9)], [(90, 20, 8)]]
    obs = env.set_layout(stacks)
    layout = env.get_layout()
    assert layout == PucksLayout(((((50, 50, 10), (52, 55, 9)), ((90, 20, 8),))), None)
    assert layout.heights == (2, 1)
    other = make(num_pucks=3, task="stack")
    obs2, info = other.reset(seed=3, options={"layout": layout})
    np.testing.assert_array_equal(obs["image"], obs2["image"])
    assert other.elapsed_steps == 0 and info["action_label"] == -1
    with pytest.raises(ValueError, match="goal"):
        other.reset(options={"layout": PucksLayout((((50, 50, 10), (52, 55, 9), (51, 52, 8)),))})


# ---------------------------------------------------------------- observation


def test_depth_is_layer_plus_one_and_held_puck_not_drawn():
    env = make(num_pucks=4, task="stack", goal_size=4)
    obs = env.set_layout([[(50, 50, 10), (50, 56, 10), (50, 58, 8)], [(90, 90, 9)]])
    image = obs["image"][0]
    assert obs["hand"] == 0
    assert image[50, 41] == 1.0  # inside the bottom only
    assert image[50, 48] == 2.0  # inside bottom and second, 10 from the top (radius 8)
    assert image[58, 56] == 2.0  # inside the second only (8 < 10; 68 >= 8^2 from the top)
    assert image[50, 58] == 3.0  # the top
    assert image[90, 90] == 1.0 and image[90, 98] == 1.0 and image[90, 99] == 0.0  # d^2 < r^2
    assert image[5, 5] == 0.0
    assert image.max() == 3.0
    assert set(np.unique(image)) == {0.0, 1.0, 2.0, 3.0}
    # the ground puck covers exactly its footprint
    yy, xx = np.mgrid[:112, :112]
    footprint = (yy - 90) ** 2 + (xx - 90) ** 2 < 81
    assert np.all(image[footprint] == 1.0)
    # pick it: its pixels vanish and the hand shows 1
    before = obs["image"].copy()
    obs, reward, terminated, truncated, info = env.step(act(env, 90, 90))
    assert info["action_succeeded"] and obs["hand"] == 1
    assert np.all(obs["image"][0][footprint] == 0.0)
    assert np.all(obs["image"][0][~footprint] == before[0][~footprint])


def expected_depth(env: PucksWorldEnv) -> np.ndarray:
    """Depth drawn from scratch: max(layer + 1) over the pucks covering each pixel."""
    yy, xx = np.mgrid[: env.size, : env.size]
    expected = np.zeros((env.size, env.size), np.float32)
    for stack in env.get_layout().stacks:
        for layer, (y, x, r) in enumerate(stack):
            inside = (yy - y) ** 2 + (xx - x) ** 2 < r * r
            expected[inside] = np.maximum(expected[inside], layer + 1)
    return expected


def test_placing_under_an_overhang_keeps_the_higher_puck_visible():
    env = make(num_pucks=5, task="stack", goal_size=4)
    env.set_layout([[(50, 50, 10), (50, 55, 10), (50, 59, 10)], [(50, 75, 8)]], held=8)
    obs, *_, info = env.step(act(env, 50, 73))  # onto the ground puck, under the 3-stack's top
    assert info["action_succeeded"] and env.get_layout().heights == (3, 2)
    assert obs["image"][0, 50, 67] == 3.0 and obs["image"][0, 50, 70] == 2.0
    np.testing.assert_array_equal(obs["image"][0], expected_depth(env))


def test_picking_redraws_a_neighbour_reaching_into_the_box_corner():
    env = make()
    env.set_layout([[(50, 50, 10)], [(68, 59, 10)]])  # the neighbour's first row is the box's last
    obs, *_, info = env.step(act(env, 50, 50))
    assert info["action_succeeded"]
    assert obs["image"][0, 59, 57] == 1.0
    np.testing.assert_array_equal(obs["image"][0], expected_depth(env))


@pytest.mark.parametrize(("task", "num_pucks"), [("stack", 3), ("two_stacks", 4)])
def test_incremental_drawing_matches_the_layout(task, num_pucks):
    """Depth after every succeeding action equals the depth drawn from scratch."""
    env = PucksWorldEnv(task=task, num_pucks=num_pucks, num_cells=2)  # small world: many overlaps
    rng = np.random.default_rng(3)
    obs, _ = env.reset(seed=3)
    for _ in range(150):
        np.testing.assert_array_equal(obs["image"][0], expected_depth(env))
        assert obs["hand"] == (env.get_layout().held is not None)
        obs, _, terminated, truncated, _ = env.step(int(rng.choice(np.flatnonzero(env.successful_action_mask()))))
        if terminated or truncated:
            obs, _ = env.reset()


def test_earlier_observations_are_not_mutated():
    env = make()
    env.set_layout([[(50, 50, 10)], [(90, 90, 9)]])
    obs0, _ = env.reset(options={"layout": env.get_layout()})
    snapshot = obs0["image"].copy()
    obs1, *_ = env.step(act(env, 5, 5))  # rejected
    obs2, *_ = env.step(act(env, 50, 50))  # pick
    assert obs1["image"] is not obs0["image"] and obs2["image"] is not obs1["image"]
    np.testing.assert_array_equal(obs0["image"], snapshot)
    np.testing.assert_array_equal(obs1["image"], snapshot)
    assert not np.array_equal(obs2["image"], snapshot)


def test_height_noise_only_on_puck_pixels_and_fresh_each_step():
    env = make(height_noise=0.05)
    obs = env.set_layout([[(50, 50, 10)], [(90, 90, 9)]])
    clean = make()
    clean_image = clean.set_layout([[(50, 50, 10)], [(90, 90, 9)]])["image"]
    pucks = clean_image > 0
    assert np.all(obs["image"][~pucks] == 0.0)
    diff = obs["image"][pucks] - clean_image[pucks]
    assert 0.03 < diff.std() < 0.07
    obs2, *_ = env.step(act(env, 5, 5))  # rejected: same state, new noise
    assert not np.array_equal(obs2["image"], obs["image"])
    assert env.observation_space.contains(obs2)


# ---------------------------------------------------------------- picking


def test_pick_inside_and_outside_the_top_puck():
    env = make()
    env.set_layout([[(50, 50, 10)], [(90, 90, 9)]])
    _, reward, terminated, _, info = env.step(act(env, 50, 60))  # distance 10: outside (d^2 < r^2)
    assert not info["action_succeeded"] and env.get_layout().held is None and reward == 0.0
    assert info["action_label"] == label(env, DO_NOTHING)
    _, reward, terminated, _, info = env.step(act(env, 50, 59))  # distance 9: inside
    assert info["action_succeeded"] and not terminated and reward == 0.0
    assert info["action_label"] == label(env, PICK_GROUND)
    assert env.get_layout() == PucksLayout((((90, 90, 9),),), held=10)


def test_pick_of_a_covered_lower_puck_is_rejected():
    env = make(num_pucks=3, task="stack")
    env.set_layout([[(50, 50, 10), (50, 56, 10)], [(90, 90, 9)]])
    _, _, _, _, info = env.step(act(env, 50, 41))  # shows the bottom puck: not a top
    assert not info["action_succeeded"]
    assert env.get_layout().heights == (2, 1)
    _, _, _, _, info = env.step(act(env, 50, 62))  # inside the top puck
    assert info["action_succeeded"] and info["action_label"] == label(env, PICK_TOP.format(k=2))
    assert env.get_layout() == PucksLayout((((50, 50, 10),), ((90, 90, 9),)), held=10)


# ---------------------------------------------------------------- placing


def test_place_on_the_ground_inside_and_outside_the_image():
    env = make()
    for y, x, ok in [(8, 50, False), (9, 50, True), (103, 60, False), (102, 60, True), (30, 103, False)]:
        env.set_layout([[(50, 50, 10)]], held=10)
        _, _, _, _, info = env.step(act(env, y, x))
        assert info["action_succeeded"] == ok, (y, x)
        if ok:
            assert info["action_label"] == label(env, PLACE_GROUND)
            assert env.get_layout() == PucksLayout((((50, 50, 10),), ((y, x, 10),)), None)


def test_place_on_the_ground_touching_a_puck_is_rejected():
    env = make(num_pucks=3, task="stack")
    for x, ok in [(67, False), (68, True)]:  # centre distance r1 + r2 = 18 does not touch
        env.set_layout([[(50, 50, 10)], [(90, 20, 9)]], held=8)
        _, _, _, _, info = env.step(act(env, 50, x))
        assert info["action_succeeded"] == ok
    # an overhanging upper puck counts as well: 17 from the top, 26 from its bottom
    for x, ok in [(76, False), (77, True)]:
        env.set_layout([[(50, 50, 10), (50, 59, 10)]], held=8)
        _, _, _, _, info = env.step(act(env, 50, x))
        assert info["action_succeeded"] == ok


def test_stable_and_unstable_stacking():
    env = make(num_pucks=4, task="stack", goal_size=3)
    cases = [
        ((50, 55), True),  # inside the top (4) and the bottom (5)
        ((50, 62), False),  # inside the top (3), outside the bottom (12): unstable
        ((50, 45), False),  # inside the bottom only: the pixel shows the bottom, not a top
    ]
    for (y, x), ok in cases:
        env.set_layout([[(50, 50, 10), (50, 59, 10)], [(95, 95, 9)]], held=9)
        _, reward, terminated, _, info = env.step(act(env, y, x))
        assert info["action_succeeded"] == ok, (y, x)
        assert terminated == ok and reward == (GOAL_REWARD if ok else 0.0)
        if ok:
            assert env.get_layout().heights == (3, 1)
            assert info["action_label"] == label(env, PLACE_STACK.format(k=2))


def test_stack_placement_must_stay_inside_the_image():
    env = make()
    for y, ok in [(8, False), (9, True)]:
        env.set_layout([[(9, 50, 10)]], held=10)
        _, _, terminated, _, info = env.step(act(env, y, 50))
        assert info["action_succeeded"] == ok and terminated == ok


# ---------------------------------------------------------------- goals, rewards, episodes


def test_stack_two_goal_reward_and_termination():
    env = make()
    env.set_layout([[(50, 50, 10)]], held=9)
    _, reward, terminated, truncated, info = env.step(act(env, 50, 53))
    assert (reward, terminated, truncated) == (GOAL_REWARD, True, False)
    assert info["action_label"] == label(env, PLACE_STACK.format(k=1))
    assert env.goal_holds()


def test_stack_three_needs_height_three():
    env = make(num_pucks=3, task="stack")
    env.set_layout([[(50, 50, 10)], [(90, 90, 10)]], held=9)
    _, reward, terminated, _, _ = env.step(act(env, 52, 50))
    assert (reward, terminated) == (0.0, False) and env.get_layout().heights == (2, 1)
    env.step(act(env, 90, 90))  # pick the other ground puck
    _, reward, terminated, _, _ = env.step(act(env, 51, 51))
    assert (reward, terminated) == (GOAL_REWARD, True)


def test_two_stacks_goal():
    env = make(task="two_stacks", num_pucks=4)
    env.set_layout([[(30, 30, 10), (32, 32, 9)], [(80, 80, 10)]], held=8)
    _, reward, terminated, _, info = env.step(act(env, 80, 82))
    assert (reward, terminated) == (GOAL_REWARD, True)
    assert info["action_label"] == label(env, PLACE_COMPLETING_TWO_STACKS)
    env.set_layout([[(30, 30, 10)], [(80, 80, 10)], [(30, 80, 9)]], held=8)
    _, reward, terminated, _, info = env.step(act(env, 80, 82))
    assert (reward, terminated) == (0.0, False)
    assert info["action_label"] == label(env, PLACE_STACK.format(k=1))
    env.set_layout([[(30, 30, 10), (32, 32, 9)], [(80, 80, 10)]], held=8)
    _, reward, terminated, _, _ = env.step(act(env, 31, 31))  # three and one
    assert (reward, terminated) == (0.0, False)
    env.set_layout([[(30, 30, 10), (32, 32, 9)], [(80, 80, 10), (80, 81, 8)]])
    assert env.goal_holds()
    env.set_layout([[(30, 30, 10), (32, 32, 9), (31, 31, 8)], [(80, 80, 10)]])
    assert not env.goal_holds()


def test_component_goal_at_the_link_distance_boundary():
    env = make(task="component", num_pucks=3)  # link: d <= r1 + r2 + 8 = 28 for radii 10
    env.set_layout([[(50, 20, 10)], [(50, 48, 10)], [(50, 76, 10)]])
    assert env.goal_holds()
    env.set_layout([[(50, 20, 10)], [(50, 48, 10)], [(50, 77, 10)]])
    assert not env.goal_holds()
    env.set_layout([[(50, 20, 10)], [(50, 48, 10)], [(90, 90, 10)]])
    assert not env.goal_holds()
    # a stacked puck is not on the ground
    env.set_layout([[(50, 20, 10)], [(50, 48, 10), (50, 50, 10)]])
    assert not env.goal_holds()
    # diagonal: 20^2 + 20^2 = 800 > 28^2 = 784 (no link), 20^2 + 19^2 = 761 <= 784 (link)
    env.set_layout([[(50, 50, 10)], [(70, 70, 10)], [(30, 30, 10)]])
    assert not env.goal_holds()
    env.set_layout([[(50, 50, 10)], [(70, 69, 10)], [(30, 31, 10)]])
    assert env.goal_holds()
    # reaching it by placing
    env.set_layout([[(50, 20, 10)], [(50, 48, 10)]], held=10)
    _, reward, terminated, _, info = env.step(act(env, 50, 77))
    assert (reward, terminated) == (0.0, False) and info["action_label"] == -1
    env.set_layout([[(50, 20, 10)], [(50, 48, 10)]], held=10)
    _, reward, terminated, _, _ = env.step(act(env, 50, 76))
    assert (reward, terminated) == (GOAL_REWARD, True)


def test_component_link_slack_scales_and_is_configurable():
    env = make(task="component", num_pucks=2, link_slack=0.0)
    env.set_layout([[(50, 20, 10)], [(50, 40, 10)]])  # touching at the boundary d = r1 + r2
    assert env.goal_holds()
    env.set_layout([[(50, 20, 10)], [(50, 41, 10)]])
    assert not env.goal_holds()


def test_stairs_goal():
    env = make(task="stairs", num_pucks=3)  # top r 9, third r 10: d <= 27
    env.set_layout([[(50, 50, 10), (50, 53, 9)], [(50, 80, 10)]])
    assert env.goal_holds()
    env.set_layout([[(50, 50, 10), (50, 52, 9)], [(50, 80, 10)]])  # 28 from the top
    assert not env.goal_holds()
    env.set_layout([[(50, 50, 10), (50, 53, 9), (50, 54, 8)]])
    assert not env.goal_holds()
    env.set_layout([[(50, 50, 10)], [(50, 71, 9)], [(50, 80 + 12, 10)]])
    assert not env.goal_holds()  # all on the ground
    env.set_layout([[(50, 50, 10)], [(50, 80, 10)]], held=9)
    _, reward, terminated, _, info = env.step(act(env, 50, 53))
    assert (reward, terminated) == (GOAL_REWARD, True) and info["action_label"] == -1
    for x, goal in [(79, False), (78, True)]:  # the third puck 26 / 25 from the top (9 + 8 + 8)
        env.set_layout([[(50, 50, 10), (50, 53, 9), (50, 54, 8)]])
        _, reward, terminated, _, _ = env.step(act(env, 50, 54))  # the 3-stack's top into the hand
        assert (reward, terminated) == (0.0, False)
        _, reward, terminated, _, info = env.step(act(env, 50, x))
        assert info["action_succeeded"] and (reward, terminated) == ((GOAL_REWARD, True) if goal else (0.0, False))


def test_truncation_after_max_steps():
    env = make()
    env.reset(seed=0, options={"layout": PucksLayout((((50, 50, 10),), ((90, 90, 9),)))})
    for t in range(1, 21):
        _, reward, terminated, truncated, info = env.step(act(env, 2, 2))  # rejected every time
        assert not info["action_succeeded"] and reward == 0.0 and not terminated
        assert truncated == (t == 20), t
    short = make(max_steps=3)
    flags = [short.step(act(short, 0, 0))[3] for _ in range(3)]
    assert flags == [False, False, True]


def test_a_start_satisfying_the_goal_is_redrawn(monkeypatch):
    env = PucksWorldEnv(task="component", num_pucks=3)
    goal = PucksLayout((((50, 20, 10),), ((50, 48, 10),), ((50, 76, 10),)))
    original = env._sample_start
    calls = []

    def first_a_goal():
        calls.append(1)
        if len(calls) == 1:
            env._load_layout(goal)
        else:
            original()

    monkeypatch.setattr(env, "_sample_start", first_a_goal)
    env.reset(seed=0)
    assert len(calls) == 2 and env.get_layout() != goal and not env.goal_holds()


def test_random_starts_never_satisfy_the_goal():
    # A small world with a wide link: many raw starts are components, none is returned.
    env = PucksWorldEnv(task="component", num_pucks=2, num_cells=2, link_slack=6.0)
    draws = 0
    original = env._sample_start

    def counting():
        nonlocal draws
        draws += 1
        original()

    env._sample_start = counting
    for seed in range(300):
        env.reset(seed=seed)
        assert not env.goal_holds()
        layout = env.get_layout()
        assert layout.heights == (1, 1) and layout.held is None
        (a,), (b,) = layout.stacks
        assert (a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2 >= (a[2] + b[2]) ** 2  # not touching
        for y, x, r in (a, b):
            assert env.radius_range[0] <= r <= env.radius_range[1]
            assert r - 1 <= y <= env.size - r and r - 1 <= x <= env.size - r
    assert draws > 330  # some goal starts were drawn and redrawn


def test_crowded_world_start_fits_one_puck_per_cell():
    env = PucksWorldEnv(task="stack", num_pucks=4, num_cells=2, radius_range=(14, 14))
    for seed in range(5):
        env.reset(seed=seed)
        layout = env.get_layout()
        assert layout.heights == (1, 1, 1, 1)
        env.set_layout(layout.stacks)  # validates bounds and non-touching


# ---------------------------------------------------------------- ground truth


def test_label_names():
    assert LABEL_NAMES[("stack", 2)] == (DO_NOTHING, PICK_GROUND, PLACE_GROUND, PLACE_STACK.format(k=1))
    assert LABEL_NAMES[("stack", 3)] == (
        DO_NOTHING,
        PICK_GROUND,
        PICK_TOP.format(k=2),
        PLACE_GROUND,
        PLACE_STACK.format(k=1),
        PLACE_STACK.format(k=2),
    )
    names = label_names("two_stacks", 4)
    assert PICK_TOP.format(k=4) in names and PLACE_STACK.format(k=3) in names
    assert PLACE_STACK.format(k=4) not in names and names[-1] == PLACE_COMPLETING_TWO_STACKS
    for task in ("component", "stairs"):
        with pytest.raises(NotImplementedError, match="continuous"):
            label_names(task, 3)
        with pytest.raises(NotImplementedError):
            make(task=task, num_pucks=3).label_all_actions()


def test_labels_of_a_hand_built_stack3_state():
    env = make(num_pucks=3, task="stack")
    env.set_layout([[(50, 50, 10), (50, 56, 10)], [(90, 90, 9)]])
    labels = env.label_all_actions()
    assert labels.shape == (env.size**2,) and labels.dtype == np.int64
    grid = labels.reshape(env.size, env.size)
    assert grid[50, 60] == label(env, PICK_TOP.format(k=2))
    assert grid[50, 41] == label(env, DO_NOTHING)  # covered lower puck
    assert grid[90, 90] == label(env, PICK_GROUND)
    assert grid[5, 5] == label(env, DO_NOTHING)
    yy, xx = np.mgrid[: env.size, : env.size]
    assert np.array_equal(grid == label(env, PICK_GROUND), (yy - 90) ** 2 + (xx - 90) ** 2 < 81)
    assert np.array_equal(grid == label(env, PICK_TOP.format(k=2)), (yy - 50) ** 2 + (xx - 56) ** 2 < 100)

    env = make(num_pucks=4, task="stack", goal_size=3)  # same labels as stack 3, one more puck
    env.set_layout([[(50, 50, 10), (50, 56, 10)], [(90, 90, 9)]], held=8)
    grid = env.label_all_actions().reshape(env.size, env.size)
    assert grid[50, 52] == label(env, PLACE_STACK.format(k=2))  # inside top and bottom
    assert grid[50, 62] == label(env, DO_NOTHING)  # inside the top only
    assert grid[90, 92] == label(env, PLACE_STACK.format(k=1))
    assert grid[20, 100] == label(env, PLACE_GROUND)
    assert grid[90, 90 - 9 - 8 + 1] == label(env, DO_NOTHING)  # would touch
    assert grid[90, 90 - 9 - 8] == label(env, PLACE_GROUND)
    assert grid[0, 0] == label(env, DO_NOTHING)  # outside the image
    # exactly the in-bounds stable pixels of the 2-stack
    stable = ((yy - 50) ** 2 + (xx - 56) ** 2 < 100) & ((yy - 50) ** 2 + (xx - 50) ** 2 < 100)
    assert np.array_equal(grid == label(env, PLACE_STACK.format(k=2)), stable)


def test_labels_of_two_stacks_distinguish_the_completing_placement():
    env = make(task="two_stacks", num_pucks=4)
    env.set_layout([[(30, 30, 10), (32, 32, 9)], [(80, 80, 10)]], held=8)
    grid = env.label_all_actions().reshape(env.size, env.size)
    assert grid[80, 80] == label(env, PLACE_COMPLETING_TWO_STACKS)
    assert grid[31, 31] == label(env, PLACE_STACK.format(k=2))
    env.set_layout([[(30, 30, 10)], [(80, 80, 10)], [(30, 80, 9)]], held=8)
    grid = env.label_all_actions().reshape(env.size, env.size)
    assert grid[80, 80] == label(env, PLACE_STACK.format(k=1))
    assert not np.any(grid == label(env, PLACE_COMPLETING_TWO_STACKS))
    env.set_layout([[(30, 30, 10), (32, 32, 9), (31, 31, 8), (30, 31, 7)]])
    grid = env.label_all_actions().reshape(env.size, env.size)
    assert grid[30, 31] == label(env, PICK_TOP.format(k=4))


def test_goal_states_have_no_labels():
    env = make()
    env.set_layout([[(50, 50, 10), (50, 52, 9)]])
    assert np.all(env.label_all_actions() == -1)


def _successful_rollout_states(env: PucksWorldEnv, rng: np.random.Generator, count: int):
    """Layouts reached by a policy of succeeding actions (goal states excluded)."""
    states = []
    env.reset(seed=int(rng.integers(1 << 30)))
    while len(states) < count:
        mask = env.successful_action_mask()
        _, _, terminated, truncated, info = env.step(int(rng.choice(np.flatnonzero(mask))))
        assert info["action_succeeded"]
        if terminated or truncated:
            env.reset(seed=int(rng.integers(1 << 30)))
        states.append(env.get_layout())
    return states


@pytest.mark.parametrize(
    ("task", "num_pucks"), [("stack", 2), ("stack", 3), ("two_stacks", 4), ("component", 3), ("stairs", 3)]
)
def test_vectorised_maps_agree_with_step(task, num_pucks):
    """label_all_actions / successful_action_mask versus actually taking the action."""
    env = make(task=task, num_pucks=num_pucks)
    rng = np.random.default_rng(7)
    labelled = env.label_names is not None
    for layout in _successful_rollout_states(env, rng, 12):
        env.set_layout(layout.stacks, layout.held)
        if env.goal_holds():
            continue
        mask = env.successful_action_mask()
        labels = env.label_all_actions() if labelled else None
        if labelled:
            np.testing.assert_array_equal(mask, labels != label(env, DO_NOTHING))
            assert np.all(labels >= 0)
        succeed = np.flatnonzero(mask)
        probe = np.concatenate([rng.choice(succeed, 15), rng.integers(0, env.size**2, 25)])
        for a in probe:
            env.set_layout(layout.stacks, layout.held)
            _, _, _, _, info = env.step(int(a))
            assert info["action_succeeded"] == mask[a]
            assert info["action_label"] == (labels[a] if labelled else -1)
            assert (env.get_layout() != layout) == mask[a]


# ---------------------------------------------------------------- Gymnasium conformance


@pytest.mark.parametrize("env_id", PUCKS_IDS)
def test_check_env_on_every_pucks_id(env_id):
    env = gym.make(env_id, render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped, skip_render_check=False)
    env.close()


@pytest.mark.parametrize("env_id", ["opi/PucksStack3-v0", "opi/PucksStairs3-v0"])
@pytest.mark.parametrize("noise", [0.0, 0.05])
def test_same_seed_same_rollout(env_id, noise):
    def rollout(seed: int) -> list:
        env = gym.make(env_id, height_noise=noise)
        rng = np.random.default_rng(11)
        obs, _ = env.reset(seed=seed)
        out = [obs["image"]]
        for _ in range(120):
            unwrapped = env.unwrapped
            if rng.random() < 0.5:
                a = int(rng.choice(np.flatnonzero(unwrapped.successful_action_mask())))
            else:
                a = int(rng.integers(env.action_space.n))
            obs, reward, terminated, truncated, _ = env.step(a)
            out += [obs["image"], obs["hand"], reward]
            if terminated or truncated:
                obs, _ = env.reset()
                out.append(obs["image"])
        return out

    first, second, other = rollout(5), rollout(5), rollout(6)
    assert len(first) == len(second)
    assert all(np.array_equal(a, b) for a, b in zip(first, second))
    assert not np.array_equal(first[0], other[0])


def test_registered_ids_make_the_right_tasks():
    expected = {
        "opi/PucksWorld-v0": ("stack", 2),
        "opi/PucksStack2-v0": ("stack", 2),
        "opi/PucksStack3-v0": ("stack", 3),
        "opi/PucksTwoStacks-v0": ("two_stacks", 4),
        "opi/PucksComponent3-v0": ("component", 3),
        "opi/PucksStairs3-v0": ("stairs", 3),
    }
    assert set(PUCKS_IDS) == set(expected)
    for env_id, (task, n) in expected.items():
        env = gym.make(env_id).unwrapped
        assert (env.task, env.num_pucks, env.goal_size, env.max_steps) == (task, n, n, 20)


def test_render_shows_hand_and_heights():
    env = make(num_pucks=3, task="stack", render_mode="rgb_array")
    env.set_layout([[(50, 50, 10), (50, 56, 10)], [(90, 90, 9)]])
    empty = env.render()
    assert empty.dtype == np.uint8 and empty.ndim == 3 and empty.shape[2] == 3
    assert empty.shape[0] >= 4 * env.size
    env.step(act(env, 90, 90))
    holding = env.render()
    assert holding.shape == empty.shape and not np.array_equal(holding, empty)
    # the side panel (right of the world) changes with the hand
    side = empty.shape[0]
    assert not np.array_equal(empty[:, side:], holding[:, side:])
    assert make().render() is None


def test_every_step_reports_the_new_layout():
    env = make(num_pucks=3, task="stack")
    _, info = env.reset(seed=3)
    np.testing.assert_array_equal(info["layout"], env.layout_rows())
    assert info["layout"].shape == (3, 5) and info["layout"].dtype == np.int16
    env.set_layout([[(50, 50, 10), (50, 56, 10)], [(90, 90, 9)]])
    rows = env.layout_rows()
    # (stack, level, y, x, radius) per puck, stacks and levels as get_layout orders them.
    assert sorted(map(tuple, rows.tolist())) == [(0, 0, 50, 50, 10), (0, 1, 50, 56, 10), (1, 0, 90, 90, 9)]
    _, _, _, _, info = env.step(90 * env.size + 90)  # pick the ground puck
    assert sorted(map(tuple, info["layout"].tolist())) == [(-1, -1, -1, -1, 9), (0, 0, 50, 50, 10), (0, 1, 50, 56, 10)]
