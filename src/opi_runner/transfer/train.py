"""Learning a target task with options from a source task, and the two DQN baselines (Table 1).

Three methods, all the same stable-baselines3 DQN (:func:`~opi_runner.dqn.collect.make_dqn`,
same hyperparameters, same epsilon schedule over env steps), differing only where the paper's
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
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.save_util import load_from_zip_file

from opi_runner.checks import episode_success
from opi_runner.classifiers.base import StateActionClassifier
from opi_runner.dqn.collect import DQNConfig, TrainingSeriesRecorder, make_dqn
from opi_runner.quotient import QuotientMDP
from opi_runner.transfer.metrics import required_successes, steps_to_success_rate
from opi_runner.transfer.options import DEFAULT_MAX_LENGTH, Option, OptionSet, OptionValues

METHODS = ("options", "baseline", "share_weights")
NO_OPTION = -1  # TransferResult.episode_options of an episode that ran no option
_SERIES_POINTS = 1000  # loss and epsilon series are thinned to about this many points


@dataclass(frozen=True)
class TransferConfig:
    """Settings of one transfer run (SPEC 5); the field names are :func:`train_on_target`'s
    keyword arguments, so ``train_on_target(**dataclasses.asdict(config), ...)`` works.

    :param method: ``"options"``, ``"baseline"`` or ``"share_weights"``.
    :param steps: env steps to train for (reference 400 000; its epsilon is annealed over a
        fraction 0.025 of them, i.e. ``DQNConfig.exploration_steps = 10 000``).
    :param option_alpha: Monte Carlo step size of the option values (reference 0.1).
    :param option_epsilon: exploration rate of the option choice (reference 0.1).
    :param option_gamma: discount of the episode return the option values learn (reference 0.9).
    :param option_max_length: step cap of an option; None: the env's ``max_steps`` (20).
    :param window: episodes per window of the success-rate metric (50).
    :param rate: success rate the metric waits for (0.8).
    :param stop_at_target: end training as soon as the metric is reached: Table 1 needs only
        the metric, and the rest of the budget cannot change it (the learning curve then ends
        there too).
    """

    method: str = "options"
    steps: int = 400_000
    option_alpha: float = 0.1
    option_epsilon: float = 0.1
    option_gamma: float = 0.9
    option_max_length: int | None = None
    window: int = 50
    rate: float = 0.8
    stop_at_target: bool = False

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"TransferConfig.method must be one of {METHODS}, got {self.method!r}")
        if int(self.steps) != self.steps or self.steps < 1:
            raise ValueError(f"TransferConfig.steps must be an integer >= 1, got {self.steps!r}")
        if not 0.0 < self.option_alpha <= 1.0:
            raise ValueError(f"TransferConfig.option_alpha must be in (0, 1], got {self.option_alpha!r}")
        if not 0.0 <= self.option_epsilon <= 1.0:
            raise ValueError(f"TransferConfig.option_epsilon must be in [0, 1], got {self.option_epsilon!r}")
        if not 0.0 <= self.option_gamma <= 1.0:
            raise ValueError(f"TransferConfig.option_gamma must be in [0, 1], got {self.option_gamma!r}")
        if self.option_max_length is not None and (
            int(self.option_max_length) != self.option_max_length or self.option_max_length < 1
        ):
            raise ValueError(
                f"TransferConfig.option_max_length must be None or an integer >= 1, got {self.option_max_length!r}"
            )
        if int(self.window) != self.window or self.window < 1:
            raise ValueError(f"TransferConfig.window must be an integer >= 1, got {self.window!r}")
        if not 0.0 < self.rate <= 1.0:
            raise ValueError(f"TransferConfig.rate must be in (0, 1], got {self.rate!r}")


class OptionsDQN(DQN):
    """SB3's DQN whose episodes may start with an option (Section 3.4).

    Build it with :meth:`from_dqn` from a model made by
    :func:`~opi_runner.dqn.collect.make_dqn`, so that it shares every hyperparameter with the
    baselines. One env only (the option state is per episode).

    At the first step of every episode ``option_values.choose()`` picks an option or "no
    option"; a running option acts until it terminates (or the episode ends), then SB3's
    epsilon-greedy DQN action takes over. When the episode ends its discounted return updates
    the chosen value. Per-episode logs: ``episode_choices`` (option index, or
    ``option_values.no_option``), ``episode_option_steps``, ``episode_discounted_returns``; per
    env step, ``step_actors``: the index of the option that chose the action, -1 for the DQN.
    """

    option_set: OptionSet
    option_values: OptionValues

    @classmethod
    def from_dqn(cls, model: DQN, option_set: OptionSet, option_values: OptionValues) -> OptionsDQN:
        """Turn ``model`` (in place) into an options agent and return it.

        The object keeps its networks, buffer, schedule and seeding from ``make_dqn``; only the
        action choice and the episode bookkeeping change, as the paper's method changes nothing
        else of the agent it augments.

        :raises ValueError: more than one env, a non-Discrete action space, or option values
            sized for a different number of options.
        """
        if model.n_envs != 1:
            raise ValueError(f"OptionsDQN supports n_envs = 1 only (options run per episode), got {model.n_envs}")
        if not isinstance(model.action_space, spaces.Discrete):
            raise ValueError(f"OptionsDQN needs a Discrete action space, got {model.action_space}")
        if option_values.num_options != len(option_set):
            raise ValueError(
                f"option_values has {option_values.num_options} options but option_set has {len(option_set)}"
            )
        # Re-class rather than rebuild: make_dqn is the one place the DQN is configured and it
        # takes no class argument; OptionsDQN adds no slots, so the swap is safe.
        model.__class__ = cls
        assert isinstance(model, OptionsDQN)
        model.option_set = option_set
        model.option_values = option_values
        model.episode_choices = []
        model.episode_option_steps = []
        model.episode_discounted_returns = []
        model.step_actors = []
        model._new_episode()
        return model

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

    def _store_transition(
        self,
        replay_buffer: Any,
        buffer_action: np.ndarray,
        new_obs: Any,
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
        self._rewards.append(float(reward[0]))
        if dones[0]:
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


def train_on_target(
    method: str,
    env_id: str,
    env_kwargs: dict[str, Any] | None,
    dqn_config: DQNConfig,
    steps: int,
    seed: int,
    source_quotient: QuotientMDP | None = None,
    source_classifier: StateActionClassifier | None = None,
    source_tc: float = 0.0,
    source_dqn_path: str | Path | None = None,
    device: str = "auto",
    progress: bool = False,
    *,
    option_alpha: float = 0.1,
    option_epsilon: float = 0.1,
    option_gamma: float = 0.9,
    option_max_length: int | None = None,
    window: int = 50,
    rate: float = 0.8,
    stop_at_target: bool = False,
    callback: BaseCallback | None = None,
) -> TransferResult:
    """Train the DQN on a target task with one transfer method and measure steps to 80% success.

    The DQN is :func:`~opi_runner.dqn.collect.make_dqn` with ``dqn_config`` (its
    ``total_steps`` replaced by ``steps``; the epsilon schedule runs over
    ``dqn_config.exploration_steps`` env steps). Same seed, same result on CPU. The global
    torch thread setting is left to the caller.

    :param method: ``"options"``, ``"baseline"`` or ``"share_weights"``.
    :param env_id: Gymnasium id of the target pucks-world task.
    :param env_kwargs: keyword arguments for ``gymnasium.make`` (image size etc.; the source
        classifier and DQN must have been trained at the same image size).
    :param dqn_config: DQN hyperparameters (``n_envs`` must be 1 for options).
    :param steps: env steps to train for.
    :param seed: seeds SB3 (python, numpy, torch), the envs, the option choice and the
        options' action sampling.
    :param source_quotient: the source task's quotient MDP (options).
    :param source_classifier: the source task's final OPI classifier (options).
    :param source_tc: the source's confidence threshold T_c (options).
    :param source_dqn_path: the source task's DQN, an SB3 ``.zip`` (share_weights).
    :param device: torch device of the DQN.
    :param progress: show SB3's progress bar.
    :param option_alpha: see :class:`TransferConfig` (also ``option_epsilon``,
        ``option_gamma``, ``option_max_length``, ``window``, ``rate``, ``stop_at_target``). Sources a method does
        not use are ignored.
    :param callback: an extra SB3 callback, called after the episode recorder at every step.
    :raises ValueError: a bad setting (see :class:`TransferConfig`), a missing source for the
        method, options with ``n_envs > 1``, a source classifier whose action count differs
        from the target env's, or source DQN weights that do not fit.
    """
    config = TransferConfig(
        method, steps, option_alpha, option_epsilon, option_gamma, option_max_length, window, rate, stop_at_target
    )
    if method == "options":
        if source_quotient is None or source_classifier is None:
            raise ValueError("train_on_target: method 'options' needs source_quotient and source_classifier")
        if dqn_config.n_envs != 1:
            raise ValueError(
                f"train_on_target: method 'options' supports dqn_config.n_envs = 1 only, got {dqn_config.n_envs}"
            )
        if not 0.0 <= source_tc <= 1.0:
            raise ValueError(f"train_on_target: source_tc must be in [0, 1], got {source_tc!r}")
    if method == "share_weights" and source_dqn_path is None:
        raise ValueError("train_on_target: method 'share_weights' needs source_dqn_path")
    dqn_config = replace(dqn_config, total_steps=int(steps))
    vec_env = make_vec_env(env_id, n_envs=dqn_config.n_envs, seed=seed, env_kwargs=dict(env_kwargs or {}))
    model = make_dqn(vec_env, dqn_config, seed=seed, device=device)

    option_targets = None
    if method == "share_weights":
        assert source_dqn_path is not None
        load_source_weights(model, source_dqn_path)
    elif method == "options":
        assert source_quotient is not None and source_classifier is not None
        num_actions = int(model.action_space.n)  # type: ignore[attr-defined]
        if source_classifier.num_actions != num_actions:
            raise ValueError(
                f"train_on_target: the source classifier scores {source_classifier.num_actions} actions, "
                f"the target env {env_id} has {num_actions} (train them at the same image size)"
            )
        options_seed, values_seed = np.random.SeedSequence(seed).spawn(2)
        max_length = option_max_length if option_max_length is not None else _env_max_steps(vec_env)
        option_set = OptionSet.from_quotient(
            source_quotient,
            source_classifier,
            tc=source_tc,
            rng=np.random.default_rng(options_seed),
            max_length=max_length,
        )
        values = OptionValues(
            len(option_set), option_alpha, option_epsilon, option_gamma, rng=np.random.default_rng(values_seed)
        )
        model = OptionsDQN.from_dqn(model, option_set, values)
        option_targets = option_set.targets

    recorder = _EpisodeRecorder(
        every=max(1, int(steps) // dqn_config.n_envs // _SERIES_POINTS),
        stop_window=(window, rate) if stop_at_target else None,
    )
    callbacks: list[BaseCallback] = [recorder] + ([callback] if callback is not None else [])
    start = time.perf_counter()
    model.learn(
        total_timesteps=int(steps),
        callback=CallbackList(callbacks),
        log_interval=None,  # type: ignore[arg-type]  (None: SB3 never dumps its logs)
        progress_bar=progress,
    )
    wall = time.perf_counter() - start

    episodes = len(recorder.end_steps)
    if isinstance(model, OptionsDQN):
        no_option = model.option_values.no_option
        choices = np.asarray(model.episode_choices[:episodes], dtype=np.int64)
        episode_options = np.where(choices == no_option, NO_OPTION, choices)
        option_steps = np.asarray(model.episode_option_steps[:episodes], dtype=np.int64)
        option_values = model.option_values.values.copy()
    else:
        episode_options = np.full(episodes, NO_OPTION, dtype=np.int64)
        option_steps = np.zeros(episodes, dtype=np.int64)
        option_values = None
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
        episode_options=episode_options,
        episode_option_steps=option_steps,
        steps_to_80pct=steps_to_success_rate(end_steps, successes, window=window, rate=rate),
        option_values=option_values,
        option_targets=option_targets,
        loss_step=np.asarray(recorder.loss_step, dtype=np.int64),
        loss=np.asarray(recorder.loss, dtype=np.float64),
        epsilon_step=np.asarray(recorder.epsilon_step, dtype=np.int64),
        epsilon=np.asarray(recorder.epsilon, dtype=np.float64),
        num_timesteps=int(model.num_timesteps),
        wall_seconds=wall,
        model=model,
    )
