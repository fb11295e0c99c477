"""Online abstraction (paper Section 5.2, Figure 3): act in the world and rebuild the
abstraction from all experience every ``rebuild_every`` steps.

Until the first rebuild the agent acts uniformly at random; after each rebuild it plans in the
new quotient MDP (SPEC 4). The paper's blocks-world protocol: decision tree, no block-size
threshold, 100 blocks at most, a rebuild every 3 000 steps, 15 000 steps per task.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np

from opi_runner.classifiers.base import StateActionClassifier
from opi_runner.envs.exact_model import ExactModel
from opi_runner.experience import TransitionStore
from opi_runner.opi import OPIConfig, online_partition_iteration
from opi_runner.quotient import MemoQuotientPolicy, QuotientMDP


@dataclass
class OnlineResult:
    """What one online run did.

    :ivar rewards: ``(total_steps,)`` reward of every step.
    :ivar rebuild_steps: the step of each rebuild.
    :ivar num_blocks: state-action blocks of each rebuilt partition (0 when no rewarded
        transition was seen yet, and the agent kept acting at random).
    :ivar num_state_blocks: abstract states of each rebuilt partition.
    :ivar episodes: number of episodes that ended.
    """

    rewards: np.ndarray
    rebuild_steps: list[int] = field(default_factory=list)
    num_blocks: list[int] = field(default_factory=list)
    num_state_blocks: list[int] = field(default_factory=list)
    episodes: int = 0


def run_online_abstraction(
    env: gym.Env,
    make_classifier: Callable[[], StateActionClassifier],
    config: OPIConfig,
    total_steps: int = 15_000,
    rebuild_every: int = 3_000,
    seed: int = 0,
    gamma: float = 0.99,
) -> OnlineResult:
    """Act for ``total_steps`` steps, rebuilding the quotient MDP every ``rebuild_every`` steps.

    :param env: an env with array observations and a Discrete action space.
    :param config: OPI thresholds; ``config.ta`` must be 0 (only distinct pairs are kept).
    :raises ValueError: ``ta > 0``, non-positive step counts.
    """
    if config.ta != 0:
        raise ValueError(
            f"run_online_abstraction keeps only distinct (state, action) pairs, so ta must be 0, got {config.ta}"
        )
    if total_steps < 1 or rebuild_every < 1:
        raise ValueError(f"total_steps and rebuild_every must be >= 1, got {total_steps}, {rebuild_every}")
    rng = np.random.default_rng(seed)
    num_actions = int(env.action_space.n)
    random_actions = rng.integers(num_actions, size=total_steps)
    # Only the first occurrence of each (state, action) pair is kept: in a deterministic MDP a
    # repeated pair repeats its whole transition, so OPI with T_a = 0 finds the same blocks on
    # the distinct pairs, and a rebuild costs what the world's size costs, not the run's length.
    # (The tree then fits fewer rows, so its choice among equally good splits may differ.)
    seen: set[tuple[bytes, int]] = set()
    obs_log, actions, rewards, next_log, terminated, truncated, is_start = [], [], [], [], [], [], []
    result = OnlineResult(rewards=np.zeros(total_steps))
    policy: MemoQuotientPolicy | None = None
    obs, _ = env.reset(seed=seed)
    first = True
    for t in range(total_steps):
        if t and t % rebuild_every == 0:
            policy = (
                _rebuild(
                    TransitionStore(obs_log, actions, rewards, next_log, terminated, truncated, is_start),
                    make_classifier,
                    config,
                    seed + t,
                    gamma,
                    rng,
                    result,
                    t,
                )
                or policy
            )
        action = int(random_actions[t]) if policy is None else policy.act(obs)
        next_obs, reward, term, trunc, _ = env.step(action)
        pair = (obs.tobytes(), action)
        if pair not in seen:
            seen.add(pair)
            obs_log.append(obs)
            actions.append(action)
            rewards.append(reward)
            next_log.append(next_obs)
            terminated.append(term)
            truncated.append(trunc)
            is_start.append(first)
        result.rewards[t] = reward
        first = term or trunc
        if first:
            result.episodes += 1
            obs, _ = env.reset()
        else:
            obs = next_obs
    return result


def optimal_episode_lengths(model: ExactModel, max_steps: int = 10_000) -> np.ndarray:
    """Steps an optimal policy takes from each state to the end of its episode (0 for terminal
    states), following the first maximising action of the exact optimal values."""
    values = model.optimal_values()
    nxt = np.where(model.next_state >= 0, model.next_state, 0)
    q = model.reward + np.where(model.terminal[nxt], 0.0, values[nxt])
    greedy = nxt[np.arange(model.num_states), np.argmax(np.where(model.next_state >= 0, q, -np.inf), axis=1)]
    lengths = np.zeros(model.num_states)
    for _ in range(max_steps):
        new = np.where(model.terminal, 0.0, 1.0 + np.where(model.terminal[greedy], 0.0, lengths[greedy]))
        if np.array_equal(new, lengths):
            break
        lengths = new
    return lengths


def optimal_reward_per_step(model: ExactModel, env: gym.Env, samples: int = 20_000, seed: int = 12345) -> float:
    """Long-run reward per time step of the optimal policy (the level Figure 3's curve can reach):
    E[return] / E[length] over the start distribution (renewal-reward), the start states
    sampled by resetting ``env`` ``samples`` times (the first reset seeded)."""
    values = model.optimal_values()
    lengths = optimal_episode_lengths(model)
    starts = [model.state_index(env.reset(seed=seed if i == 0 else None)[0]) for i in range(samples)]
    return float(values[starts].mean() / lengths[starts].mean())


def _rebuild(
    store: TransitionStore,
    make_classifier: Callable[[], StateActionClassifier],
    config: OPIConfig,
    seed: int,
    gamma: float,
    rng: np.random.Generator,
    result: OnlineResult,
    step: int,
) -> MemoQuotientPolicy | None:
    """OPI on the distinct transitions so far; None while no transition was rewarded."""
    result.rebuild_steps.append(step)
    try:
        partition = online_partition_iteration(store, make_classifier, config, seed=seed)
    except ValueError as exc:
        if "no rewarded transition" not in str(exc):
            raise
        result.num_blocks.append(0)
        result.num_state_blocks.append(0)
        return None
    result.num_blocks.append(partition.num_blocks)
    result.num_state_blocks.append(partition.num_state_blocks)
    quotient = QuotientMDP.from_partition(partition)
    q_values = quotient.value_iteration(gamma=gamma)
    return MemoQuotientPolicy(quotient, partition.classifier, tc=config.tc, rng=rng, q_values=q_values)
