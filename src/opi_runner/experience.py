"""Columnar experience (one ``.npz`` file per dataset) and the uniform random collector.

The OPI dataset of the paper is a set of transitions ``(s, a, r, s', terminated)``
(Section 5.1: the last 20 000 transitions of the DQN's replay buffer, or uniform random
experience for the simple environments). :class:`TransitionStore` keeps them as numpy
columns; observations may be arrays or dicts of arrays (Gymnasium ``Dict`` spaces).
"""

from __future__ import annotations

import json
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from opi_runner.progress import progress_bar
from opi_runner.spaces_util import Observations, obs_concat, obs_len, obs_stack, obs_take

FORMAT_VERSION = 1

_COLUMNS = ("actions", "rewards", "terminated", "truncated", "is_start")
_DTYPES = {
    "actions": np.int64,
    "rewards": np.float32,
    "terminated": np.bool_,
    "truncated": np.bool_,
    "is_start": np.bool_,
}
_OBS_COLUMNS = ("observations", "next_observations")
_VERSION_KEY = "__format_version__"
_META_KEY = "__meta__"

#: ``policy(observation, rng) -> action``: the exploration hook of :func:`collect_random`.
Policy = Callable[[Any, np.random.Generator], int]


class DatasetError(ValueError):
    """A dataset file that cannot be used: corrupt, incomplete, of another version or env."""


@dataclass
class TransitionStore:
    """A batch of transitions as numpy columns.

    :param observations: ``(n, ...)`` array or dict of such arrays: the state of each transition.
    :param actions: ``(n,)`` int64 action taken.
    :param rewards: ``(n,)`` float32 reward received.
    :param next_observations: like ``observations``: the state reached.
    :param terminated: ``(n,)`` bool: the next state is terminal (the goal).
    :param truncated: ``(n,)`` bool: the episode was cut by the time limit after this step.
    :param is_start: ``(n,)`` bool: the state was the first of an episode.
    :param labels: optional ``(n,)`` int64 ground-truth label of the ``(state, action)``
        pair, ``-1`` where unknown.
    :param next_layouts: optional ``(n, ...)`` int16 exact description of every next state, as
        the env gives it in ``info["layout"]`` (the pucks world: one row per puck), so that ground
        truth can be derived from a dataset after it was collected.
    :param env_id: Gymnasium id of the env the experience comes from, if known.
    :param env_kwargs: keyword arguments the env was made with (JSON-serialisable).
    :param metadata: free-form JSON-serialisable information (who collected it, how).
    """

    observations: Observations
    actions: np.ndarray
    rewards: np.ndarray
    next_observations: Observations
    terminated: np.ndarray
    truncated: np.ndarray
    is_start: np.ndarray
    labels: np.ndarray | None = None
    next_layouts: np.ndarray | None = None
    env_id: str | None = None
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in _COLUMNS:
            setattr(self, name, np.asarray(getattr(self, name), dtype=_DTYPES[name]).reshape(-1))
        self.observations = _as_obs(self.observations)
        self.next_observations = _as_obs(self.next_observations)
        if self.labels is not None:
            self.labels = np.asarray(self.labels, dtype=np.int64).reshape(-1)
        if self.next_layouts is not None:
            self.next_layouts = np.asarray(self.next_layouts, dtype=np.int16)
        lengths = {name: len(getattr(self, name)) for name in _COLUMNS}
        lengths.update({name: obs_len(getattr(self, name)) for name in _OBS_COLUMNS})
        if self.labels is not None:
            lengths["labels"] = len(self.labels)
        if self.next_layouts is not None:
            lengths["next_layouts"] = len(self.next_layouts)
        if len(set(lengths.values())) > 1:
            raise ValueError(f"TransitionStore: columns differ in length: {lengths}")
        if _obs_layout(self.observations) != _obs_layout(self.next_observations):
            raise ValueError("TransitionStore: observations and next_observations differ in layout")

    # ----------------------------------------------------------------- construction
    @classmethod
    def from_lists(
        cls,
        observations: Sequence[Any],
        actions: Sequence[int],
        rewards: Sequence[float],
        next_observations: Sequence[Any],
        terminated: Sequence[bool],
        truncated: Sequence[bool] | None = None,
        is_start: Sequence[bool] | None = None,
        labels: Sequence[int] | None = None,
        **kwargs: Any,
    ) -> TransitionStore:
        """Build a store from per-transition lists (single observations are stacked).

        ``truncated`` defaults to all False and ``is_start`` to "first transition, and every
        transition after a terminated or truncated one".
        """
        n = len(actions)
        if n == 0:
            raise ValueError("TransitionStore.from_lists: no transitions")
        terminated = np.asarray(terminated, dtype=bool)
        truncated = np.zeros(n, dtype=bool) if truncated is None else np.asarray(truncated, dtype=bool)
        if is_start is None:
            done = terminated | truncated
            is_start = np.concatenate([[True], done[:-1]])
        return cls(
            observations=obs_stack(list(observations)),
            actions=np.asarray(actions),
            rewards=np.asarray(rewards),
            next_observations=obs_stack(list(next_observations)),
            terminated=terminated,
            truncated=truncated,
            is_start=np.asarray(is_start, dtype=bool),
            labels=None if labels is None else np.asarray(labels),
            **kwargs,
        )

    @classmethod
    def concatenate(cls, stores: Sequence[TransitionStore]) -> TransitionStore:
        """One store holding the transitions of ``stores`` in order.

        Labels are kept when every store has them; env id and kwargs come from the first
        store (``ValueError`` when the stores name different env ids).
        """
        if not stores:
            raise ValueError("TransitionStore.concatenate: no stores")
        ids = {s.env_id for s in stores if s.env_id is not None}
        if len(ids) > 1:
            raise ValueError(f"TransitionStore.concatenate: stores come from different envs {sorted(ids)}")
        labels = None
        if all(s.labels is not None for s in stores):
            labels = np.concatenate([s.labels for s in stores])
        layouts = None
        if all(s.next_layouts is not None for s in stores):
            layouts = np.concatenate([s.next_layouts for s in stores])
        return cls(
            observations=obs_concat([s.observations for s in stores]),
            actions=np.concatenate([s.actions for s in stores]),
            rewards=np.concatenate([s.rewards for s in stores]),
            next_observations=obs_concat([s.next_observations for s in stores]),
            terminated=np.concatenate([s.terminated for s in stores]),
            truncated=np.concatenate([s.truncated for s in stores]),
            is_start=np.concatenate([s.is_start for s in stores]),
            labels=labels,
            next_layouts=layouts,
            env_id=stores[0].env_id,
            env_kwargs=dict(stores[0].env_kwargs),
            metadata=dict(stores[0].metadata),
        )

    def __add__(self, other: TransitionStore) -> TransitionStore:
        return TransitionStore.concatenate([self, other])

    # ----------------------------------------------------------------- access
    def __len__(self) -> int:
        return len(self.actions)

    def take(self, index: Any) -> TransitionStore:
        """A new store with the transitions selected by ``index`` (slice, mask or indices)."""
        if isinstance(index, (int, np.integer)):
            index = [int(index)]
        return TransitionStore(
            observations=obs_take(self.observations, index),
            actions=self.actions[index],
            rewards=self.rewards[index],
            next_observations=obs_take(self.next_observations, index),
            terminated=self.terminated[index],
            truncated=self.truncated[index],
            is_start=self.is_start[index],
            labels=None if self.labels is None else self.labels[index],
            next_layouts=None if self.next_layouts is None else self.next_layouts[index],
            env_id=self.env_id,
            env_kwargs=dict(self.env_kwargs),
            metadata=dict(self.metadata),
        )

    def last(self, n: int) -> TransitionStore:
        """The last ``n`` transitions (all of them when the store holds fewer)."""
        if n < 0:
            raise ValueError(f"TransitionStore.last: n must be >= 0, got {n}")
        return self.take(slice(max(len(self) - n, 0), len(self)))

    # ----------------------------------------------------------------- files
    def save(self, path: str | Path) -> Path:
        """Write the store to one ``.npz`` file (format version and metadata included)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays: dict[str, np.ndarray] = {name: getattr(self, name) for name in _COLUMNS}
        for name in _OBS_COLUMNS:
            value = getattr(self, name)
            if isinstance(value, dict):
                arrays.update({f"{name}.{key}": column for key, column in value.items()})
            else:
                arrays[name] = value
        if self.labels is not None:
            arrays["labels"] = self.labels
        if self.next_layouts is not None:
            arrays["next_layouts"] = self.next_layouts
        meta = {
            "env_id": self.env_id,
            "env_kwargs": self.env_kwargs,
            "metadata": self.metadata,
            "observation_layout": _obs_layout(self.observations),
        }
        arrays[_VERSION_KEY] = np.array(FORMAT_VERSION, dtype=np.int64)
        arrays[_META_KEY] = np.array(json.dumps(meta, default=str))
        # np.savez appends ".npz" to names without it; write through a handle to keep the name.
        with open(path, "wb") as handle:
            np.savez_compressed(handle, **arrays)
        return path

    @classmethod
    def load(cls, path: str | Path, expect_env_id: str | None = None) -> TransitionStore:
        """Read a store written by :meth:`save`.

        :param expect_env_id: when given, the file must have been collected in this env.
        :raises FileNotFoundError: no such file.
        :raises DatasetError: the file is corrupt or truncated, lacks a column, has columns of
            different lengths, another format version, or another env id.
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"dataset file {path} does not exist")
        try:
            with np.load(path, allow_pickle=False) as archive:
                arrays = {key: archive[key] for key in archive.files}
        except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError) as exc:
            raise DatasetError(f"dataset file {path} is corrupt or truncated: {exc}") from exc
        except Exception as exc:  # zlib.error and friends from a damaged member
            raise DatasetError(f"dataset file {path} is corrupt or truncated: {exc!r}") from exc

        if _VERSION_KEY not in arrays or _META_KEY not in arrays:
            raise DatasetError(f"dataset file {path} is not an opi-runner dataset (no format version)")
        version = int(arrays.pop(_VERSION_KEY))
        if version != FORMAT_VERSION:
            raise DatasetError(
                f"dataset file {path} has format version {version}; this code reads version {FORMAT_VERSION}"
            )
        try:
            meta = json.loads(str(arrays.pop(_META_KEY)))
        except json.JSONDecodeError as exc:
            raise DatasetError(f"dataset file {path} has unreadable metadata: {exc}") from exc
        env_id = meta.get("env_id")
        if expect_env_id is not None and env_id != expect_env_id:
            raise DatasetError(f"dataset file {path} was collected in env {env_id!r}, expected {expect_env_id!r}")

        layout = meta.get("observation_layout", "array")
        columns: dict[str, Any] = {}
        for name in _COLUMNS:
            if name not in arrays:
                raise DatasetError(f"dataset file {path} lacks the column {name!r}")
            columns[name] = arrays[name]
        for name in _OBS_COLUMNS:
            if layout == "array":
                if name not in arrays:
                    raise DatasetError(f"dataset file {path} lacks the column {name!r}")
                columns[name] = arrays[name]
            else:
                missing = [key for key in layout if f"{name}.{key}" not in arrays]
                if missing:
                    raise DatasetError(f"dataset file {path} lacks the column(s) {[f'{name}.{k}' for k in missing]}")
                columns[name] = {key: arrays[f"{name}.{key}"] for key in layout}
        try:
            return cls(
                **columns,
                labels=arrays.get("labels"),
                next_layouts=arrays.get("next_layouts"),
                env_id=env_id,
                env_kwargs=meta.get("env_kwargs") or {},
                metadata=meta.get("metadata") or {},
            )
        except ValueError as exc:
            raise DatasetError(f"dataset file {path}: {exc}") from exc


def _as_obs(value: Observations) -> Observations:
    if isinstance(value, dict):
        return {str(key): np.asarray(column) for key, column in value.items()}
    return np.asarray(value)


def _obs_layout(batch: Observations) -> str | list[str]:
    """``"array"`` or the sorted keys of a dict batch (stored so ``load`` can rebuild it)."""
    return sorted(batch) if isinstance(batch, dict) else "array"


def _json_safe(value: Any) -> Any:
    """``value`` round-tripped through JSON (non-serialisable leaves become strings)."""
    return json.loads(json.dumps(value, default=str))


def collect_random(
    env: gym.Env,
    steps: int,
    seed: int,
    progress: bool = False,
    policy: Policy | None = None,
) -> TransitionStore:
    """Collect ``steps`` transitions with a uniform random policy (or ``policy``).

    The env is reset with ``seed`` once and again (unseeded, so its RNG runs on) after every
    terminated or truncated step. ``info["action_label"]``, when the env provides it, is the
    ground-truth label of the ``(state, action)`` pair and goes to ``labels``.

    :param env: an env with a ``Discrete`` action space.
    :param steps: number of transitions to collect (>= 1).
    :param seed: seeds the env's first reset and the action choices.
    :param progress: show a tqdm bar (only on a terminal: opi_runner.progress).
    :param policy: ``policy(observation, rng) -> action``; default uniform over actions.
    :raises ValueError: a non-Discrete action space or ``steps < 1``.
    """
    if not isinstance(env.action_space, gym.spaces.Discrete):
        raise ValueError(f"collect_random: the action space must be Discrete, got {env.action_space}")
    if steps < 1:
        raise ValueError(f"collect_random: steps must be >= 1, got {steps}")
    rng = np.random.default_rng(seed)
    num_actions, start = int(env.action_space.n), int(env.action_space.start)

    observations, next_observations, actions, rewards = [], [], [], []
    terminated, truncated, is_start, labels, layouts = [], [], [], [], []
    any_label = False
    obs, _ = env.reset(seed=seed)
    first = True
    with progress_bar(total=steps, enabled=progress, desc="collect") as bar:
        for _ in range(steps):
            if policy is None:
                action = start + int(rng.integers(num_actions))
            else:
                action = int(policy(obs, rng))
            next_obs, reward, term, trunc, info = env.step(action)
            label = info.get("action_label")
            any_label |= label is not None
            observations.append(obs)
            next_observations.append(next_obs)
            actions.append(action)
            rewards.append(float(reward))
            terminated.append(bool(term))
            truncated.append(bool(trunc))
            is_start.append(first)
            labels.append(-1 if label is None else int(label))
            layouts.append(info.get("layout"))
            first = False
            if term or trunc:
                obs, _ = env.reset()
                first = True
            else:
                obs = next_obs
            bar.update(1)

    spec = getattr(env, "spec", None)
    return TransitionStore(
        observations=obs_stack(observations),
        actions=np.asarray(actions),
        rewards=np.asarray(rewards),
        next_observations=obs_stack(next_observations),
        terminated=np.asarray(terminated),
        truncated=np.asarray(truncated),
        is_start=np.asarray(is_start),
        labels=np.asarray(labels) if any_label else None,
        next_layouts=np.stack(layouts) if all(layout is not None for layout in layouts) else None,
        env_id=None if spec is None else spec.id,
        env_kwargs={} if spec is None else _json_safe(dict(spec.kwargs)),
        metadata={"collector": "random" if policy is None else "policy", "seed": seed, "steps": steps},
    )
