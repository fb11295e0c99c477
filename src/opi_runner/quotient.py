"""The quotient MDP induced by an OPI partition (Definition 6 of the paper; Definition 7 is
the homomorphism onto it), planning in it, and acting with it in the real MDP (SPEC 4).

Abstract states are the distinct state keys (sets of blocks) seen in the data, the goal key
included; the abstract actions of a state are the blocks in its key; block ``b`` leads to
the key most of its transitions' next states have (majority vote: OPI assumes determinism)
and pays the block's reward; the goal is absorbing. ``Q(b) = R(b) + gamma * V(next(b))``
depends only on the block, so a state whose key never appeared in the data can still act.

For stochastic dynamics (beyond the paper; OPI with ``split="test"``) the quotient MDP is
probabilistic instead: ``P(k | b)`` is the fraction of block ``b``'s transitions whose next
state has key ``k`` (the maximum-likelihood estimate from counts), ``R(b)`` the block's mean
reward, and ``Q(b) = R(b) + gamma * sum_k P(k | b) V(k)``.

Per abstract state and block (beyond the paper, ``plan.quotient=state_block``): where the
partition is not exactly a homomorphism, one block's transitions lead to different keys from
different abstract states. A "do nothing" of a state that cannot reach the goal shares the block
of the picks that lead to states that can, and the paper's quotient then credits it with their
value (by majority vote or by counts), so the policy waits in place. With the key of every
transition's *state* known, ``P(k' | k, b)`` is estimated per abstract state-action pair from its
own transitions (pairs without any fall back to ``P(k' | b)``), and
``Q(k, b) = R(b) + gamma * sum_k' P(k' | k, b) V(k')``. On a homomorphism every pair of a block
leads to one key and both quotients plan alike.
"""

from __future__ import annotations

import bisect
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol, Self

import gymnasium as gym
import numpy as np

from opi_runner.classifiers.base import StateActionClassifier
from opi_runner.episodes import episode_success
from opi_runner.opi import OPIResult
from opi_runner.progress import progress_bar


class QuotientMDP:
    """A deterministic abstract MDP over state keys and state-action blocks.

    :param keys: ``(m, K)`` bool: row k holds the blocks (abstract actions) of state k.
    :param block_next: ``(K,)`` int64 abstract state each block leads to.
    :param block_rewards: ``(K,)`` reward of each block.
    :param goal_state: id of the absorbing goal state, -1 when there is none.
    :param start_states: ids of the abstract states episodes start in.
    :param block_transitions: ``(K, m)`` probability of each abstract next state per block
        (rows sum to 1): a probabilistic quotient MDP; None (default) for the deterministic
        one of ``block_next``. With it, ``block_next`` should be each row's most likely state.
    :param pair_counts: ``(m, K, m)`` transition counts from each (abstract state, block) pair
        to each abstract next state (module docstring); enables :meth:`pair_value_iteration`.
    """

    def __init__(
        self,
        keys: np.ndarray,
        block_next: np.ndarray,
        block_rewards: np.ndarray,
        goal_state: int = -1,
        start_states: np.ndarray | None = None,
        block_transitions: np.ndarray | None = None,
        pair_counts: np.ndarray | None = None,
    ) -> None:
        self.keys = np.asarray(keys, dtype=bool)
        self.block_next = np.asarray(block_next, dtype=np.int64)
        self.block_rewards = np.asarray(block_rewards, dtype=np.float64)
        self.goal_state = int(goal_state)
        self.start_states = np.zeros(0, np.int64) if start_states is None else np.asarray(start_states, np.int64)
        m, k = self.keys.shape
        if self.block_next.shape != (k,) or self.block_rewards.shape != (k,):
            raise ValueError(f"QuotientMDP: keys cover {k} blocks but block_next/block_rewards disagree")
        if k and (self.block_next.min() < 0 or self.block_next.max() >= m):
            raise ValueError(f"QuotientMDP: block_next must lie in [0, {m})")
        if not -1 <= self.goal_state < m:
            raise ValueError(f"QuotientMDP: goal_state must be -1 or in [0, {m}), got {goal_state}")
        if block_transitions is not None:
            block_transitions = np.asarray(block_transitions, dtype=np.float64)
            if block_transitions.shape != (k, m) or not np.allclose(block_transitions.sum(axis=1), 1.0):
                raise ValueError(f"QuotientMDP: block_transitions must be ({k}, {m}) with rows summing to 1")
        self.block_transitions = block_transitions
        if pair_counts is not None:
            pair_counts = np.asarray(pair_counts, dtype=np.float64)
            if pair_counts.shape != (m, k, m) or (pair_counts < 0).any():
                raise ValueError(f"QuotientMDP: pair_counts must be ({m}, {k}, {m}) counts >= 0")
        self.pair_counts = pair_counts
        self._index = {row.tobytes(): i for i, row in enumerate(self.keys)}

    @classmethod
    def from_partition(
        cls,
        result: OPIResult,
        probabilistic: bool | None = None,
        state_keys: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> QuotientMDP:
        """The quotient MDP of an OPI partition.

        :param probabilistic: estimate ``P(k | b)`` from the transition counts (stochastic
            dynamics) instead of taking each block's majority next state; None (default):
            probabilistic exactly when the partition was found with ``split="test"``.
        :param state_keys: ``(keys, state_key)`` from :func:`project_state_keys`: the key table
            (``result.keys`` first) and the key of every transition's state; adds the counts
            of :meth:`pair_value_iteration`.
        """
        keys, pair_counts = result.keys, None
        if state_keys is not None:
            keys, of_state = state_keys
            if not np.array_equal(keys[: len(result.keys)], result.keys):
                raise ValueError("state_keys: the key table must start with the partition's keys")
        m, k = keys.shape
        votes = np.bincount(result.block_labels * m + result.next_keys, minlength=k * m).reshape(k, m)
        if state_keys is not None:
            pair_counts = np.zeros((m, k, m))
            np.add.at(pair_counts, (of_state, result.block_labels, result.next_keys), 1.0)
        starts = np.unique(result.start_keys[result.start_keys >= 0])
        if probabilistic is None:
            probabilistic = result.split == "test"
        transitions = votes / np.maximum(votes.sum(axis=1, keepdims=True), 1) if probabilistic else None
        return cls(keys, votes.argmax(axis=1), result.block_rewards, result.goal_key, starts, transitions, pair_counts)

    def _expected_next(self, values: np.ndarray) -> np.ndarray:
        """``E[V(next state)]`` of every block."""
        if self.block_transitions is None:
            return values[self.block_next]
        return self.block_transitions @ values

    # ----------------------------------------------------------------- structure
    @property
    def num_states(self) -> int:
        """Number of abstract states (the goal included)."""
        return int(self.keys.shape[0])

    @property
    def num_blocks(self) -> int:
        """Number of state-action blocks (abstract actions over all states)."""
        return int(self.keys.shape[1])

    @property
    def num_abstract_actions(self) -> int:
        """Number of (abstract state, block) pairs: the abstract actions of Definition 6."""
        return int(self.keys.sum())

    def state_actions(self, state: int) -> np.ndarray:
        """Blocks available in abstract state ``state``."""
        return np.flatnonzero(self.keys[state])

    def state_of_key(self, membership: np.ndarray) -> int:
        """Abstract state with this set of blocks, -1 when no state has it."""
        return self._index.get(np.asarray(membership, dtype=bool).tobytes(), -1)

    # ----------------------------------------------------------------- planning
    def _solve(
        self, rewards: np.ndarray, absorbing: np.ndarray, gamma: float, tol: float, max_iterations: int
    ) -> np.ndarray:
        if not 0.0 <= gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {gamma}")
        if tol <= 0:
            raise ValueError(f"tol must be > 0, got {tol}")
        q = np.zeros(self.num_blocks)
        for _ in range(max_iterations):
            values = self.values(q)
            values[absorbing] = 0.0
            new = rewards + gamma * self._expected_next(values)
            delta = np.max(np.abs(new - q), initial=0.0)
            q = new
            if delta < tol:
                break
        return q

    def values(self, q: np.ndarray) -> np.ndarray:
        """``V(k) = max over the blocks of k of q``; 0 for a state without blocks (the goal)."""
        best = np.where(self.keys, np.asarray(q)[None, :], -np.inf).max(axis=1, initial=-np.inf)
        return np.where(np.isfinite(best), best, 0.0)

    def value_iteration(self, gamma: float = 0.99, tol: float = 1e-3, max_iterations: int = 100_000) -> np.ndarray:
        """Optimal ``Q`` of every block (reference: gamma 0.99, stop at max change < 1e-3)."""
        absorbing = np.zeros(self.num_states, dtype=bool)
        if self.goal_state >= 0:
            absorbing[self.goal_state] = True
        return self._solve(self.block_rewards, absorbing, gamma, tol, max_iterations)

    def _pair_transitions(self) -> np.ndarray:
        """``(m, K, m)`` ``P(k' | k, b)``: each pair's own counts, else its block's (all states).
        Estimated once per quotient: every option of a source plans over the same estimate."""
        cached = self.__dict__.get("_pair_estimate")
        if cached is not None:
            return cached
        if self.pair_counts is None:
            raise ValueError(
                "planning per state and block needs pair_counts (QuotientMDP.from_partition(..., state_keys=...))"
            )
        totals = self.pair_counts.sum(axis=2, keepdims=True)
        per_block = self.pair_counts.sum(axis=0)
        fallback = per_block / np.maximum(per_block.sum(axis=1, keepdims=True), 1.0)
        self._pair_estimate = np.where(totals > 0, self.pair_counts / np.maximum(totals, 1.0), fallback[None, :, :])
        return self._pair_estimate

    def _solve_pairs(
        self,
        rewards: np.ndarray,
        transitions: np.ndarray,
        absorbing: np.ndarray,
        gamma: float,
        tol: float,
        max_iterations: int,
    ) -> np.ndarray:
        if not 0.0 <= gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {gamma}")
        q = np.zeros(self.keys.shape)
        for _ in range(max_iterations):
            values = np.where(self.keys, q, -np.inf).max(axis=1, initial=-np.inf)
            values = np.where(np.isfinite(values) & ~absorbing, values, 0.0)
            new = rewards + gamma * (transitions @ values)
            delta = np.max(np.abs(new - q), initial=0.0)
            q = new
            if delta < tol:
                break
        return np.where(self.keys, q, -np.inf)

    def pair_value_iteration(self, gamma: float = 0.99, tol: float = 1e-3, max_iterations: int = 100_000) -> np.ndarray:
        """Optimal ``Q(k, b)`` of every abstract state and block of its key (module docstring),
        ``(m, K)``, -inf where ``b`` is not in ``k``'s key; needs ``pair_counts``."""
        transitions = self._pair_transitions()
        absorbing = np.zeros(self.num_states, dtype=bool)
        if self.goal_state >= 0:
            absorbing[self.goal_state] = True
        rewards = np.broadcast_to(self.block_rewards[None, :], self.keys.shape)
        return self._solve_pairs(rewards, transitions, absorbing, gamma, tol, max_iterations)

    def pair_plan_to(
        self, target_state: int, gamma: float = 0.99, tol: float = 1e-3, max_iterations: int = 100_000
    ) -> np.ndarray:
        """:meth:`plan_to` per abstract state and block: ``Q(k, b)`` for reaching ``target_state``
        (reward: the probability of stepping into it), ``(m, K)``; needs ``pair_counts``."""
        if not 0 <= target_state < self.num_states:
            raise ValueError(f"target_state must be in [0, {self.num_states}), got {target_state}")
        transitions = self._pair_transitions()
        absorbing = np.zeros(self.num_states, dtype=bool)
        absorbing[target_state] = True
        if self.goal_state >= 0:
            absorbing[self.goal_state] = True
        return self._solve_pairs(transitions[:, :, target_state], transitions, absorbing, gamma, tol, max_iterations)

    def plan_to(
        self, target_state: int, gamma: float = 0.99, tol: float = 1e-3, max_iterations: int = 100_000
    ) -> np.ndarray:
        """``Q`` of every block for reaching ``target_state``: reward 1 on the step into it,
        0 otherwise; the target and the goal are absorbing (the policy of an option)."""
        if not 0 <= target_state < self.num_states:
            raise ValueError(f"target_state must be in [0, {self.num_states}), got {target_state}")
        absorbing = np.zeros(self.num_states, dtype=bool)
        absorbing[target_state] = True
        if self.goal_state >= 0:
            absorbing[self.goal_state] = True
        if self.block_transitions is None:
            rewards = (self.block_next == target_state).astype(np.float64)
        else:  # the probability of stepping into the target
            rewards = self.block_transitions[:, target_state].copy()
        return self._solve(rewards, absorbing, gamma, tol, max_iterations)


def project_state_keys(
    result: OPIResult, observations: Any, tc: float, batch_size: int = 256
) -> tuple[np.ndarray, np.ndarray]:
    """The key of every transition's *state*, projected with the partition's final classifier
    (OPI keys only next states): ``(keys, state_key)``, the key table (``result.keys`` first,
    then keys seen only in states) and ``(n,)`` the id of each state's key. For
    :meth:`QuotientMDP.from_partition`'s ``state_keys``."""
    from opi_runner.arrays import unique_rows
    from opi_runner.opi import _distinct_states, project_states
    from opi_runner.spaces_util import obs_len

    n = obs_len(observations)
    rep, rep_of = _distinct_states(observations, np.arange(n))
    membership = project_states(result.classifier, observations, result.num_blocks, tc, batch_size, rep).membership
    known = {row.tobytes(): i for i, row in enumerate(result.keys)}
    distinct, row_of = unique_rows(membership)
    ids = np.empty(len(distinct), dtype=np.int64)
    extra = []
    for i, row in enumerate(distinct):
        ids[i] = known.setdefault(row.tobytes(), len(result.keys) + len(extra))
        if ids[i] == len(result.keys) + len(extra):
            extra.append(row)
    keys = np.concatenate([result.keys, np.asarray(extra, dtype=bool).reshape(-1, result.keys.shape[1])])
    return keys, ids[row_of][rep_of]


def _single(obs: Any) -> Any:
    """A batch of one observation."""
    if isinstance(obs, dict):
        return {key: np.asarray(value)[None] for key, value in obs.items()}
    return np.asarray(obs)[None]


class QuotientPolicy:
    """Acts in the real MDP with a quotient MDP's Q-values (SPEC 4).

    ``act`` predicts the block of every action with the classifier, keeps the predictions
    with confidence >= ``tc`` (all of them when none passes), takes the kept block with the
    highest Q (ties broken by the block's highest confidence, then its id) and samples one
    action of that block in proportion to the classifier's confidence.

    :param quotient: the quotient MDP.
    :param classifier: the classifier OPI trained on the final partition.
    :param tc: confidence threshold in [0, 1].
    :param rng: a numpy Generator or a seed.
    :param q_values: ``Q`` per block; default ``quotient.value_iteration()``. Pass
        ``quotient.plan_to(target)`` for an option's policy.
    """

    def __init__(
        self,
        quotient: QuotientMDP,
        classifier: StateActionClassifier,
        tc: float = 0.0,
        rng: np.random.Generator | int | None = None,
        q_values: np.ndarray | None = None,
        pair_q_values: np.ndarray | None = None,
    ) -> None:
        if not 0.0 <= tc <= 1.0:
            raise ValueError(f"tc must be in [0, 1], got {tc}")
        self.quotient = quotient
        self.classifier = classifier
        self.tc = float(tc)
        self.rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        self.q_values = quotient.value_iteration() if q_values is None else np.asarray(q_values, dtype=np.float64)
        if self.q_values.shape != (quotient.num_blocks,):
            raise ValueError(f"q_values must have shape ({quotient.num_blocks},), got {self.q_values.shape}")
        self.pair_q_values = None if pair_q_values is None else np.asarray(pair_q_values, dtype=np.float64)
        if self.pair_q_values is not None and self.pair_q_values.shape != quotient.keys.shape:
            raise ValueError(f"pair_q_values must have shape {quotient.keys.shape}, got {self.pair_q_values.shape}")

    @classmethod
    def from_partition(
        cls,
        result: OPIResult,
        tc: float,
        rng: np.random.Generator | int | None = None,
        gamma: float = 0.99,
        state_keys: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> Self:
        """This policy class on the quotient MDP of an OPI partition (Definition 6), with the
        Q-values of value iteration at discount ``gamma``: the plan stage's policy.

        :param state_keys: :func:`project_state_keys` of the partition's dataset: plan per
            abstract state and block (module docstring) where the state's key is known.
        """
        quotient = QuotientMDP.from_partition(result, state_keys=state_keys)
        q_values = quotient.value_iteration(gamma=gamma)
        pair_q = None if state_keys is None else quotient.pair_value_iteration(gamma=gamma)
        return cls(quotient, result.classifier, tc=tc, rng=rng, q_values=q_values, pair_q_values=pair_q)

    def predict(self, obs: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(blocks, confidence, keep)``: the ``(A,)`` predicted block and confidence of each
        action of ``obs`` and which predictions pass ``tc``."""
        blocks, confidence = self.classifier.predict_all_actions(_single(obs))
        blocks, confidence = blocks[0], confidence[0]
        keep = confidence >= self.tc
        if not keep.any():
            keep = np.ones_like(keep)
        return blocks, confidence, keep

    def abstract_state(self, obs: Any) -> int:
        """The abstract state of ``obs`` (its key's id), -1 for a key absent from the data."""
        blocks, _, keep = self.predict(obs)
        membership = np.zeros(self.quotient.num_blocks, dtype=bool)
        membership[blocks[keep]] = True
        return self.quotient.state_of_key(membership)

    def action_distribution(self, obs: Any) -> tuple[np.ndarray, np.ndarray | None]:
        """The concrete actions ``act`` samples from for ``obs`` and their probabilities
        (None: uniform): the actions of the best-Q predicted block, weighted by confidence."""
        blocks, confidence, keep = self.predict(obs)
        candidates = np.unique(blocks[keep])
        q = self.q_values[candidates]
        if self.pair_q_values is not None:
            membership = np.zeros(self.quotient.num_blocks, dtype=bool)
            membership[candidates] = True
            state = self.quotient.state_of_key(membership)
            if state >= 0:  # a key seen in the data: its own pairs' values
                q = self.pair_q_values[state, candidates]
        tied = candidates[q >= q.max() - 1e-9 * max(1.0, abs(q.max()))]
        if tied.size > 1:
            # SPEC 7: break ties by confidence, not by set order.
            best_conf = np.array([confidence[keep & (blocks == b)].max() for b in tied])
            block = tied[int(np.argmax(best_conf))]
        else:
            block = tied[0]
        actions = np.flatnonzero(keep & (blocks == block))
        weights = confidence[actions].astype(np.float64)
        return actions, (weights / weights.sum() if weights.sum() > 0 else None)

    def act(self, obs: Any) -> int:
        """One action for observation ``obs``."""
        actions, weights = self.action_distribution(obs)
        return int(self.rng.choice(actions, p=weights))


class MemoQuotientPolicy(QuotientPolicy):
    """A :class:`QuotientPolicy` that remembers each state's action distribution.

    For small discrete worlds (blocks world has 60 observed states) the classifier then runs
    once per distinct state instead of once per step; the sampled actions follow exactly the
    same distribution. Only for array observations (the key is the observation's bytes).
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._memo: dict[bytes, tuple[list[int], list[float]]] = {}

    def act(self, obs: Any) -> int:
        key = np.asarray(obs).tobytes()
        entry = self._memo.get(key)
        if entry is None:
            actions, weights = self.action_distribution(obs)
            if weights is None:
                weights = np.full(len(actions), 1.0 / len(actions))
            # Plain lists: bisect on them is ~50x cheaper per step than numpy calls.
            entry = self._memo[key] = (actions.tolist(), np.cumsum(weights).tolist())
        actions, cumulative = entry
        index = bisect.bisect_right(cumulative, self.rng.random() * cumulative[-1])
        return actions[min(index, len(actions) - 1)]


class _Actor(Protocol):
    def act(self, obs: Any) -> int: ...


@dataclass
class EvaluationResult:
    """Outcome of :func:`evaluate`.

    :ivar mean_reward: mean per-episode return (Figure 5's y axis).
    :ivar episode_rewards: ``(episodes,)`` return of each episode.
    :ivar episode_lengths: ``(episodes,)`` number of steps of each episode.
    :ivar successes: ``(episodes,)`` bool: the episode reached the goal.
    :ivar success_rate: fraction of successful episodes.
    """

    mean_reward: float
    episode_rewards: np.ndarray
    episode_lengths: np.ndarray
    successes: np.ndarray
    success_rate: float


def evaluate(
    env: gym.Env,
    policy: _Actor,
    episodes: int = 50,
    seed: int = 0,
    start_states: Sequence[Any] | None = None,
    progress: bool = False,
    max_steps: int = 10_000,
    start_key: str = "state",
) -> EvaluationResult:
    """Run ``policy`` for ``episodes`` episodes and summarise the returns.

    The env is reset with ``seed`` on the first episode and unseeded afterwards (its RNG runs
    on). With ``start_states``, episode i starts in ``start_states[i % len(start_states)]``
    via ``reset(options={start_key: ...})`` (blocks world also takes ``"observation"``).
    An episode succeeds when ``info["is_success"]`` says so or, without that key, when it
    terminated with a positive last reward.

    :param max_steps: safety cap on the steps of one episode (the envs truncate earlier).
    :param start_key: the ``reset`` option that carries a start state.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if start_states is not None and len(start_states) == 0:
        raise ValueError("start_states must not be empty")
    rewards = np.zeros(episodes)
    lengths = np.zeros(episodes, dtype=np.int64)
    successes = np.zeros(episodes, dtype=bool)
    for episode in progress_bar(range(episodes), enabled=progress, desc="evaluate"):
        options = None if start_states is None else {start_key: start_states[episode % len(start_states)]}
        obs, _ = env.reset(seed=seed if episode == 0 else None, options=options)
        total, steps = 0.0, 0
        while True:
            obs, reward, terminated, truncated, info = env.step(policy.act(obs))
            total += float(reward)
            steps += 1
            if terminated or truncated or steps >= max_steps:
                break
        rewards[episode], lengths[episode] = total, steps
        successes[episode] = episode_success(info, terminated, reward)
    return EvaluationResult(
        mean_reward=float(rewards.mean()),
        episode_rewards=rewards,
        episode_lengths=lengths,
        successes=successes,
        success_rate=float(successes.mean()),
    )
