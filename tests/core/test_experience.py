"""TransitionStore: files, slicing, concatenation; the random collector."""

from __future__ import annotations

import json
import zipfile

import gymnasium as gym
import numpy as np
import pytest

import opi_runner  # noqa: F401  (registers the opi/ envs)
from opi_runner.experience import FORMAT_VERSION, DatasetError, TransitionStore, collect_random


def _frozen_lake() -> gym.Env:
    return gym.make("FrozenLake-v1", is_slippery=False)


def _dict_store(n: int = 7, size: int = 5) -> TransitionStore:
    rng = np.random.default_rng(3)
    obs = {"image": rng.random((n, 1, size, size), dtype=np.float32), "hand": rng.integers(0, 2, n)}
    nxt = {"image": rng.random((n, 1, size, size), dtype=np.float32), "hand": rng.integers(0, 2, n)}
    return TransitionStore(
        observations=obs,
        actions=rng.integers(0, size * size, n),
        rewards=rng.choice([0.0, 10.0], n),
        next_observations=nxt,
        terminated=rng.random(n) < 0.3,
        truncated=np.zeros(n, bool),
        is_start=rng.random(n) < 0.5,
        labels=rng.integers(-1, 4, n),
        env_id="opi/PucksStack2-v0",
        env_kwargs={"size": size},
        metadata={"source": "test"},
    )


def _assert_same(a: TransitionStore, b: TransitionStore) -> None:
    for name in ("actions", "rewards", "terminated", "truncated", "is_start"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert getattr(a, name).dtype == getattr(b, name).dtype
    for name in ("observations", "next_observations"):
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, dict):
            assert sorted(x) == sorted(y)
            for key in x:
                np.testing.assert_array_equal(x[key], y[key])
                assert x[key].dtype == y[key].dtype
        else:
            np.testing.assert_array_equal(x, y)
    if a.labels is None:
        assert b.labels is None
    else:
        np.testing.assert_array_equal(a.labels, b.labels)
    assert (a.env_id, a.env_kwargs, a.metadata) == (b.env_id, b.env_kwargs, b.metadata)


def test_round_trip_array_observations(tmp_path):
    store = collect_random(_frozen_lake(), 300, seed=0)
    path = store.save(tmp_path / "fl.npz")
    assert path == tmp_path / "fl.npz" and path.is_file()
    loaded = TransitionStore.load(path, expect_env_id="FrozenLake-v1")
    _assert_same(store, loaded)
    assert loaded.env_kwargs["is_slippery"] is False


def test_round_trip_dict_observations(tmp_path):
    store = _dict_store()
    loaded = TransitionStore.load(store.save(tmp_path / "d.npz"))
    _assert_same(store, loaded)


def test_dtypes_are_normalised():
    store = TransitionStore.from_lists(
        observations=[0, 1], actions=[1, 2], rewards=[0, 1], next_observations=[1, 2], terminated=[0, 1]
    )
    assert store.actions.dtype == np.int64 and store.rewards.dtype == np.float32
    assert store.terminated.dtype == bool and store.truncated.dtype == bool
    np.testing.assert_array_equal(store.is_start, [True, False])
    assert store.labels is None


def test_from_lists_start_flags_follow_episode_ends():
    store = TransitionStore.from_lists(
        observations=[0, 1, 0, 1],
        actions=[0, 0, 0, 0],
        rewards=[0, 1, 0, 0],
        next_observations=[1, 2, 1, 2],
        terminated=[False, True, False, False],
        truncated=[False, False, True, False],
    )
    np.testing.assert_array_equal(store.is_start, [True, False, True, True])


def test_columns_of_different_lengths_rejected():
    with pytest.raises(ValueError, match="differ in length"):
        TransitionStore(
            observations=np.zeros(3),
            actions=np.zeros(3),
            rewards=np.zeros(2),
            next_observations=np.zeros(3),
            terminated=np.zeros(3),
            truncated=np.zeros(3),
            is_start=np.zeros(3),
        )


def test_last_take_and_concatenate():
    store = collect_random(_frozen_lake(), 50, seed=1)
    tail = store.last(20)
    assert len(tail) == 20
    np.testing.assert_array_equal(tail.actions, store.actions[-20:])
    np.testing.assert_array_equal(tail.next_observations, store.next_observations[-20:])
    assert len(store.last(500)) == 50
    assert len(store.last(0)) == 0
    with pytest.raises(ValueError, match="n must be >= 0"):
        store.last(-1)
    both = TransitionStore.concatenate([store.take(slice(0, 30)), store.take(slice(30, 50))])
    _assert_same(store, both)
    _assert_same(store, store.take(slice(0, 30)) + store.take(slice(30, 50)))


def test_concatenate_dict_observations_and_labels():
    a, b = _dict_store(4), _dict_store(3)
    both = a + b
    assert len(both) == 7
    np.testing.assert_array_equal(
        both.observations["hand"], np.concatenate([a.observations["hand"], b.observations["hand"]])
    )
    np.testing.assert_array_equal(both.labels, np.concatenate([a.labels, b.labels]))


def test_concatenate_different_envs_rejected():
    a = _dict_store(3)
    b = _dict_store(3)
    b.env_id = "opi/PucksStack3-v0"
    with pytest.raises(ValueError, match="different envs"):
        a + b


@pytest.mark.parametrize("keep", [0.5, 0.9])
def test_truncated_file_raises_dataset_error(tmp_path, keep):
    path = _dict_store().save(tmp_path / "t.npz")
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(DatasetError, match="t.npz"):
        TransitionStore.load(path)


def test_garbage_file_raises_dataset_error(tmp_path):
    path = tmp_path / "garbage.npz"
    path.write_bytes(np.random.default_rng(0).bytes(1000))
    with pytest.raises(DatasetError, match="garbage.npz.*corrupt"):
        TransitionStore.load(path)


def test_missing_file_raises_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing.npz"):
        TransitionStore.load(tmp_path / "nothing.npz")


def _rewrite(path, tmp_path, change):
    """Copy of the npz at ``path`` with ``change(arrays)`` applied."""
    with np.load(path) as archive:
        arrays = {key: archive[key] for key in archive.files}
    change(arrays)
    out = tmp_path / "changed.npz"
    np.savez(out, **arrays)
    return out


def test_missing_column_raises(tmp_path):
    path = collect_random(_frozen_lake(), 30, seed=0).save(tmp_path / "a.npz")
    changed = _rewrite(path, tmp_path, lambda arrays: arrays.pop("rewards"))
    with pytest.raises(DatasetError, match="changed.npz.*'rewards'"):
        TransitionStore.load(changed)


def test_missing_dict_observation_column_raises(tmp_path):
    path = _dict_store().save(tmp_path / "a.npz")
    changed = _rewrite(path, tmp_path, lambda arrays: arrays.pop("next_observations.hand"))
    with pytest.raises(DatasetError, match="next_observations.hand"):
        TransitionStore.load(changed)


def test_columns_of_different_lengths_in_file_raise(tmp_path):
    path = collect_random(_frozen_lake(), 30, seed=0).save(tmp_path / "a.npz")
    changed = _rewrite(path, tmp_path, lambda arrays: arrays.update(actions=arrays["actions"][:-1]))
    with pytest.raises(DatasetError, match="differ in length"):
        TransitionStore.load(changed)


def test_wrong_version_raises(tmp_path):
    path = collect_random(_frozen_lake(), 30, seed=0).save(tmp_path / "a.npz")
    changed = _rewrite(path, tmp_path, lambda arrays: arrays.update(__format_version__=np.array(FORMAT_VERSION + 1)))
    with pytest.raises(DatasetError, match=f"format version {FORMAT_VERSION + 1}"):
        TransitionStore.load(changed)


def test_foreign_npz_raises(tmp_path):
    path = tmp_path / "foreign.npz"
    np.savez(path, x=np.zeros(3))
    with pytest.raises(DatasetError, match="not an opi-runner dataset"):
        TransitionStore.load(path)


def test_mismatched_env_id_raises(tmp_path):
    path = collect_random(_frozen_lake(), 30, seed=0).save(tmp_path / "a.npz")
    with pytest.raises(DatasetError, match="a.npz.*'FrozenLake-v1'.*'opi/BlocksWorld-v0'"):
        TransitionStore.load(path, expect_env_id="opi/BlocksWorld-v0")


def test_saved_file_is_one_zip_with_version_and_meta(tmp_path):
    path = _dict_store().save(tmp_path / "a.npz")
    with zipfile.ZipFile(path) as archive:
        names = set(archive.namelist())
    assert {"__format_version__.npy", "__meta__.npy", "observations.image.npy", "actions.npy"} <= names
    with np.load(path) as archive:
        meta = json.loads(str(archive["__meta__"]))
    assert meta["env_id"] == "opi/PucksStack2-v0" and meta["observation_layout"] == ["hand", "image"]


# ------------------------------------------------------------------ collector
def test_collect_random_episode_structure():
    env = _frozen_lake()
    store = collect_random(env, 400, seed=0)
    assert len(store) == 400
    done = store.terminated | store.truncated
    # A new episode starts right after every end, and only there.
    np.testing.assert_array_equal(store.is_start[1:], done[:-1])
    assert store.is_start[0]
    # Inside an episode, a transition starts where the previous one ended.
    inside = ~store.is_start[1:]
    np.testing.assert_array_equal(store.observations[1:][inside], store.next_observations[:-1][inside])
    assert set(np.unique(store.actions)) == {0, 1, 2, 3}
    assert store.terminated.any()
    assert store.labels is None  # FrozenLake gives no action labels


def test_collect_random_is_seeded():
    a = collect_random(_frozen_lake(), 200, seed=5)
    b = collect_random(_frozen_lake(), 200, seed=5)
    c = collect_random(_frozen_lake(), 200, seed=6)
    _assert_same(a, b)
    assert not np.array_equal(a.actions, c.actions)


def test_collect_random_rejects_continuous_actions():
    with pytest.raises(ValueError, match="Discrete"):
        collect_random(gym.make("Pendulum-v1"), 10, seed=0)


def test_collect_random_rejects_no_steps():
    with pytest.raises(ValueError, match="steps must be >= 1"):
        collect_random(_frozen_lake(), 0, seed=0)


class _LabelledEnv(gym.Env):
    """Walk on 0..3; info["action_label"] = action + 10 except for action 2."""

    observation_space = gym.spaces.Discrete(4)
    action_space = gym.spaces.Discrete(3)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = 0
        return self.state, {}

    def step(self, action):
        self.state = (self.state + 1) % 4
        info = {} if action == 2 else {"action_label": action + 10}
        return self.state, 0.0, self.state == 3, False, info


def test_collect_random_records_action_labels():
    store = collect_random(_LabelledEnv(), 100, seed=0)
    expected = np.where(store.actions == 2, -1, store.actions + 10)
    np.testing.assert_array_equal(store.labels, expected)


def test_collect_random_policy_hook():
    seen = []

    def always_one(obs, rng):
        assert isinstance(rng, np.random.Generator)
        seen.append(obs)
        return 1

    store = collect_random(_LabelledEnv(), 20, seed=0, policy=always_one)
    np.testing.assert_array_equal(store.actions, 1)
    np.testing.assert_array_equal(np.asarray(seen), store.observations)
    assert store.metadata["collector"] == "policy"


def test_next_layouts_round_trip_take_and_concatenate(tmp_path):
    from opi_runner.envs.pucks_world import PucksWorldEnv

    store = collect_random(PucksWorldEnv(task="stack", num_pucks=3, num_cells=2), 60, seed=0)
    assert store.next_layouts is not None and store.next_layouts.shape == (60, 3, 5)
    loaded = TransitionStore.load(store.save(tmp_path / "p.npz"))
    np.testing.assert_array_equal(loaded.next_layouts, store.next_layouts)
    np.testing.assert_array_equal(store.take(slice(5, 9)).next_layouts, store.next_layouts[5:9])
    both = TransitionStore.concatenate([store, store.last(10)])
    np.testing.assert_array_equal(both.next_layouts[-10:], store.next_layouts[-10:])
    assert collect_random(_frozen_lake(), 20, seed=0).next_layouts is None  # envs without layouts
