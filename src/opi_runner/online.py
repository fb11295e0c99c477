"""Online abstraction (paper Section 5.2, Figure 3): act in the world and rebuild the
abstraction from all experience every ``rebuild_every`` steps.

Until the first rebuild the agent acts uniformly at random; after each rebuild it plans in the
new quotient MDP (SPEC 4). The paper's blocks-world protocol: decision tree, no block-size
threshold, 100 blocks at most, a rebuild every 3 000 steps, 15 000 steps per task.

Stochastic dynamics (beyond the paper; Wolfe & Barto's blocks world, whose moves fail with
probability 0.2): every transition is kept, OPI runs with the split test
(``OPIConfig.split="test"``), the quotient MDP estimates its transition probabilities from the
counts, and the curve is the real env's reward per step; the level it can reach is
:func:`optimal_reward_per_step`, the exact optimum of the stochastic model.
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
from opi_runner.quotient import MemoQuotientPolicy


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
    deterministic: bool = False,
) -> OnlineResult:
    """Act for ``total_steps`` steps, rebuilding the quotient MDP every ``rebuild_every`` steps.

    Every rebuild runs OPI on the experience so far and plans in its quotient MDP, which is
    probabilistic (transition probabilities estimated from counts) for ``config.split="test"``;
    the rewards logged are the real env's, stochastic dynamics included.

    :param env: an env with array observations and a Discrete action space.
    :param config: OPI thresholds.
    :param deterministic: the env is known to be deterministic (its exact model says so). Then
        only the first transition of each (state, action) pair is kept: a repeated pair repeats
        its whole transition, so OPI with T_a = 0 finds the same blocks on the distinct pairs,
        and a rebuild costs what the world's size costs, not the run's length (the tree fits
        fewer rows, so its choice among equally good splits may differ). Otherwise every
        transition is kept, as the paper does: under noise the counts are the data (the split
        test compares them, and the classifier of the paper's rule fits the majority outcome).
    :raises ValueError: ``ta > 0`` with ``deterministic`` (only distinct pairs are kept),
        non-positive step counts.
    """
    if deterministic and config.ta != 0:
        raise ValueError(
            f"run_online_abstraction keeps only distinct (state, action) pairs of a deterministic env, so ta must "
            f"be 0, got {config.ta}"
        )
    if total_steps < 1 or rebuild_every < 1:
        raise ValueError(f"total_steps and rebuild_every must be >= 1, got {total_steps}, {rebuild_every}")
    rng = np.random.default_rng(seed)
    num_actions = int(env.action_space.n)
    random_actions = rng.integers(num_actions, size=total_steps)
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
        pair = (obs.tobytes(), action) if deterministic else None
        if pair is None or pair not in seen:
            if pair is not None:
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


def optimal_policy(model: ExactModel) -> np.ndarray:
    """``(S, A)`` the deterministic policy that takes, in every live state, the first maximising
    action of the exact optimal (undiscounted) action values; zero rows for terminal states."""
    q = model.optimal_q()
    live = np.flatnonzero(~model.terminal)
    pi = np.zeros(q.shape)
    pi[live, np.argmax(q[live], axis=1)] = 1.0
    return pi


def optimal_episode_lengths(model: ExactModel, horizon: int | None = None) -> np.ndarray:
    """Expected steps :func:`optimal_policy` takes from each state to the end of its episode
    (0 for terminal states), within ``horizon`` steps (an env's time limit; None: unlimited).
    For a deterministic model, the length of the optimal path."""
    return model.policy_values(optimal_policy(model), horizon=horizon, rewards=1.0)


def optimal_reward_per_step(
    model: ExactModel, env: gym.Env, samples: int = 20_000, seed: int = 12345, horizon: int | None = None
) -> float:
    """Long-run reward per time step of the optimal policy (the level Figure 3's curve can reach):
    E[return] / E[length] of its episodes over the start distribution (renewal-reward), the
    start states sampled by resetting ``env`` ``samples`` times (the first reset seeded).

    Both expectations are exact for the model's dynamics, stochastic ones included (policy
    evaluation of :func:`optimal_policy`, within ``horizon`` steps: the env's time limit, which
    truncates an episode of a stochastic env with small probability). In blocks world an
    episode of L steps that reaches the goal returns 101 - L, so the policy of the shortest
    expected episodes maximises both the return and the rate."""
    pi = optimal_policy(model)
    returns = model.policy_values(pi, horizon=horizon)
    lengths = model.policy_values(pi, horizon=horizon, rewards=1.0)
    starts = [model.state_index(env.reset(seed=seed if i == 0 else None)[0]) for i in range(samples)]
    return float(returns[starts].mean() / lengths[starts].mean())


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
    return MemoQuotientPolicy.from_partition(partition, tc=config.tc, rng=rng, gamma=gamma)
