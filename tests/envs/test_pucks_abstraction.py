"""The pucks tasks' minimal homomorphisms, checked on hand-made states and against the env."""

from __future__ import annotations

import numpy as np
import pytest

from opi_runner.envs.pucks_abstraction import (
    PucksTask,
    StateType,
    label_transitions,
    layout_stacks,
    minimal_homomorphism,
    offered_blocks,
    state_type,
)
from opi_runner.envs.pucks_world import PucksWorldEnv

TASKS = [("stack", 2), ("stack", 3), ("two_stacks", 4), ("component", 3), ("stairs", 3)]


def env_at(task: str, num_pucks: int, stacks, held=None) -> PucksWorldEnv:
    """A 112 px env (link slack 8) in the given layout."""
    env = PucksWorldEnv(task=task, num_pucks=num_pucks)
    env.reset(seed=0)
    env.set_layout(stacks, held)
    return env


def type_of(env: PucksWorldEnv) -> StateType:
    return state_type(PucksTask(env.task, env.num_pucks), env.layout_rows(), env.link_slack)


def test_stack3_has_four_live_classes_and_five_blocks():
    hom = minimal_homomorphism(PucksTask("stack", 3))
    assert hom.num_blocks == 5 and hom.num_classes == 5  # the 4 live types + the goal
    three = env_at("stack", 3, [[(20, 20, 9)], [(60, 60, 9)], [(90, 20, 9)]])
    two_one = env_at("stack", 3, [[(20, 20, 9), (20, 22, 9)], [(90, 20, 9)]])
    holding_two = env_at("stack", 3, [[(20, 20, 9)], [(90, 20, 9)]], held=9)
    holding_stack = env_at("stack", 3, [[(20, 20, 9), (20, 22, 9)]], held=9)
    envs = [three, two_one, holding_two, holding_stack]
    classes = [hom.state_class[type_of(e)] for e in envs]
    assert len(set(classes)) == 4 and hom.goal_class not in classes
    # Each live class offers "do nothing" (back to itself) and its moves, so keys differ.
    keys = {tuple(hom.class_blocks[c]) for c in classes}
    assert len(keys) == 4
    # The goal placement (reward 10) is offered only when holding beside a 2-stack.
    goal_block = hom.blocks.index((10.0, hom.goal_class))
    assert [bool(hom.class_blocks[c, goal_block]) for c in classes] == [False, False, False, True]
    for env in envs:  # no geometry limits stacking: every state offers all of its class's blocks
        np.testing.assert_array_equal(
            offered_blocks(hom, PucksWorldEnv(task="stack", num_pucks=3), env.layout_rows()),
            hom.class_blocks[hom.state_class[type_of(env)]],
        )


def test_stack2_and_two_stacks():
    assert minimal_homomorphism(PucksTask("stack", 2)).num_blocks == 3  # to ground pucks, to holding, goal
    hom = minimal_homomorphism(PucksTask("two_stacks", 4))
    # Hand empty: 2+1+1 and 3+1 both pick to "holding, 2 + 1 on the table's side" or worse: one class.
    a = type_of(env_at("two_stacks", 4, [[(20, 20, 9), (20, 22, 9)], [(90, 20, 9)], [(60, 80, 9)]]))
    b = type_of(env_at("two_stacks", 4, [[(20, 20, 9), (20, 22, 9), (20, 24, 9)], [(90, 20, 9)]]))
    assert hom.state_class[a] == hom.state_class[b]
    done = type_of(env_at("two_stacks", 4, [[(20, 20, 9), (20, 22, 9)], [(90, 20, 9), (90, 22, 9)]]))
    assert hom.state_class[done] == hom.goal_class


def test_component3_links_and_a_bridge_that_does_not_fit():
    task = PucksTask("component", 3)
    hom = minimal_homomorphism(task)
    goal_block = hom.blocks.index((10.0, hom.goal_class))
    probe = PucksWorldEnv(task="component", num_pucks=3)
    # Two ground pucks 30 px apart (unlinked: > 9 + 9 + 8), a held puck of radius 9 bridges them.
    near = env_at("component", 3, [[(50, 30, 9)], [(50, 60, 9)]], held=9)
    assert type_of(near) == StateType(True, (1, 1), ((1,), (1,)))
    assert offered_blocks(hom, probe, near.layout_rows())[goal_block]
    # 90 px apart: no pixel links both, so this state cannot reach the goal in one step.
    far = env_at("component", 3, [[(50, 10, 9)], [(50, 100, 9)]], held=9)
    offered = offered_blocks(hom, probe, far.layout_rows())
    assert not offered[goal_block] and hom.class_blocks[hom.state_class[type_of(far)], goal_block]
    assert offered.sum() == hom.class_blocks[hom.state_class[type_of(far)]].sum() - 1
    # A linked pair beside a single: the link is in the type.
    linked = env_at("component", 3, [[(50, 30, 9)], [(50, 52, 9)], [(100, 100, 9)]])
    assert type_of(linked).links == ((1, 1), (1,))
    # A 3-stack is its own class (its only pick leads to "holding beside a 2-stack").
    tower = type_of(env_at("component", 3, [[(50, 30, 9), (50, 31, 9), (50, 32, 9)]]))
    assert [t for t in hom.types if hom.state_class[t] == hom.state_class[tower]] == [tower]


def test_stairs3_needs_the_top_beside_a_single():
    task = PucksTask("stairs", 3)
    hom = minimal_homomorphism(task)
    goal_block = hom.blocks.index((10.0, hom.goal_class))
    stair = env_at("stairs", 3, [[(50, 30, 9), (50, 32, 9)], [(50, 54, 9)]])
    assert hom.state_class[type_of(stair)] == hom.goal_class
    apart = env_at("stairs", 3, [[(50, 30, 9), (50, 32, 9)], [(50, 100, 9)]])
    assert hom.state_class[type_of(apart)] != hom.goal_class
    probe = PucksWorldEnv(task="stairs", num_pucks=3)
    close = env_at("stairs", 3, [[(50, 30, 9)], [(50, 54, 9)]], held=9)
    far = env_at("stairs", 3, [[(50, 10, 9)], [(50, 100, 9)]], held=9)
    assert offered_blocks(hom, probe, close.layout_rows())[goal_block]
    assert not offered_blocks(hom, probe, far.layout_rows())[goal_block]


@pytest.mark.parametrize(("task", "num_pucks"), TASKS)
def test_offered_blocks_are_what_playing_every_pixel_reaches(task, num_pucks):
    """On states of a random walk, the blocks reached by stepping each of the 3 136 pixels of a
    56 px image are exactly ``offered_blocks``; labels are the blocks of the steps taken."""
    rng = np.random.default_rng(7)
    env = PucksWorldEnv(task=task, num_pucks=num_pucks, num_cells=2)
    probe = PucksWorldEnv(task=task, num_pucks=num_pucks, num_cells=2)
    hom = minimal_homomorphism(PucksTask(task, num_pucks))
    env.reset(seed=3)
    layouts, rewards, checked = [], [], 0
    for _ in range(120):
        mask = env.successful_action_mask()
        a = int(rng.choice(np.flatnonzero(mask))) if rng.random() < 0.8 else int(rng.integers(env.size**2))
        _, reward, terminated, truncated, info = env.step(a)
        layouts.append(info["layout"])
        rewards.append(reward)
        if terminated or truncated:
            env.reset()
    blocks, classes = label_transitions(hom, np.array(layouts), np.array(rewards), env.link_slack)
    for i in rng.choice(len(layouts), 3, replace=False):
        stacks, held = layout_stacks(layouts[i])
        reached = set()
        if classes[i] != hom.goal_class:
            for pixel in range(probe.size**2):
                probe.set_layout(stacks, held)
                _, reward, _, _, info = probe.step(pixel)
                reached.add(hom.block_of(reward, state_type(hom.task, info["layout"], probe.link_slack)))
        assert reached == set(np.flatnonzero(offered_blocks(hom, probe, layouts[i])))
        checked += 1
    assert checked == 3
    # Rewards sit in the goal block alone; every other block pays 0.
    goal_block = hom.blocks.index((10.0, hom.goal_class))
    np.testing.assert_array_equal(blocks == goal_block, np.array(rewards) > 0)


def test_unsupported_tasks_are_refused():
    with pytest.raises(NotImplementedError, match="up to 3 pucks"):
        PucksTask("component", 4)
    with pytest.raises(ValueError, match="two_stacks has 4 pucks"):
        PucksTask("two_stacks", 3)
