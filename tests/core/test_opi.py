"""Online Partition Iteration: configuration, splits, thresholds, goal handling, caps."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2_contingency

from opi_runner.classifiers import DecisionTreeBlockClassifier, StateActionClassifier
from opi_runner.envs.blocks_world import BlocksWorldEnv
from opi_runner.experience import TransitionStore, collect_random
from opi_runner.opi import (
    OPIConfig,
    _split_round,
    g_test,
    online_partition_iteration,
    project_states,
    unique_rows,
)

RIGHT, STAY = 0, 1
GOAL = 4


def chain_store(copies: dict[tuple[int, int], int] | None = None, truncated_pair: bool = False) -> TransitionStore:
    """A deterministic chain 0 -> 1 -> 2 -> 3 -> goal 4: action RIGHT moves on, STAY stays;
    entering 4 pays 1 and terminates. Every pair appears 3 times unless ``copies`` says."""
    copies = copies or {}
    obs, actions, rewards, nxt, term, trunc = [], [], [], [], [], []
    for s in range(GOAL):
        for a in (RIGHT, STAY):
            for _ in range(copies.get((s, a), 3)):
                s2 = s + 1 if a == RIGHT else s
                obs.append(s), actions.append(a), nxt.append(s2)
                rewards.append(1.0 if s2 == GOAL else 0.0)
                term.append(s2 == GOAL), trunc.append(False)
    if truncated_pair:  # (2, RIGHT) once more, cut by the time limit
        obs.append(2), actions.append(RIGHT), nxt.append(3), rewards.append(0.0), term.append(False), trunc.append(True)
    obs_arr = np.array(obs)
    return TransitionStore.from_lists(obs, actions, rewards, nxt, term, trunc, is_start=obs_arr == 0)


def tree() -> DecisionTreeBlockClassifier:
    return DecisionTreeBlockClassifier(2, num_states=GOAL + 1)


def pair_blocks(store: TransitionStore, labels: np.ndarray) -> dict[tuple[int, int], int]:
    """Block of each (state, action) pair; asserts every copy of a pair got the same block."""
    out: dict[tuple[int, int], int] = {}
    for s, a, b in zip(store.observations, store.actions, labels):
        assert out.setdefault((int(s), int(a)), int(b)) == int(b)
    return out


def groups(blocks: dict[tuple[int, int], int]) -> set[frozenset]:
    """The partition as a set of sets of pairs (independent of block ids)."""
    by_block: dict[int, set] = {}
    for pair, b in blocks.items():
        by_block.setdefault(b, set()).add(pair)
    return {frozenset(v) for v in by_block.values()}


# Pairs leading to the same state (with the same reward) are equivalent; states differ by
# their distance to the goal, so this is the minimal partition of the chain.
CHAIN_PARTITION = {
    frozenset({(3, RIGHT)}),
    frozenset({(2, RIGHT), (3, STAY)}),
    frozenset({(1, RIGHT), (2, STAY)}),
    frozenset({(0, RIGHT), (1, STAY)}),
    frozenset({(0, STAY)}),
}


class Dimmed(StateActionClassifier):
    """Wraps a classifier: reports confidence ``conf`` for the actions in ``dim`` and logs
    every batch of states it projects."""

    def __init__(self, inner: StateActionClassifier, dim: list[int], conf: float, log: list | None = None):
        self.inner, self.dim, self.conf, self.log = inner, dim, conf, log

    @property
    def num_actions(self) -> int:
        return self.inner.num_actions

    def fit(self, states, actions, labels, num_blocks, *, seed):
        return self.inner.fit(states, actions, labels, num_blocks, seed=seed)

    def predict_proba(self, states, actions):
        return self.inner.predict_proba(states, actions)

    def predict_all_actions(self, states):
        if self.log is not None:
            self.log.append(np.asarray(states).copy())
        blocks, confidence = self.inner.predict_all_actions(states)
        confidence[:, self.dim] = self.conf
        return blocks, confidence


# ------------------------------------------------------------------ configuration
@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"tc": 1.5}, r"tc must be in \[0, 1\], got 1.5"),
        ({"tc": -0.1}, r"tc must be in \[0, 1\], got -0.1"),
        ({"ta": -1}, "ta must be an integer >= 0, got -1"),
        ({"ta": 1.5}, "ta must be an integer >= 0"),
        ({"max_blocks": 1}, "max_blocks must be >= 2, got 1"),
        ({"max_iterations": 0}, "max_iterations must be >= 1, got 0"),
        ({"ta_counts": "some"}, "ta_counts must be 'all', 'confident' or 'certain'"),
        ({"certain_below": 1.5}, "certain_below must be in"),
        ({"projection_batch_size": 0}, "projection_batch_size must be >= 1"),
    ],
)
def test_config_rejects_bad_values(kwargs, message):
    with pytest.raises(ValueError, match=message):
        OPIConfig(**kwargs)


def test_empty_dataset_rejected():
    with pytest.raises(ValueError, match="dataset is empty"):
        online_partition_iteration(chain_store().take(slice(0, 0)), tree, OPIConfig(), seed=0)


def test_reward_free_dataset_rejected():
    # Blocks world pays -1 per step: without the goal every reward is the same.
    store = collect_random(BlocksWorldEnv(goal_position=0, goal_height=2), 300, seed=0)
    no_goal = store.take(~store.terminated)
    assert len(np.unique(no_goal.rewards)) == 1 and no_goal.rewards[0] == -1
    with pytest.raises(ValueError, match="no rewarded transition.*collect more experience"):
        online_partition_iteration(no_goal, lambda: DecisionTreeBlockClassifier(16), OPIConfig(), seed=0)


def test_single_reward_with_termination_is_partitioned():
    store = chain_store()
    store.rewards[:] = 0.0  # reaching the end terminates but pays nothing
    result = online_partition_iteration(store, tree, OPIConfig(), seed=0)
    assert groups(pair_blocks(store, result.block_labels)) == CHAIN_PARTITION


def test_more_rewards_than_blocks_rejected():
    store = chain_store()
    store.rewards[:] = np.arange(len(store))
    with pytest.raises(ValueError, match="distinct rewards, more than max_blocks=10"):
        online_partition_iteration(store, tree, OPIConfig(max_blocks=10), seed=0)


# ------------------------------------------------------------------ the algorithm
def test_chain_partition_is_minimal():
    store = chain_store()
    result = online_partition_iteration(store, tree, OPIConfig(), seed=0)
    assert groups(pair_blocks(store, result.block_labels)) == CHAIN_PARTITION
    assert result.num_blocks == 5 and result.converged and result.stop_reason == "converged"
    assert result.num_state_blocks == 5  # 4 chain states + the goal
    for b in range(result.num_blocks):
        assert np.all(store.rewards[result.block_labels == b] == result.block_rewards[b])
    # The trace ends with the classifier trained on the final partition.
    assert result.trace[-1]["num_blocks"] == 5 and result.trace[-1]["splits"] == 0
    assert [e["iteration"] for e in result.trace] == list(range(len(result.trace)))
    assert all(e["accuracy"] == 1.0 and e["seconds"] >= 0 for e in result.trace)


def test_ta_rejects_small_splits():
    store = chain_store(copies={(0, STAY): 1})
    result = online_partition_iteration(store, tree, OPIConfig(ta=1), seed=0)
    # Splitting (0, STAY) off would leave a block of one transition (not more than ta = 1).
    expected = (CHAIN_PARTITION - {frozenset({(0, RIGHT), (1, STAY)}), frozenset({(0, STAY)})}) | {
        frozenset({(0, RIGHT), (1, STAY), (0, STAY)})
    }
    assert groups(pair_blocks(store, result.block_labels)) == expected
    loose = online_partition_iteration(store, tree, OPIConfig(ta=0), seed=0)
    assert groups(pair_blocks(store, loose.block_labels)) == CHAIN_PARTITION


def test_split_round_counts():
    labels = np.array([0, 0, 0, 0, 1, 1])
    keys = np.array([0, 0, 0, 1, 0, 1])
    every = np.ones(6, bool)
    new, count = _split_round(labels, 2, keys, 2, every, ta=0, max_blocks=10)
    assert count == 4
    np.testing.assert_array_equal(new, [2, 2, 2, 0, 3, 1])  # the parts in key 0 get new ids
    same, count = _split_round(labels, 2, keys, 2, every, ta=1, max_blocks=10)
    assert count == 2 and np.array_equal(same, labels)  # block 0 has 1 outside, block 1 1 on each side
    # Counting only some transitions: block 0's lone transition outside key 0 is not counted.
    counted = np.array([True, True, True, False, True, True])
    same, count = _split_round(labels, 2, keys, 2, counted, ta=0, max_blocks=10)
    assert count == 3 and np.array_equal(same, [0, 0, 0, 0, 2, 1])
    # The cap stops splitting at max_blocks.
    capped, count = _split_round(labels, 2, keys, 2, every, ta=0, max_blocks=3)
    assert count == 3 and np.array_equal(capped, [2, 2, 2, 0, 1, 1])


def test_low_confidence_predictions_leave_the_key():
    store = chain_store()
    make = lambda: Dimmed(tree(), dim=[STAY], conf=0.5)  # noqa: E731
    full = online_partition_iteration(store, make, OPIConfig(tc=0.4), seed=0)
    assert groups(pair_blocks(store, full.block_labels)) == CHAIN_PARTITION
    thresholded = online_partition_iteration(store, make, OPIConfig(tc=0.6), seed=0)
    live = ~store.terminated
    keys = thresholded.keys[thresholded.next_keys[live]]
    # Only the RIGHT prediction is confident: every key holds exactly the block of (s', RIGHT).
    blocks, _ = thresholded.classifier.predict_all_actions(store.next_observations[live])
    expected = np.zeros_like(keys)
    expected[np.arange(len(keys)), blocks[:, RIGHT]] = True
    np.testing.assert_array_equal(keys, expected)
    np.testing.assert_allclose(thresholded.next_confidence[live], 0.5)
    np.testing.assert_allclose(thresholded.next_confidence[~live], 1.0)


def test_no_confident_prediction_falls_back_to_all():
    store = chain_store()
    dim_all = online_partition_iteration(store, lambda: Dimmed(tree(), [RIGHT, STAY], 0.5), OPIConfig(tc=0.9), seed=0)
    plain = online_partition_iteration(store, tree, OPIConfig(), seed=0)
    np.testing.assert_array_equal(dim_all.block_labels, plain.block_labels)


def test_ta_counts_confident_ignores_unconfident_transitions():
    store = chain_store()
    make = lambda: Dimmed(tree(), dim=[STAY], conf=0.5)  # noqa: E731
    confident = online_partition_iteration(store, make, OPIConfig(tc=0.6, ta_counts="confident"), seed=0)
    # No live next state is confident, so no split has transitions on both sides.
    assert confident.num_blocks == 2
    counted_all = online_partition_iteration(store, make, OPIConfig(tc=0.6, ta_counts="all"), seed=0)
    assert counted_all.num_blocks > 2


def test_goal_next_states_are_never_projected():
    store = chain_store(truncated_pair=True)
    log: list = []
    result = online_partition_iteration(store, lambda: Dimmed(tree(), [], 1.0, log), OPIConfig(), seed=0)
    projected = np.concatenate(log)
    assert GOAL not in projected and {0, 1, 2, 3} <= set(projected.tolist())
    assert result.goal_key >= 0
    np.testing.assert_array_equal(result.next_keys[store.terminated], result.goal_key)
    assert not result.keys[result.goal_key].any()
    assert np.all(result.keys[np.arange(len(result.keys)) != result.goal_key].any(axis=1))
    # A truncated next state is projected like any other.
    cut = np.flatnonzero(store.truncated)[0]
    normal = np.flatnonzero((store.observations == 2) & (store.actions == RIGHT) & ~store.truncated)
    assert np.all(result.next_keys[normal] == result.next_keys[cut])
    assert result.next_keys[cut] != result.goal_key


def test_start_keys_are_the_keys_of_start_states():
    store = chain_store()
    result = online_partition_iteration(store, tree, OPIConfig(), seed=0)
    starts = store.is_start
    assert np.all(result.start_keys[~starts] == -1)
    # State 0 is the next state of (0, STAY): its key is the same abstract state.
    stay0 = (store.observations == 0) & (store.actions == STAY)
    assert np.all(result.start_keys[starts] == result.next_keys[stay0][0])


def test_unique_rows_matches_numpy():
    rng = np.random.default_rng(0)
    rows = rng.random((500, 70)) < 0.05
    table, inverse = unique_rows(rows)
    expected_table, expected_inverse = np.unique(rows, axis=0, return_inverse=True)
    np.testing.assert_array_equal(table, expected_table)
    np.testing.assert_array_equal(inverse, expected_inverse.reshape(-1))


# ------------------------------------------------------------------ determinism and caps
@pytest.fixture(scope="module")
def blocks_store() -> TransitionStore:
    # 3000 random steps leave some pairs unseen, which makes OPI split far beyond 10 blocks.
    return collect_random(BlocksWorldEnv(goal_position=1, goal_height=1), 3000, seed=0)


def _blocks_tree() -> DecisionTreeBlockClassifier:
    return DecisionTreeBlockClassifier(16)


def test_same_seed_same_partition(blocks_store):
    config = OPIConfig(max_blocks=100, projection_batch_size=4096)
    a = online_partition_iteration(blocks_store, _blocks_tree, config, seed=3)
    b = online_partition_iteration(blocks_store, _blocks_tree, config, seed=3)
    np.testing.assert_array_equal(a.block_labels, b.block_labels)
    np.testing.assert_array_equal(a.next_keys, b.next_keys)
    np.testing.assert_array_equal(a.keys, b.keys)
    assert [e["num_blocks"] for e in a.trace] == [e["num_blocks"] for e in b.trace]


def _assert_consistent(result, store, config):
    """The final classifier fits the final partition and the keys are its projection."""
    np.testing.assert_array_equal(result.classifier.predict(store.observations, store.actions), result.block_labels)
    live = ~store.terminated
    membership = project_states(
        result.classifier, store.next_observations[live], result.num_blocks, config.tc
    ).membership
    np.testing.assert_array_equal(result.keys[result.next_keys[live]], membership)


def test_block_cap(blocks_store):
    config = OPIConfig(max_blocks=10, projection_batch_size=4096)
    result = online_partition_iteration(blocks_store, _blocks_tree, config, seed=0)
    assert result.num_blocks == 10 and result.stop_reason == "max_blocks" and not result.converged
    assert len(np.unique(result.block_labels)) == 10
    assert result.trace[-1]["num_blocks"] == 10
    _assert_consistent(result, blocks_store, config)


def test_iteration_cap(blocks_store):
    config = OPIConfig(max_blocks=100, max_iterations=2, projection_batch_size=4096)
    result = online_partition_iteration(blocks_store, _blocks_tree, config, seed=0)
    assert result.stop_reason == "max_iterations" and len(result.trace) == 3
    assert result.trace[-1]["num_blocks"] == result.num_blocks
    _assert_consistent(result, blocks_store, config)


def test_dict_observations():
    # The chain with pucks-world-like observations: an image row per state plus a hand flag.
    store = chain_store()

    def as_dict(states: np.ndarray) -> dict[str, np.ndarray]:
        image = np.zeros((len(states), 1, 1, GOAL + 1), dtype=np.float32)
        image[np.arange(len(states)), 0, 0, states] = 1.0
        return {"image": image, "hand": np.zeros(len(states), dtype=np.int64)}

    dict_store = TransitionStore(
        observations=as_dict(store.observations),
        actions=store.actions,
        rewards=store.rewards,
        next_observations=as_dict(store.next_observations),
        terminated=store.terminated,
        truncated=store.truncated,
        is_start=store.is_start,
    )
    result = online_partition_iteration(
        dict_store, lambda: DecisionTreeBlockClassifier(2), OPIConfig(projection_batch_size=3), seed=0
    )
    assert groups(pair_blocks(store, result.block_labels)) == CHAIN_PARTITION


# ----------------------------------------------------------------------------- split test
A0, A1, B, G = 0, 1, 2, 3
MOVE, SWAP = 0, 1


def noisy_store(copies: int = 300, seed: int = 0) -> TransitionStore:
    """Two mirror states A0, A1, a state B and the goal G (terminal), sampled ``copies`` times per pair.

    * MOVE in A_i: to B w.p. 0.8, else stay (reward 0). SWAP in A_i: to the other A (reward 0).
    * MOVE in B: to G w.p. 0.5 (reward 1, terminates), else stay. SWAP in B: to A0 or A1, 1/2 each.
    """
    rng = np.random.default_rng(seed)
    obs, actions, rewards, nxt, term = [], [], [], [], []
    for s in (A0, A1, B):
        for a in (MOVE, SWAP):
            for _ in range(copies):
                if s in (A0, A1):
                    s2 = (B if rng.random() < 0.8 else s) if a == MOVE else 1 - s
                else:
                    s2 = (G if rng.random() < 0.5 else B) if a == MOVE else int(rng.integers(2))
                obs.append(s), actions.append(a), nxt.append(s2), rewards.append(float(s2 == G)), term.append(s2 == G)
    obs_arr = np.array(obs)
    return TransitionStore.from_lists(
        obs, actions, rewards, nxt, term, [False] * len(obs), is_start=(obs_arr == A0) & (np.arange(len(obs)) % 7 == 0)
    )


def noisy_tree() -> DecisionTreeBlockClassifier:
    return DecisionTreeBlockClassifier(2, num_states=4)


def test_split_test_recovers_the_stochastic_minimal_partition():
    """By hand: A0 and A1 are alike (mirror images), so (A0, MOVE) ~ (A1, MOVE) (B w.p. 0.8,
    back into {A0, A1} w.p. 0.2); every SWAP leads into {A0, A1} w.p. 1 with reward 0, so
    (A0, SWAP) ~ (A1, SWAP) ~ (B, SWAP); (B, MOVE) is alone (goal w.p. 1/2). Three blocks,
    and three abstract states ({A0, A1}, {B}, goal)."""
    store = noisy_store()
    result = online_partition_iteration(store, noisy_tree, OPIConfig(split="test"), seed=0)
    assert groups(pair_blocks(store, result.block_labels)) == {
        frozenset({(A0, MOVE), (A1, MOVE)}),
        frozenset({(A0, SWAP), (A1, SWAP), (B, SWAP)}),
        frozenset({(B, MOVE)}),
    }
    assert result.converged and result.num_state_blocks == 3 and result.split == "test"
    # Block rewards are the blocks' mean rewards: (B, MOVE) pays 1 about half the time.
    move_b = result.block_labels[(store.observations == B) & (store.actions == MOVE)][0]
    assert 0.4 < result.block_rewards[move_b] < 0.6
    assert np.all(np.delete(result.block_rewards, move_b) == 0.0)


def test_the_paper_rule_tears_noisy_pairs_apart():
    """The exact split on the same data: (A0, MOVE)'s transitions into B and back into A0 end
    in different blocks (the split the test avoids)."""
    store = noisy_store()
    result = online_partition_iteration(store, noisy_tree, OPIConfig(split="exact"), seed=0)
    pair = (store.observations == A0) & (store.actions == MOVE)
    assert len(np.unique(result.block_labels[pair])) > 1


def test_split_test_keeps_a_homogeneous_noisy_block_whole():
    """Homogeneous noisy blocks (the SWAP block's 3 members, the MOVE block's 2) are not split
    by chance: the partition has the 3 blocks on every seed tried."""
    for seed in range(5):
        store = noisy_store(copies=200, seed=seed)
        result = online_partition_iteration(store, noisy_tree, OPIConfig(split="test", alpha=1e-3), seed=seed)
        assert result.num_blocks == 3, seed


def test_split_test_respects_ta():
    """T_a still guards block sizes: no part of a split may hold ``ta`` transitions or fewer.
    (B, MOVE) has 300 transitions, so T_a = 300 forbids splitting it off."""
    store = noisy_store()
    result = online_partition_iteration(store, noisy_tree, OPIConfig(split="test", ta=300), seed=0)
    assert np.all(np.bincount(result.block_labels) > 300)
    assert result.num_blocks < 3


def test_g_test_matches_scipy_chi2_contingency():
    rng = np.random.default_rng(0)
    tables = rng.integers(0, 30, size=(20, 3, 4)).astype(float)
    tables[0, :, 1] = 0  # an empty column: scipy needs it dropped, g_test ignores it
    g, p = g_test(tables)
    for table, g_one, p_one in zip(tables, g, p):
        table = table[:, table.sum(axis=0) > 0]
        stat, p_ref, _, _ = chi2_contingency(table, correction=False, lambda_="log-likelihood")
        assert g_one == pytest.approx(stat) and p_one == pytest.approx(p_ref)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"split": "fuzzy"}, "split must be 'exact' or 'test'"),
        ({"alpha": 0.0}, "alpha must be a number in"),
        ({"alpha": 1.0}, "alpha must be a number in"),
        ({"alpha": "0.05"}, "alpha must be a number in"),
        ({"alpha": True}, "alpha must be a number in"),
    ],
)
def test_split_settings_are_checked(kwargs, message):
    with pytest.raises(ValueError, match=message):
        OPIConfig(**kwargs)


# ------------------------------------------------------------------ certain keys (ta_counts="certain")
class Fixed(StateActionClassifier):
    """Predicts the given ``(blocks, confidence)`` rows for states 0, 1, 2, ... (hand-built outputs)."""

    def __init__(self, blocks: list[list[int]], confidence: list[list[float]]):
        self.blocks, self.confidence = np.array(blocks), np.array(confidence, dtype=np.float32)

    @property
    def num_actions(self) -> int:
        return self.blocks.shape[1]

    def fit(self, states, actions, labels, num_blocks, *, seed):
        return {"accuracy": 1.0}

    def predict_proba(self, states, actions):
        raise NotImplementedError

    def predict_all_actions(self, states):
        rows = np.asarray(states, dtype=np.int64)
        return self.blocks[rows], self.confidence[rows]


def test_projection_certain_keys_on_hand_built_outputs():
    clf = Fixed(
        blocks=[[0, 1, 1], [0, 1, 2], [0, 2, 2], [0, 0, 0]],
        confidence=[[0.95, 0.95, 0.7], [0.95, 0.7, 0.4], [0.95, 0.4, 0.3], [0.6, 0.55, 0.5]],
    )
    projection = project_states(clf, np.arange(4), num_blocks=3, tc=0.9, certain_below=0.5)
    # 0: both blocks have an action >= T_c. 1: block 1's best is 0.7, in doubt. 2: block 2's best
    # is 0.4, clearly absent. 3: block 0's best is 0.6, in doubt (its key falls back to all).
    np.testing.assert_array_equal(projection.certain, [True, False, True, False])
    np.testing.assert_array_equal(
        projection.membership, [[True, True, False], [True, False, False], [True, False, False], [True, False, False]]
    )
    np.testing.assert_allclose(projection.confidence, [0.7, 0.4, 0.3, 0.5])
    assert project_states(clf, np.arange(4), num_blocks=3, tc=0.9).certain.all()  # not asked: not computed
    # A lower bound of 0.3 makes block 2 of state 2 in doubt; one of 0.75 makes block 1 of state 1 absent.
    np.testing.assert_array_equal(project_states(clf, np.arange(4), 3, 0.9, certain_below=0.3).certain[2], False)
    np.testing.assert_array_equal(project_states(clf, np.arange(4), 3, 0.9, certain_below=0.75).certain[:2], True)


def test_ta_counts_certain_counts_keys_whose_weak_blocks_are_clearly_absent():
    store = chain_store()
    # STAY's block predicted at 0.3: clearly absent, so every live key is certain (and lacks it).
    absent = lambda: Dimmed(tree(), dim=[STAY], conf=0.3)  # noqa: E731
    certain = online_partition_iteration(store, absent, OPIConfig(tc=0.9, ta_counts="certain"), seed=0)
    confident = online_partition_iteration(store, absent, OPIConfig(tc=0.9, ta_counts="confident"), seed=0)
    assert certain.num_blocks > 2  # counted: splits pass T_a
    assert confident.num_blocks == 2  # the min-confidence rule counts none of them
    # STAY's block at 0.7: in doubt in every live key, so nothing counts and nothing splits.
    doubt = lambda: Dimmed(tree(), dim=[STAY], conf=0.7)  # noqa: E731
    assert online_partition_iteration(store, doubt, OPIConfig(tc=0.9, ta_counts="certain"), seed=0).num_blocks == 2
    # With every prediction confident, "certain" finds the paper's partition.
    plain = online_partition_iteration(store, tree, OPIConfig(ta_counts="certain"), seed=0)
    assert groups(pair_blocks(store, plain.block_labels)) == CHAIN_PARTITION


def test_diagnose_sees_every_iteration_and_joins_the_trace():
    store = chain_store()
    seen = []

    def diagnose(view):
        seen.append(view)
        assert view.next_membership.shape == (len(store), view.num_blocks)
        assert not view.next_membership[view.goal].any() and view.next_membership[~view.goal].any(axis=1).all()
        return {"live_keys": float((~view.goal).sum()), "blocks_seen": float(len(np.unique(view.labels)))}

    result = online_partition_iteration(store, tree, OPIConfig(), seed=0, diagnose=diagnose)
    assert [v.iteration for v in seen] == [e["iteration"] for e in result.trace]
    assert [e["blocks_seen"] for e in result.trace] == [v.num_blocks for v in seen]
    assert all(e["live_keys"] == float((~store.terminated).sum()) for e in result.trace)


def test_fixed_labels_fit_one_classifier_and_split_nothing():
    store = chain_store()
    truth = online_partition_iteration(store, tree, OPIConfig(), seed=0)
    fixed = online_partition_iteration(store, tree, OPIConfig(), seed=0, fixed_labels=truth.block_labels)
    np.testing.assert_array_equal(fixed.block_labels, truth.block_labels)
    assert len(fixed.trace) == 1 and fixed.stop_reason == "fixed" and fixed.converged
    np.testing.assert_array_equal(fixed.keys[fixed.next_keys], truth.keys[truth.next_keys])
    np.testing.assert_allclose(fixed.block_rewards, truth.block_rewards)
    with pytest.raises(ValueError, match="fixed_labels must be"):
        online_partition_iteration(store, tree, OPIConfig(), seed=0, fixed_labels=truth.block_labels[:-1])
