"""Options induced by a source task's quotient MDP, and their Monte Carlo values (Section 3.4).

The paper creates ``|B|S||`` options, one per abstract state (state block) of the source task's
quotient MDP: option ``s`` plans in that quotient MDP toward state ``s`` (``plan_to(s)``) and
acts in the new task through the source classifier (:class:`~opi_runner.quotient.QuotientPolicy`);
its initiation set is the new task's start states (so it is only chosen at an episode's start),
and it terminates when the target state is reached (SPEC 5).

Reaching the target is judged by the source abstraction: the option ends as soon as the source
classifier maps the current state to the target abstract state. The source goal is the one
exception: it was terminal in the source task, so the classifier never learned a key for it
(its key is the empty goal key, which no live state of the new task can get). The option toward
the source goal is kept, because it is often the most useful one ("make a stack of two pucks"),
and it ends right after it took an action whose block leads to the goal in the quotient MDP, i.e.
when the source model says the source goal configuration was just made.

An option whose target the source quotient MDP cannot reach from the current abstract state
(no chain of blocks leads there; the goal is absorbing) terminates at once: ``plan_to`` gives
every block of that state the value 0, so its policy would only wander until the step cap and
leave the DQN nothing to act on. We terminate rather than shrink the initiation set, because
the paper fixes the initiation set (all start states) and the option values are learned per
option, not per state: a chosen option that ends at once hands the episode to the DQN, and its
value learns what the DQN does from there. A state whose key the source data never had (abstract
state -1) cannot be judged; the option acts on (every block still has a value). Every option
also ends when the episode ends and after ``max_length`` steps (a setting,
``transfer.option_max_length``; by default the episode's 20 steps).

:class:`OptionValues` chooses, at each episode's start, epsilon-greedily among the options and
"no option" (index ``num_options``) and learns their values by a constant-alpha Monte Carlo
update toward the episode's discounted return (the reference's alpha 0.1, epsilon 0.1 and
discount 0.9 are :class:`~opi_runner.transfer.config.TransferConfig`'s defaults).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from opi_runner.classifiers.base import StateActionClassifier
from opi_runner.quotient import QuotientMDP, QuotientPolicy
from opi_runner.spaces_util import Observations
from opi_runner.transfer.config import check_max_length, check_value_settings

DEFAULT_MAX_LENGTH = 20  # the envs' episode length (SPEC 1)


def _same_batch(a: Observations, b: Observations) -> bool:
    if isinstance(a, dict) != isinstance(b, dict):
        return False
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    return np.array_equal(a, b)


class _LastPredictionCache(StateActionClassifier):
    """Delegates to a classifier and remembers its last ``predict_all_actions`` answer.

    An option step asks three questions about the same state (its abstract state, an action,
    that action's block); with the cache that is one forward pass of the source DRN, not three.
    """

    def __init__(self, classifier: StateActionClassifier) -> None:
        self.classifier = classifier
        self._states: Observations | None = None
        self._answer: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def num_actions(self) -> int:
        return self.classifier.num_actions

    def fit(self, states: Observations, actions: np.ndarray, labels: np.ndarray, num_blocks: int, *, seed: int):
        raise RuntimeError("an option's classifier is the source task's trained classifier; it is not refitted")

    def predict_proba(self, states: Observations, actions: np.ndarray) -> np.ndarray:
        return self.classifier.predict_proba(states, actions)

    def predict_all_actions(self, states: Observations) -> tuple[np.ndarray, np.ndarray]:
        if self._answer is None or self._states is None or not _same_batch(states, self._states):
            copied = (
                {k: np.array(v, copy=True) for k, v in states.items()}
                if isinstance(states, dict)
                else np.array(states, copy=True)
            )
            self._answer = self.classifier.predict_all_actions(states)
            self._states = copied
        return self._answer


def states_reaching(quotient: QuotientMDP, target: int) -> np.ndarray:
    """``(m,)`` bool: which abstract states have a chain of blocks to ``target`` in ``quotient``
    (the target itself included). The goal is absorbing: no chain goes on from it."""
    reaches = np.zeros(quotient.num_states, dtype=bool)
    reaches[target] = True
    # Fixed point over the block edges (m is a handful of states: a few sweeps).
    changed = True
    while changed:
        into = reaches[quotient.block_next]  # blocks leading into a reaching state
        new = reaches | (quotient.keys & into[None, :]).any(axis=1)
        if quotient.goal_state >= 0 and quotient.goal_state != target:
            new[quotient.goal_state] = False
        changed = bool((new != reaches).any())
        reaches = new
    return reaches


class Option:
    """An option that drives the new task toward one abstract state of the source quotient MDP.

    Call :meth:`reset` when the option is started, then at every step :meth:`step` (or
    :meth:`terminated` and :meth:`act`): it returns the option's action, or None once the
    option has terminated (at the target, where the source quotient cannot reach it, or
    after ``max_length`` steps: see the module docstring).

    :param target: the target abstract state of the source quotient MDP.
    :param policy: acts with ``q_values = quotient.plan_to(target)``.
    :param max_length: the option ends after this many steps at the latest (>= 1).
    """

    def __init__(self, target: int, policy: QuotientPolicy, max_length: int = DEFAULT_MAX_LENGTH) -> None:
        quotient = policy.quotient
        if not 0 <= int(target) < quotient.num_states:
            raise ValueError(f"Option: target must be in [0, {quotient.num_states}), got {target!r}")
        try:
            check_max_length(max_length)
        except ValueError as error:
            raise ValueError(f"Option: {error}") from None
        self.target = int(target)
        self.policy = policy
        self.max_length = int(max_length)
        self.reaches = states_reaching(quotient, self.target)
        self.steps_taken = 0
        self._last_block = -1

    @property
    def targets_goal(self) -> bool:
        """Whether the target is the source task's (absorbing) goal state."""
        return self.target == self.policy.quotient.goal_state

    def reset(self) -> None:
        """Start the option anew (it is chosen at an episode's start)."""
        self.steps_taken = 0
        self._last_block = -1

    def terminated(self, obs: Any) -> bool:
        """The termination condition beta at observation ``obs`` (one state, no batch axis)."""
        if self.steps_taken >= self.max_length:
            return True
        # The goal has no key the classifier can produce: trust the quotient's transition.
        if self.targets_goal and self._last_block >= 0:
            if int(self.policy.quotient.block_next[self._last_block]) == self.target:
                return True
        state = self.policy.abstract_state(obs)
        if state == self.target:
            return True
        return state >= 0 and not self.reaches[state]

    def act(self, obs: Any) -> int:
        """The option's action in ``obs``; counts the step."""
        action = self.policy.act(obs)
        blocks, _, _ = self.policy.predict(obs)
        self._last_block = int(blocks[action])
        self.steps_taken += 1
        return action

    def step(self, obs: Any) -> int | None:
        """The option's action in ``obs``, or None when it terminates there."""
        return None if self.terminated(obs) else self.act(obs)


class OptionSet(Sequence[Option]):
    """The options of a source task: one per abstract state of its quotient MDP.

    :param options: the options, ``options[i]`` has index ``i`` in :class:`OptionValues`.
    """

    def __init__(self, options: Sequence[Option]) -> None:
        self.options = list(options)

    @classmethod
    def from_quotient(
        cls,
        quotient: QuotientMDP,
        classifier: StateActionClassifier,
        tc: float = 0.0,
        rng: np.random.Generator | int | None = None,
        max_length: int = DEFAULT_MAX_LENGTH,
        gamma: float = 0.99,
    ) -> OptionSet:
        """One option per abstract state of ``quotient``, the goal state's included (see the
        module docstring: it reaches the source goal configuration).

        :param quotient: the source task's quotient MDP.
        :param classifier: the source task's final OPI classifier (it must score the new task's
            actions: same image size).
        :param tc: the source's confidence threshold T_c for the options' state keys.
        :param rng: shared by the options' action sampling (one option acts at a time).
        :param max_length: step cap of every option.
        :param gamma: discount of the value iteration that plans toward each target.
        """
        if quotient.num_states < 1:
            raise ValueError("OptionSet.from_quotient: the quotient MDP has no abstract states")
        generator = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        cached = _LastPredictionCache(classifier)
        options = [
            Option(
                target,
                QuotientPolicy(
                    quotient,
                    cached,
                    tc=tc,
                    rng=generator,
                    q_values=quotient.plan_to(target, gamma=gamma),
                    # Per abstract state and block where the quotient has their counts.
                    pair_q_values=None if quotient.pair_counts is None else quotient.pair_plan_to(target, gamma=gamma),
                ),
                max_length=max_length,
            )
            for target in range(quotient.num_states)
        ]
        return cls(options)

    def __len__(self) -> int:
        return len(self.options)

    def __getitem__(self, index: int) -> Option:  # type: ignore[override]
        return self.options[index]

    def __iter__(self) -> Iterator[Option]:
        return iter(self.options)

    @property
    def targets(self) -> np.ndarray:
        """Target abstract state of every option."""
        return np.array([o.target for o in self.options], dtype=np.int64)


class OptionValues:
    """Values of the options and of "no option", chosen epsilon-greedily at each episode start.

    Index ``num_options`` is "no option" (the DQN acts from the first step). Values start at 0;
    the greedy choice breaks ties uniformly at random.

    :param num_options: number of options (>= 0).
    :param alpha: constant Monte Carlo step size in (0, 1] (``TransferConfig.option_alpha``).
    :param epsilon: probability of a uniformly random choice, in [0, 1] (``option_epsilon``).
    :param gamma: discount of the episode return, in [0, 1] (``option_gamma``).
    :param rng: a numpy Generator or a seed.
    """

    def __init__(
        self,
        num_options: int,
        alpha: float,
        epsilon: float,
        gamma: float,
        rng: np.random.Generator | int | None = None,
    ) -> None:
        if int(num_options) != num_options or num_options < 0:
            raise ValueError(f"OptionValues: num_options must be an integer >= 0, got {num_options!r}")
        try:
            check_value_settings(alpha, epsilon, gamma)
        except ValueError as error:
            raise ValueError(f"OptionValues: {error}") from None
        self.num_options = int(num_options)
        self.alpha = float(alpha)
        self.epsilon = float(epsilon)
        self.gamma = float(gamma)
        self.rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        self.values = np.zeros(self.num_options + 1, dtype=np.float64)
        self.counts = np.zeros(self.num_options + 1, dtype=np.int64)

    @property
    def no_option(self) -> int:
        """The index of "no option"."""
        return self.num_options

    def choose(self) -> int:
        """An epsilon-greedy choice: an option index, or :attr:`no_option`."""
        if self.rng.random() < self.epsilon:
            return int(self.rng.integers(self.num_options + 1))
        best = np.flatnonzero(self.values >= self.values.max())
        return int(self.rng.choice(best))

    def discounted_return(self, rewards: Sequence[float] | np.ndarray) -> float:
        """``sum_t gamma^t r_t`` of an episode's rewards, from its first step."""
        r = np.asarray(rewards, dtype=np.float64).reshape(-1)
        return float(np.sum(r * self.gamma ** np.arange(len(r))))

    def update(self, choice: int, episode_return: float) -> float:
        """Monte Carlo update ``V[choice] += alpha * (G - V[choice])``; returns the new value.

        :param choice: the index chosen at the episode's start.
        :param episode_return: the episode's discounted return G (:meth:`discounted_return`).
        """
        if not 0 <= int(choice) <= self.num_options:
            raise ValueError(f"OptionValues.update: choice must be in [0, {self.num_options}], got {choice!r}")
        self.values[choice] += self.alpha * (float(episode_return) - self.values[choice])
        self.counts[choice] += 1
        return float(self.values[choice])
