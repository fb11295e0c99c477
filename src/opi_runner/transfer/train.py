"""Learning a target task with options from a source task, and the two DQN baselines (Table 1).

Three methods, all the same stable-baselines3 DQN (:func:`~opi_runner.dqn.collect.make_dqn`,
same hyperparameters, same epsilon schedule over env steps: the transfer's own
``TransferConfig.exploration_steps``, the paper's 10 000), differing only where the paper's
methods differ (SPEC 5):

* ``"baseline"``: the DQN from scratch.
* ``"share_weights"``: the DQN initialised with the source task's DQN weights (the policy state
  of an SB3 ``.zip`` saved by ``model.save``); epsilon still starts at its initial value, the
  optimizer and the replay buffer start empty.
* ``"options"``: the DQN from scratch augmented with the source task's options
  (:mod:`opi_runner.transfer.options`). At each episode start :class:`OptionValues` picks an
  option or "no option"; while the option runs it chooses the actions, afterwards the DQN acts
  epsilon-greedily as usual. :class:`OptionsDQN` does this inside SB3's ``_sample_action``, so
  an option's action is both the env's action and the replay buffer's: option transitions are
  stored with the very pixel index the DQN acts with (SPEC 7: the reference stored them with
  an index the DQN could not learn from). The epsilon schedule advances with every env step,
  option steps included, so the DQN's own actions see the baseline's epsilon at the same step.
  Options also act during SB3's warm-up (``learning_starts``), which only concerns the DQN's
  own actions.

The metric is :func:`~opi_runner.transfer.metrics.steps_to_success_rate` over the episodes of
the run: the env steps until the goal was reached in 80% of a 50-episode window.

:func:`train_on_target` is :func:`build_agent`, :func:`run` and :func:`result` in a row.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.save_util import load_from_zip_file

from opi_runner.classifiers.base import StateActionClassifier
from opi_runner.dqn.collect import DQNConfig, TrainingSeriesRecorder, make_dqn, progress_callbacks
from opi_runner.episodes import episode_success
from opi_runner.quotient import QuotientMDP
from opi_runner.transfer.config import METHODS, TransferConfig
from opi_runner.transfer.metrics import required_successes, steps_to_success_rate
from opi_runner.transfer.options import DEFAULT_MAX_LENGTH, Option, OptionSet, OptionValues

__all__ = [
    "METHODS",
    "OptionsDQN",
    "TransferConfig",
    "TransferResult",
    "TransferSource",
    "build_agent",
    "load_source_weights",
    "result",
    "run",
    "train_on_target",
    "transfer_dqn_config",
]

NO_OPTION = -1  # TransferResult.episode_options of an episode that ran no option
_SERIES_POINTS = 1000  # loss and epsilon series are thinned to about this many points


@dataclass(frozen=True)
class TransferSource:
    """What the source task leaves for a transfer run; a method ignores what it does not use.

    :param quotient: the source task's quotient MDP (``options``).
    :param classifier: the source task's final OPI classifier (``options``; it must score the
        target task's actions: same image size).
    :param tc: the source's confidence threshold T_c in [0, 1] for the options' state keys.
    :param dqn_path: the source task's DQN, an SB3 ``.zip`` (``share_weights``).
    :param gamma: discount of the value iteration each option plans toward its target with
        (``options``; the source's ``plan.gamma``).
    """

    quotient: QuotientMDP | None = None
    classifier: StateActionClassifier | None = None
    tc: float = 0.0
    dqn_path: str | Path | None = None
    gamma: float = 0.99

    def check(self, method: str) -> None:
        """:raises ValueError: ``method`` needs something this source lacks, or T_c is out of range."""
        if method == "options":
            if self.quotient is None or self.classifier is None:
                raise ValueError("TransferSource: method 'options' needs the source quotient and classifier")
            if not 0.0 <= self.tc <= 1.0:
                raise ValueError(f"TransferSource: tc must be in [0, 1], got {self.tc!r}")
            if not 0.0 <= self.gamma < 1.0:
                raise ValueError(f"TransferSource: gamma must be in [0, 1), got {self.gamma!r}")
        if method == "share_weights" and self.dqn_path is None:
            raise ValueError("TransferSource: method 'share_weights' needs the source dqn_path")


class OptionsDQN(DQN):
    """SB3's DQN whose episodes may start with an option (Section 3.4).

    Build it with ``make_dqn(env, config, dqn_class=OptionsDQN)``, then :meth:`set_options`, so
    that it shares every hyperparameter with the baselines. One env only (the option state is
    per episode).

    At the first step of every episode ``option_values.choose()`` picks an option or "no
    option"; a running option acts until it terminates (or the episode ends), then SB3's
    epsilon-greedy DQN action takes over. When the episode ends its discounted return updates
    the chosen value. Per-episode logs: ``episode_choices`` (option index, or
    ``option_values.no_option``), ``episode_option_steps``, ``episode_discounted_returns``; per
    env step, ``step_actors``: the index of the option that chose the action, -1 for the DQN.
    """

    option_set: OptionSet
    option_values: OptionValues

    def set_options(self, option_set: OptionSet, option_values: OptionValues) -> OptionsDQN:
        """Give the agent its options (before ``learn``) and return it.

        Build the agent with ``make_dqn(..., dqn_class=OptionsDQN)``, so that it shares every
        hyperparameter with the baselines: only the action choice and the episode bookkeeping
        differ, as the paper's method changes nothing else of the agent it augments.

        :raises ValueError: more than one env, a non-Discrete action space, or option values
            sized for a different number of options.
        """
        if self.n_envs != 1:
            raise ValueError(f"OptionsDQN supports n_envs = 1 only (options run per episode), got {self.n_envs}")
        if not isinstance(self.action_space, spaces.Discrete):
            raise ValueError(f"OptionsDQN needs a Discrete action space, got {self.action_space}")
        if option_values.num_options != len(option_set):
            raise ValueError(
                f"option_values has {option_values.num_options} options but option_set has {len(option_set)}"
            )
        self.option_set = option_set
        self.option_values = option_values
        self.episode_choices: list[int] = []
        self.episode_option_steps: list[int] = []
        self.episode_discounted_returns: list[float] = []
        self.step_actors: list[int] = []
        self._new_episode()
        return self

    def _new_episode(self) -> None:
        self._choice_pending = True
        self._choice = -1
        self._active: Option | None = None
        self._rewards: list[float] = []
        self._option_steps = 0

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: Any = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        if not hasattr(self, "option_set"):
            raise RuntimeError("OptionsDQN.learn: call set_options first")
        fresh = reset_num_timesteps or self._last_obs is None  # SB3 resets the env exactly then
        out = super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
        if fresh:
            self._new_episode()
        return out

    def _sample_action(
        self, learning_starts: int, action_noise: Any = None, n_envs: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        assert self._last_obs is not None
        if self._choice_pending:
            self._choice = self.option_values.choose()
            self._active = None if self._choice == self.option_values.no_option else self.option_set[self._choice]
            if self._active is not None:
                self._active.reset()
            self._choice_pending = False
        if self._active is not None:
            last = self._last_obs
            obs = {k: v[0] for k, v in last.items()} if isinstance(last, dict) else last[0]
            action = self._active.step(obs)
            if action is None:
                self._active = None  # terminated: the DQN acts for the rest of the episode
            else:
                self._option_steps += 1
                self.step_actors.append(self._choice)
                chosen = np.array([action], dtype=np.int64)
                return chosen, chosen.copy()  # the env's action is the buffer's action
        self.step_actors.append(-1)
        return super()._sample_action(learning_starts, action_noise, n_envs)

    def _init_callback(self, callback: Any, progress_bar: bool = False) -> BaseCallback:
        # The episode bookkeeping is a callback, not part of _store_transition: when a callback
        # stops training (stop_at_target), SB3 returns before _store_transition, and the last
        # episode's value update and record were lost; a CallbackList calls all its callbacks.
        if callback is None:
            callbacks: list[BaseCallback] = []
        elif isinstance(callback, list):
            callbacks = list(callback)
        else:
            callbacks = [callback if isinstance(callback, BaseCallback) else ConvertCallback(callback)]
        return super()._init_callback([_OptionEpisodes(), *callbacks], progress_bar)

    def _end_step(self, reward: float, done: bool) -> None:
        """Per-episode bookkeeping after each env step; at an episode's end, the Monte Carlo
        update of the chosen value."""
        self._rewards.append(float(reward))
        if done:
            episode_return = self.option_values.discounted_return(self._rewards)
            self.option_values.update(self._choice, episode_return)
            self.episode_choices.append(self._choice)
            self.episode_option_steps.append(self._option_steps)
            self.episode_discounted_returns.append(episode_return)
            self._new_episode()

    def _excluded_save_params(self) -> list[str]:
        # A saved OptionsDQN is a plain DQN: the options hold the source classifier.
        extra = [
            "option_set",
            "option_values",
            "episode_choices",
            "episode_option_steps",
            "episode_discounted_returns",
            "step_actors",
            "_active",
            "_rewards",
        ]
        return [*super()._excluded_save_params(), *extra]


class _OptionEpisodes(BaseCallback):
    """Calls :meth:`OptionsDQN._end_step` with each env step's reward and done flag."""

    def _on_step(self) -> bool:
        model = self.model
        assert isinstance(model, OptionsDQN)
        model._end_step(float(self.locals["rewards"][0]), bool(self.locals["dones"][0]))
        return True


def _space_shapes(space: Any) -> dict[str, tuple[int, ...]] | None:
    if space is None:
        return None
    if isinstance(space, spaces.Dict):
        return {key: tuple(sub.shape or ()) for key, sub in space.spaces.items()}
    return {"": tuple(space.shape or ())}


def load_source_weights(model: DQN, path: str | Path) -> None:
    """Copy the policy weights (online and target Q-networks) of an SB3 ``.zip`` into ``model``.

    Only the weights: the optimizer state, the replay buffer and the exploration schedule of
    ``model`` stay as they are.

    :raises ValueError: the file's network or observation shapes differ from ``model``'s (a
        stride change keeps every weight shape, so the layer settings are compared too; the
        observation bounds may differ, as the depth bound is the task's puck count).
    """
    data, params, _ = load_from_zip_file(path, device=model.device)
    if "policy" not in params:
        raise ValueError(f"{path}: no policy weights in this SB3 file")
    if data is not None:
        saved_layers = (data.get("policy_kwargs") or {}).get("conv_layers")
        ours = getattr(model.policy, "conv_layers", None)
        if saved_layers is not None and ours is not None and tuple(map(tuple, saved_layers)) != tuple(map(tuple, ours)):
            raise ValueError(f"{path}: source DQN has conv_layers {saved_layers}, the target DQN {ours}")
        # Compare shapes only: the depth bound is the task's puck count (2-stack -> 3-stack is
        # one of the paper's transfers), and the network does not depend on it.
        saved_shapes = _space_shapes(data.get("observation_space"))
        ours_shapes = _space_shapes(model.observation_space)
        if saved_shapes is not None and saved_shapes != ours_shapes:
            raise ValueError(f"{path}: source observation shapes {saved_shapes} differ from the target's {ours_shapes}")
    try:
        model.policy.load_state_dict(params["policy"])
    except RuntimeError as error:
        raise ValueError(f"{path}: source DQN weights do not fit the target DQN: {error}") from error


class _EpisodeRecorder(TrainingSeriesRecorder):
    """Records every finished episode (Monitor's ``info["episode"]``) and thinned loss/epsilon.

    With ``stop_window=(window, rate)`` it ends training once the last ``window`` episodes
    reached ``rate`` (the Table 1 metric is then known).
    """

    def __init__(self, every: int, stop_window: tuple[int, float] | None = None) -> None:
        super().__init__(every)
        self.stop_window = stop_window
        self.end_steps: list[int] = []
        self.returns: list[float] = []
        self.lengths: list[int] = []
        self.successes: list[bool] = []

    def _init_callback(self) -> None:
        self.n_envs = self.training_env.num_envs

    def _on_step(self) -> bool:
        self._record_epsilon()
        rewards, dones, infos = self.locals["rewards"], self.locals["dones"], self.locals["infos"]
        for i in np.flatnonzero(dones):
            info = infos[i]
            episode = info.get("episode", {})
            terminated = not info.get("TimeLimit.truncated", False)
            self.end_steps.append(self.num_timesteps - self.n_envs + int(i) + 1)
            self.returns.append(float(episode.get("r", np.nan)))
            self.lengths.append(int(episode.get("l", -1)))
            self.successes.append(episode_success(info, terminated, float(rewards[i])))
        if self.stop_window is not None and np.any(dones):
            window, rate = self.stop_window
            if len(self.successes) >= window and sum(self.successes[-window:]) >= required_successes(window, rate):
                return False
        return True


@dataclass
class TransferResult:
    """Outcome of :func:`train_on_target`; per-episode arrays in episode order.

    :ivar config: the run's settings.
    :ivar env_id: the target task.
    :ivar seed: the run's seed.
    :ivar episode_end_steps: ``(E,)`` env steps done when each episode ended.
    :ivar episode_returns: ``(E,)`` undiscounted return of each episode.
    :ivar episode_lengths: ``(E,)`` steps of each episode.
    :ivar episode_successes: ``(E,)`` the episode ended at the goal.
    :ivar episode_options: ``(E,)`` index of the option the episode started with, -1 for none
        (always -1 for the baselines).
    :ivar episode_option_steps: ``(E,)`` steps the option acted in each episode.
    :ivar steps_to_80pct: env steps until ``config.rate`` of a ``config.window``-episode window
        succeeded (:func:`~opi_runner.transfer.metrics.steps_to_success_rate`), None for never.
    :ivar option_values: final values of the options then "no option" (options method only).
    :ivar option_targets: target abstract state of each option (options method only).
    :ivar loss_step: env steps of the ``loss`` points (mean Huber loss over blocks of updates).
    :ivar loss: see ``loss_step``; about 1 000 points at most.
    :ivar epsilon_step: env steps of the ``epsilon`` points.
    :ivar epsilon: the DQN's exploration rate at those steps.
    :ivar num_timesteps: env steps done (SB3 finishes its last rollout, so up to
        ``train_freq - 1`` more than ``config.steps``).
    :ivar wall_seconds: time spent in ``learn``.
    :ivar model: the trained SB3 model.
    """

    config: TransferConfig
    env_id: str
    seed: int
    episode_end_steps: np.ndarray
    episode_returns: np.ndarray
    episode_lengths: np.ndarray
    episode_successes: np.ndarray
    episode_options: np.ndarray
    episode_option_steps: np.ndarray
    steps_to_80pct: int | None
    option_values: np.ndarray | None
    option_targets: np.ndarray | None
    loss_step: np.ndarray
    loss: np.ndarray
    epsilon_step: np.ndarray
    epsilon: np.ndarray
    num_timesteps: int
    wall_seconds: float
    model: DQN = field(repr=False)

    @property
    def method(self) -> str:
        """The transfer method."""
        return self.config.method

    @property
    def steps_per_second(self) -> float:
        """Env steps per wall-clock second of training."""
        return self.num_timesteps / max(self.wall_seconds, 1e-9)

    def summary(self) -> dict[str, float]:
        """Scalars for tracking: the metric (``nan`` for never), episodes, success rate, speed."""
        return {
            "steps_to_80pct": float("nan") if self.steps_to_80pct is None else float(self.steps_to_80pct),
            "reached": float(self.steps_to_80pct is not None),
            "episodes": float(len(self.episode_end_steps)),
            "success_rate": float(self.episode_successes.mean()) if len(self.episode_successes) else float("nan"),
            "option_episode_share": float(np.mean(self.episode_options >= 0)) if len(self.episode_options) else 0.0,
            "num_timesteps": float(self.num_timesteps),
            "wall_seconds": float(self.wall_seconds),
            "steps_per_second": float(self.steps_per_second),
        }


def _env_max_steps(vec_env: Any) -> int:
    env = vec_env.envs[0].unwrapped if hasattr(vec_env, "envs") else None
    return int(getattr(env, "max_steps", DEFAULT_MAX_LENGTH))


def transfer_dqn_config(config: TransferConfig, dqn: DQNConfig) -> DQNConfig:
    """The target task's DQN: ``dqn`` with the transfer's budget and epsilon schedule
    (``config.steps`` and ``config.exploration_steps``, not the source collection's)."""
    return replace(dqn, total_steps=int(config.steps), exploration_steps=int(config.exploration_steps))


def _options(config: TransferConfig, source: TransferSource, vec_env: Any, seed: int) -> tuple[OptionSet, OptionValues]:
    assert source.quotient is not None and source.classifier is not None  # TransferSource.check
    num_actions = int(vec_env.action_space.n)
    if source.classifier.num_actions != num_actions:
        raise ValueError(
            f"train_on_target: the source classifier scores {source.classifier.num_actions} actions, "
            f"the target env has {num_actions} (train them at the same image size)"
        )
    options_seed, values_seed = np.random.SeedSequence(seed).spawn(2)
    max_length = config.option_max_length if config.option_max_length is not None else _env_max_steps(vec_env)
    option_set = OptionSet.from_quotient(
        source.quotient,
        source.classifier,
        tc=source.tc,
        rng=np.random.default_rng(options_seed),
        max_length=max_length,
        gamma=source.gamma,
    )
    values = OptionValues(
        len(option_set),
        alpha=config.option_alpha,
        epsilon=config.option_epsilon,
        gamma=config.option_gamma,
        rng=np.random.default_rng(values_seed),
    )
    return option_set, values


def build_agent(
    config: TransferConfig,
    source: TransferSource,
    env_id: str,
    env_kwargs: dict[str, Any] | None,
    dqn: DQNConfig,
    *,
    seed: int,
    device: str = "auto",
) -> DQN:
    """The target task's agent for ``config.method``, ready to :func:`run`.

    :param config: the transfer settings.
    :param source: what the source task left (see :class:`TransferSource`).
    :param env_id: Gymnasium id of the target pucks-world task.
    :param env_kwargs: keyword arguments for ``gymnasium.make`` (image size etc.; the source
        classifier and DQN must have been trained at the same image size).
    :param dqn: DQN hyperparameters (``n_envs`` must be 1 for options); its budget and epsilon
        schedule are replaced by the transfer's (:func:`transfer_dqn_config`).
    :param seed: seeds SB3 (python, numpy, torch), the envs, the option choice and the
        options' action sampling.
    :param device: torch device of the DQN.
    :raises ValueError: a missing source for the method, options with ``n_envs > 1``, a source
        classifier whose action count differs from the target env's, or source DQN weights
        that do not fit.
    """
    source.check(config.method)
    if config.method == "options" and dqn.n_envs != 1:
        raise ValueError(f"train_on_target: method 'options' supports dqn.n_envs = 1 only, got {dqn.n_envs}")
    dqn = transfer_dqn_config(config, dqn)
    vec_env = make_vec_env(env_id, n_envs=dqn.n_envs, seed=seed, env_kwargs=dict(env_kwargs or {}))
    if config.method == "options":
        option_set, values = _options(config, source, vec_env, seed)
        agent = make_dqn(vec_env, dqn, seed=seed, device=device, dqn_class=OptionsDQN)
        assert isinstance(agent, OptionsDQN)
        return agent.set_options(option_set, values)
    agent = make_dqn(vec_env, dqn, seed=seed, device=device)
    if config.method == "share_weights":
        assert source.dqn_path is not None  # TransferSource.check
        load_source_weights(agent, source.dqn_path)
    return agent


def run(
    agent: DQN, config: TransferConfig, progress: bool = False, callback: BaseCallback | None = None
) -> tuple[_EpisodeRecorder, float]:
    """Train ``agent`` for ``config.steps`` (or until the metric, with ``stop_at_target``).

    :param callback: an extra SB3 callback, called after the episode recorder at every step.
    :returns: the episode recorder and the seconds spent in ``learn``.
    """
    recorder = _EpisodeRecorder(
        every=max(1, int(config.steps) // agent.n_envs // _SERIES_POINTS),
        stop_window=(config.window, config.rate) if config.stop_at_target else None,
    )
    bar, shown = progress_callbacks(progress, int(config.steps), f"transfer {config.method}")
    callbacks: list[BaseCallback] = [recorder, *shown] + ([callback] if callback is not None else [])
    start = time.perf_counter()
    agent.learn(
        total_timesteps=int(config.steps),
        callback=CallbackList(callbacks),
        log_interval=None,  # type: ignore[arg-type]  (None: SB3 never dumps its logs)
        progress_bar=bar,
    )
    return recorder, time.perf_counter() - start


def result(
    agent: DQN, config: TransferConfig, env_id: str, seed: int, recorder: _EpisodeRecorder, wall: float
) -> TransferResult:
    """The :class:`TransferResult` of a :func:`run`: per-episode arrays, the metric, the series."""
    episodes = len(recorder.end_steps)
    if isinstance(agent, OptionsDQN):
        # One record per finished episode, the last one included (also with stop_at_target).
        assert len(agent.episode_choices) == episodes, (len(agent.episode_choices), episodes)
        choices = np.asarray(agent.episode_choices, dtype=np.int64)
        episode_options = np.where(choices == agent.option_values.no_option, NO_OPTION, choices)
        option_steps = np.asarray(agent.episode_option_steps, dtype=np.int64)
        option_values: np.ndarray | None = agent.option_values.values.copy()
        option_targets: np.ndarray | None = agent.option_set.targets
    else:
        episode_options = np.full(episodes, NO_OPTION, dtype=np.int64)
        option_steps = np.zeros(episodes, dtype=np.int64)
        option_values = option_targets = None
    end_steps = np.asarray(recorder.end_steps, dtype=np.int64)
    successes = np.asarray(recorder.successes, dtype=bool)
    return TransferResult(
        config=config,
        env_id=env_id,
        seed=int(seed),
        episode_end_steps=end_steps,
        episode_returns=np.asarray(recorder.returns, dtype=np.float64),
        episode_lengths=np.asarray(recorder.lengths, dtype=np.int64),
        episode_successes=successes,
        episode_options=episode_options.reshape(episodes),
        episode_option_steps=option_steps.reshape(episodes),
        steps_to_80pct=steps_to_success_rate(end_steps, successes, window=config.window, rate=config.rate),
        option_values=option_values,
        option_targets=option_targets,
        loss_step=np.asarray(recorder.loss_step, dtype=np.int64),
        loss=np.asarray(recorder.loss, dtype=np.float64),
        epsilon_step=np.asarray(recorder.epsilon_step, dtype=np.int64),
        epsilon=np.asarray(recorder.epsilon, dtype=np.float64),
        num_timesteps=int(agent.num_timesteps),
        wall_seconds=wall,
        model=agent,
    )


def train_on_target(
    config: TransferConfig,
    source: TransferSource,
    env_id: str,
    env_kwargs: dict[str, Any] | None,
    dqn: DQNConfig,
    *,
    seed: int,
    device: str = "auto",
    progress: bool = False,
    callback: BaseCallback | None = None,
) -> TransferResult:
    """Train the DQN on a target task with one transfer method and measure steps to 80% success.

    :func:`build_agent` (see it for the parameters and errors), :func:`run`, :func:`result`.
    Same seed, same result on CPU. The global torch thread setting is left to the caller.

    :param progress: show progress: SB3's bar on a terminal, else log lines.
    :param callback: an extra SB3 callback, called after the episode recorder at every step.
    """
    agent = build_agent(config, source, env_id, env_kwargs, dqn, seed=seed, device=device)
    recorder, wall = run(agent, config, progress, callback)
    return result(agent, config, env_id, seed, recorder, wall)
