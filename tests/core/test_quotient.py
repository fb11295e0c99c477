"""Quotient MDP: construction, value iteration, planning to a target, acting, evaluation."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from opi_runner.classifiers import StateActionClassifier
from opi_runner.opi import OPIResult
from opi_runner.quotient import MemoQuotientPolicy, QuotientMDP, QuotientPolicy, evaluate, project_state_keys

FAR, NEAR, GOAL = 0, 1, 2


def two_step() -> QuotientMDP:
    """far --b0--> near --b1 (+10)--> goal; b2: near -> far; b3: far -> far."""
    keys = np.array([[1, 0, 0, 1], [0, 1, 1, 0], [0, 0, 0, 0]], dtype=bool)
    return QuotientMDP(keys, np.array([NEAR, GOAL, FAR, FAR]), np.array([0.0, 10.0, 0.0, 0.0]), GOAL, np.array([FAR]))


class Fixed(StateActionClassifier):
    """Predicts the same blocks and confidences for every state."""

    def __init__(self, blocks, confidence):
        self.blocks = np.asarray(blocks, dtype=np.int64)
        self.confidence = np.asarray(confidence, dtype=np.float32)

    @property
    def num_actions(self) -> int:
        return len(self.blocks)

    def fit(self, states, actions, labels, num_blocks, *, seed):
        return {"accuracy": 1.0}

    def predict_proba(self, states, actions):
        raise NotImplementedError

    def predict_all_actions(self, states):
        n = len(np.asarray(states))
        return np.tile(self.blocks, (n, 1)), np.tile(self.confidence, (n, 1))


def test_structure():
    q = two_step()
    assert (q.num_states, q.num_blocks, q.num_abstract_actions) == (3, 4, 4)
    np.testing.assert_array_equal(q.state_actions(NEAR), [1, 2])
    assert q.state_of_key(np.array([0, 1, 1, 0], bool)) == NEAR
    assert q.state_of_key(np.array([1, 1, 0, 0], bool)) == -1


def test_value_iteration():
    q = two_step().value_iteration(gamma=0.99)
    np.testing.assert_allclose(q, [0.99 * 10, 10, 0.99**2 * 10, 0.99**2 * 10], atol=1e-3)
    np.testing.assert_allclose(two_step().values(q), [0.99 * 10, 10, 0.0], atol=1e-3)


def test_value_iteration_with_step_costs_prefers_short_paths():
    # Blocks world style: -1 per step, +100 at the goal.
    keys = np.array([[1, 0, 0, 1], [0, 1, 1, 0], [0, 0, 0, 0]], dtype=bool)
    quotient = QuotientMDP(keys, np.array([NEAR, GOAL, FAR, FAR]), np.array([-1.0, 100.0, -1.0, -1.0]), GOAL)
    q = quotient.value_iteration(gamma=0.99, tol=1e-6)
    v_near = 100.0
    v_far = -1 + 0.99 * v_near
    np.testing.assert_allclose(q, [v_far, v_near, -1 + 0.99 * v_far, -1 + 0.99 * v_far], atol=1e-4)


def test_plan_to_target():
    q = two_step().plan_to(NEAR)
    # b0 enters the target; b3 loops in far and then enters it; b1 ends in the goal instead.
    np.testing.assert_allclose(q, [1.0, 0.0, 0.99, 0.99], atol=1e-3)
    with pytest.raises(ValueError, match="target_state must be in"):
        two_step().plan_to(7)


def test_bad_parameters():
    with pytest.raises(ValueError, match="gamma must be in"):
        two_step().value_iteration(gamma=1.0)
    with pytest.raises(ValueError, match="tol must be > 0"):
        two_step().value_iteration(tol=0)
    with pytest.raises(ValueError, match="block_next must lie in"):
        QuotientMDP(np.ones((2, 2), bool), np.array([0, 5]), np.zeros(2))
    with pytest.raises(ValueError, match="tc must be in"):
        QuotientPolicy(two_step(), Fixed([0], [1.0]), tc=2.0)


def test_from_partition_majority_vote():
    result = OPIResult(
        block_labels=np.array([0, 0, 0, 1, 1]),
        num_blocks=2,
        block_rewards=np.array([0.0, 1.0]),
        classifier=Fixed([0, 1], [1, 1]),
        keys=np.array([[0, 0], [1, 1], [1, 0]], dtype=bool),
        goal_key=0,
        next_keys=np.array([1, 2, 2, 0, 0]),
        start_keys=np.array([1, -1, -1, 2, -1]),
        next_confidence=np.ones(5, np.float32),
    )
    quotient = QuotientMDP.from_partition(result)
    np.testing.assert_array_equal(quotient.block_next, [2, 0])
    np.testing.assert_array_equal(quotient.start_states, [1, 2])
    assert quotient.goal_state == 0


def test_policy_from_partition_is_the_plan_stages_policy():
    """The partition's quotient, value iteration at the given discount, the partition's classifier,
    and the subclass it is called on (online OPI's memo policy, the blocks report's recorder)."""
    result = OPIResult(
        block_labels=np.array([0, 1, 2]),
        num_blocks=3,
        block_rewards=np.array([0.0, 10.0, 0.0]),
        classifier=Fixed([0, 2], [1, 1]),
        keys=np.array([[0, 0, 0], [1, 0, 1], [0, 1, 0]], dtype=bool),
        goal_key=0,
        next_keys=np.array([2, 0, 1]),
        start_keys=np.array([1, -1, -1]),
        next_confidence=np.ones(3, np.float32),
    )
    policy = MemoQuotientPolicy.from_partition(result, tc=0.3, rng=0, gamma=0.5)
    assert type(policy) is MemoQuotientPolicy and policy.classifier is result.classifier and policy.tc == 0.3
    np.testing.assert_array_equal(policy.quotient.block_next, QuotientMDP.from_partition(result).block_next)
    np.testing.assert_allclose(policy.q_values, policy.quotient.value_iteration(gamma=0.5))
    assert not np.allclose(policy.q_values, policy.quotient.value_iteration(gamma=0.9))


def test_policy_takes_highest_q_and_samples_by_confidence():
    policy = QuotientPolicy(two_step(), Fixed([1, 1, 0], [0.9, 0.3, 0.99]), rng=0)
    actions = np.array([policy.act(0) for _ in range(4000)])
    assert set(actions) == {0, 1}  # the actions of block 1 (Q = 10), never block 0's
    assert abs(np.mean(actions == 0) - 0.75) < 0.03  # 0.9 / (0.9 + 0.3)


@pytest.mark.parametrize(("blocks", "expected_action"), [([2, 3, 3], 0), ([3, 2, 2], 0)])
def test_policy_breaks_q_ties_by_confidence(blocks, expected_action):
    # Blocks 2 and 3 have the same Q; the one predicted with confidence 0.95 wins, whatever its id.
    policy = QuotientPolicy(two_step(), Fixed(blocks, [0.95, 0.6, 0.7]), rng=0)
    assert all(policy.act(0) == expected_action for _ in range(50))


def test_policy_confidence_threshold_and_fallback():
    low_best = Fixed([1, 0, 0], [0.5, 0.9, 0.9])
    strict = QuotientPolicy(two_step(), low_best, tc=0.6, rng=0)
    assert {strict.act(0) for _ in range(50)} == {1, 2}  # block 1 is not confident enough
    loose = QuotientPolicy(two_step(), low_best, tc=0.4, rng=0)
    assert {loose.act(0) for _ in range(50)} == {0}
    unsure = QuotientPolicy(two_step(), Fixed([1, 0, 0], [0.5, 0.5, 0.5]), tc=0.9, rng=0)
    assert {unsure.act(0) for _ in range(50)} == {0}  # nothing passes tc: all predictions count


def test_policy_acts_in_a_state_never_seen():
    policy = QuotientPolicy(two_step(), Fixed([0, 1, 0], [1.0, 1.0, 1.0]), rng=0)
    assert policy.abstract_state(0) == -1  # key {b0, b1} is no abstract state
    assert policy.act(0) == 1


def test_policy_with_option_values():
    quotient = two_step()
    policy = QuotientPolicy(quotient, Fixed([1, 0], [1.0, 1.0]), rng=0, q_values=quotient.plan_to(NEAR))
    assert policy.act(0) == 1  # toward the target, not the goal
    with pytest.raises(ValueError, match="q_values must have shape"):
        QuotientPolicy(quotient, Fixed([1, 0], [1.0, 1.0]), q_values=np.zeros(2))


class Scripted:
    def __init__(self, actions):
        self.actions, self.t = list(actions), 0

    def act(self, obs):
        action = self.actions[self.t % len(self.actions)]
        self.t += 1
        return action


def test_evaluate_frozen_lake_success_and_failure():
    env = gym.make("FrozenLake-v1", is_slippery=False)
    right, down = 2, 1
    good = evaluate(env, Scripted([right, right, down, down, down, right]), episodes=3, seed=0)
    assert good.mean_reward == 1.0 and good.success_rate == 1.0
    np.testing.assert_array_equal(good.episode_lengths, [6, 6, 6])
    hole = evaluate(env, Scripted([down]), episodes=2, seed=0)  # 0 -> 4 -> 8 -> 12, a hole
    assert hole.mean_reward == 0.0 and hole.success_rate == 0.0
    np.testing.assert_array_equal(hole.episode_lengths, [3, 3])


class _Line(gym.Env):
    """States 0..5 on a line; action 0 moves right; state 5 is the goal (reward 1);
    ``is_success`` in info; records the start states it is reset to."""

    observation_space = gym.spaces.Discrete(6)
    action_space = gym.spaces.Discrete(1)

    def __init__(self):
        self.starts = []

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = 0 if options is None else options["state"]
        self.starts.append(self.state)
        return self.state, {}

    def step(self, action):
        self.state += 1
        done = self.state == 5
        return self.state, float(done), done, False, {"is_success": done}


def test_evaluate_start_states():
    env = _Line()
    result = evaluate(env, Scripted([0]), episodes=5, seed=0, start_states=[1, 3])
    assert env.starts == [1, 3, 1, 3, 1]
    np.testing.assert_array_equal(result.episode_lengths, [4, 2, 4, 2, 4])
    assert result.success_rate == 1.0
    with pytest.raises(ValueError, match="episodes must be >= 1"):
        evaluate(env, Scripted([0]), episodes=0)


def test_from_partition_probabilistic_counts():
    """With ``split="test"`` (or ``probabilistic=True``) P(k | b) is the fraction of b's
    transitions into k: block 0 goes to key 1 three times and to key 2 once."""
    result = OPIResult(
        block_labels=np.array([0, 0, 0, 0, 1, 1]),
        num_blocks=2,
        block_rewards=np.array([0.0, 0.5]),
        classifier=Fixed([0, 1], [1, 1]),
        keys=np.array([[0, 0], [1, 1], [1, 0]], dtype=bool),
        goal_key=0,
        next_keys=np.array([1, 1, 2, 1, 0, 1]),
        start_keys=np.array([1, -1, -1, -1, -1, -1]),
        next_confidence=np.ones(6, np.float32),
        split="test",
    )
    quotient = QuotientMDP.from_partition(result)
    np.testing.assert_allclose(quotient.block_transitions, [[0.0, 0.75, 0.25], [0.5, 0.5, 0.0]])
    np.testing.assert_array_equal(quotient.block_next, [1, 0])  # the most likely next state
    assert QuotientMDP.from_partition(result, probabilistic=False).block_transitions is None


def test_probabilistic_value_iteration_by_hand():
    """far --b0--> near w.p. 1/2 (else stays far); near --b1 (+10)--> goal; b3: far -> far.
    V(near) = 10 and V(far) = gamma (5 + V(far) / 2), so V(far) = 5 gamma / (1 - gamma / 2)."""
    base = two_step()
    transitions = np.zeros((4, 3))
    transitions[0, [NEAR, FAR]] = 0.5
    transitions[1, GOAL] = transitions[2, FAR] = transitions[3, FAR] = 1.0
    quotient = QuotientMDP(base.keys, base.block_next, base.block_rewards, GOAL, base.start_states, transitions)
    q = quotient.value_iteration(gamma=0.9, tol=1e-12)
    far = 5 * 0.9 / (1 - 0.45)
    np.testing.assert_allclose(q, [0.9 * (5 + far / 2), 10.0, 0.9 * far, 0.9 * far])
    # Options plan for the probability of stepping into the target.
    to_near = quotient.plan_to(NEAR, gamma=0.9, tol=1e-12)
    assert to_near[0] == pytest.approx(0.5 / (1 - 0.45))  # 1/2 now, else the same again later
    with pytest.raises(ValueError, match="rows summing to 1"):
        QuotientMDP(base.keys, base.block_next, base.block_rewards, GOAL, None, transitions * 2)


class PerState(StateActionClassifier):
    """Predicts ``table[s]`` (one block per action, confidence 1) for integer state ``s``."""

    def __init__(self, table):
        self.table = np.asarray(table, dtype=np.int64)

    @property
    def num_actions(self) -> int:
        return self.table.shape[1]

    def fit(self, states, actions, labels, num_blocks, *, seed):
        return {"accuracy": 1.0}

    def predict_proba(self, states, actions):
        raise NotImplementedError

    def predict_all_actions(self, states):
        rows = self.table[np.asarray(states, dtype=np.int64).reshape(-1)]
        return rows, np.ones(rows.shape, np.float32)


def _waiting_room():
    """A partition that is not quite a homomorphism (component 3's idealised one at small scale).
    States: E (0), H_good (1, where the goal placement exists), H_bad (2, where it does not).
    Blocks: 0 "to E" (E's "do nothing", H's ground placement), 1 "to holding" (E's pick, H's
    "do nothing"), 2 the goal placement (reward 10), 3 "to E by stacking" (H's stack placement).
    E picks into H_good 4 times and into H_bad 6 times, so block 1 leads mostly to H_bad."""
    table = [[1, 0, 0], [0, 1, 2], [0, 1, 3]]  # E {0, 1}, H_good {0, 1, 2}, H_bad {0, 1, 3}
    steps = [(0, 1, 1)] * 4 + [(0, 1, 2)] * 6 + [(2, 1, 2)] * 10 + [(2, 0, 0)] * 5 + [(2, 3, 0)] * 2
    steps += [(1, 2, -1)] * 4 + [(0, 0, 0)] * 3  # -1: the goal
    states, blocks, nexts = (np.array(column) for column in zip(*steps))
    keys = np.array([[0, 0, 0, 0], [1, 1, 0, 0], [1, 1, 1, 0], [1, 1, 0, 1]], dtype=bool)  # goal, E, H_good, H_bad
    result = OPIResult(
        block_labels=blocks,
        num_blocks=4,
        block_rewards=np.array([0.0, 0.0, 10.0, 0.0]),
        classifier=PerState(table),
        keys=keys,
        goal_key=0,
        next_keys=nexts + 1,
        start_keys=np.where(np.arange(len(states)) == 0, 1, -1),
        next_confidence=np.ones(len(states), np.float32),
    )
    return result, states


def test_state_keys_are_projected_onto_the_partitions_key_table():
    result, states = _waiting_room()
    keys, of_state = project_state_keys(result, states, tc=0.5)
    np.testing.assert_array_equal(keys, result.keys)  # every state key is also a next key here
    np.testing.assert_array_equal(of_state, states + 1)
    result.classifier = PerState([[1, 0, 0], [0, 1, 2], [2, 2, 2]])  # H_bad now shows a new key {2}
    keys, of_state = project_state_keys(result, states, tc=0.5)
    assert len(keys) == 5 and keys[4].tolist() == [False, False, True, False]
    np.testing.assert_array_equal(of_state[states == 2], 4)


def test_state_block_quotient_stops_waiting_where_the_paper_quotient_cannot_tell():
    result, states = _waiting_room()
    paper = QuotientPolicy.from_partition(result, tc=0.5, rng=0, gamma=0.9)
    # Block 1 leads mostly to H_bad, whose key has no goal block: only the goal block has value.
    np.testing.assert_allclose(paper.q_values[[0, 1, 3]], 0.0)
    pairs = QuotientPolicy.from_partition(
        result, tc=0.5, rng=0, gamma=0.9, state_keys=project_state_keys(result, states, 0.5)
    )
    q = pairs.pair_q_values
    assert q[3, 0] > q[3, 1] and q[3, 3] > q[3, 1]  # H_bad: placing back into E beats waiting
    assert q[1, 1] > q[1, 0]  # E: picking (4 in 10 reach H_good) beats staying
    assert q[2, 2] == 10.0 and np.isinf(q[0]).all()  # the goal placement; the goal has no action
    actions, _ = pairs.action_distribution(2)  # H_bad: acts with block 0 (pixel 0), not waits
    assert actions.tolist() == [0]
    # Where the pairs agree with their block (a homomorphism), both quotients plan alike.
    np.testing.assert_allclose(q[2, 2], paper.q_values[2])


def test_pair_plan_to_is_the_options_policy_per_state_and_block():
    from opi_runner.transfer.options import OptionSet

    result, states = _waiting_room()
    quotient = QuotientMDP.from_partition(result, state_keys=project_state_keys(result, states, 0.5))
    to_good = quotient.pair_plan_to(2, gamma=0.9)  # the option whose target is H_good's key
    assert to_good[1, 1] > to_good[1, 0]  # from E: pick (4 in 10 land in H_good)
    assert to_good[3, 0] > to_good[3, 1]  # from H_bad: back to E, not wait
    assert np.isinf(to_good[0]).all()
    options = OptionSet.from_quotient(quotient, result.classifier, tc=0.5, rng=0, gamma=0.9)
    np.testing.assert_allclose(options[2].policy.pair_q_values, to_good)
    plain = OptionSet.from_quotient(QuotientMDP.from_partition(result), result.classifier, tc=0.5, rng=0)
    assert plain[2].policy.pair_q_values is None  # the paper's options: per block
    with pytest.raises(ValueError, match="needs pair_counts"):
        QuotientMDP.from_partition(result).pair_plan_to(2)
