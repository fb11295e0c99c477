"""Initial experience for the pucks world: train the paper's DQN and keep its last transitions.

SPEC 2: a fully convolutional DQN (:mod:`opi_runner.dqn.policy`) explores with epsilon annealed
1.0 -> 0.1 over 40 000 steps; the OPI dataset is the last 20 000 transitions. Training runs on
stable-baselines3's DQN; a callback records every env step, so the dataset is exactly the
experience the agent had (SB3's replay buffer holds only ``buffer_size`` of it).

Differences from the paper's reference, all configurable or documented: uniform replay
(SB3 has no prioritized replay), and the optimizer is selectable because the paper's Momentum
setting did not learn within 40 000 steps in our trials while Adam did (SPEC 8).
"""

from __future__ import annotations

import json
import time
import warnings
from dataclasses import asdict
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from opi_runner.dqn.config import DQNConfig
from opi_runner.dqn.policy import FCNDQNPolicy
from opi_runner.episodes import episode_success
from opi_runner.experience import TransitionStore
from opi_runner.progress import LoggedProgress, interactive

# Loss and epsilon series are thinned to about this many points (MLflow logs each one).
_SERIES_POINTS = 1000
# The evaluation env's seed is the run's seed plus this: never an env seed training used.
EVAL_SEED_OFFSET = 1_000_003


def _policy_kwargs(config: DQNConfig) -> dict[str, Any]:
    """``policy_kwargs`` for ``DQN(FCNDQNPolicy, ...)``: network layers, optimizer, precision."""
    if config.optimizer == "momentum":
        optimizer_class, optimizer_kwargs = th.optim.SGD, {"momentum": config.momentum}
    else:
        optimizer_class, optimizer_kwargs = th.optim.Adam, {}
    return {
        "conv_layers": config.network_layers(),
        "optimizer_class": optimizer_class,
        "optimizer_kwargs": optimizer_kwargs,
        "precision": config.precision,
    }


def make_dqn(
    env: Any, config: DQNConfig, seed: int | None = None, device: str = "auto", dqn_class: type[DQN] = DQN
) -> DQN:
    """An SB3 ``DQN`` with :class:`~opi_runner.dqn.policy.FCNDQNPolicy` set up from ``config``.

    :param env: a pucks-world env or SB3 ``VecEnv`` (Dict image + hand observation).
    :param config: hyperparameters.
    :param seed: seeds python, numpy, torch, the env and the action space (SB3 ``seed``).
    :param device: torch device, ``"auto"`` picks CUDA when available.
    :param dqn_class: ``DQN`` or a subclass with the same constructor.
    """
    model = dqn_class(
        FCNDQNPolicy,
        env,
        learning_rate=config.learning_rate,
        buffer_size=config.buffer_size,
        learning_starts=config.learning_starts,
        batch_size=config.batch_size,
        tau=1.0,
        gamma=config.gamma,
        train_freq=config.train_freq,
        gradient_steps=config.gradient_steps,
        target_update_interval=config.target_update_interval,
        # SB3 anneals over a fraction of learn()'s budget; above 1 it simply stops part-way.
        exploration_fraction=config.exploration_steps / config.total_steps,
        exploration_initial_eps=config.exploration_initial_eps,
        exploration_final_eps=config.exploration_final_eps,
        max_grad_norm=config.max_grad_norm,
        policy_kwargs=_policy_kwargs(config),
        seed=seed,
        device=device,
        verbose=0,
    )
    if config.precision == "bfloat16" and model.device.type == "cpu" and not native_cpu_bfloat16():
        warnings.warn(
            "precision='bfloat16' on a CPU without AVX-512 BF16 or AMX (or with oneDNN capped below them): "
            "torch emulates bfloat16 there, slower than float32",
            stacklevel=2,
        )
    return model


def native_cpu_bfloat16() -> bool:
    """Whether oneDNN computes bfloat16 convolutions natively on this CPU (AVX-512 BF16, AMX)."""
    return bool(th.ops.mkldnn._is_mkldnn_bf16_supported())


class GuidedExplorationDQN(DQN):
    """SB3's DQN whose exploratory actions (the warm-up's and epsilon's) are, with probability
    ``succeed_prob``, a uniformly random state-changing action (the env's
    ``successful_action_mask()``) instead of a uniform pixel; greedy actions are unchanged.

    The epsilon draw is SB3's (one per vectorised step); the random numbers come from numpy's
    global generator, which SB3 seeds, so a run is reproducible.
    """

    succeed_prob: float = 0.0

    def _sample_action(
        self, learning_starts: int, action_noise: Any = None, n_envs: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        warm_up = self.num_timesteps < learning_starts
        if not warm_up and np.random.rand() >= self.exploration_rate:
            action, _ = self.policy.predict(self._last_obs, deterministic=False)  # type: ignore[arg-type]
        else:
            action = np.array([self._explore(i) for i in range(n_envs)])
        return action, action

    def _explore(self, env_index: int) -> int:
        if np.random.rand() < self.succeed_prob:
            assert self.env is not None
            mask = self.env.env_method("successful_action_mask", indices=[env_index])[0]
            candidates = np.flatnonzero(mask)
            if len(candidates):
                return int(np.random.choice(candidates))
        return int(self.action_space.sample())


class _StepFlags(gym.Wrapper):
    """Copies the step's own ``terminated``/``truncated`` into ``info``.

    SB3's VecEnv folds them into ``done`` and ``info["TimeLimit.truncated"]``, which is False
    when both are set; the dataset keeps the env's flags as they were.
    """

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        info = dict(info)
        info["opi_terminated"], info["opi_truncated"] = bool(terminated), bool(truncated)
        return obs, reward, terminated, truncated, info


class ProgressLog(BaseCallback):
    """``learn``'s progress as log lines (:class:`opi_runner.progress.LoggedProgress`), where no
    terminal shows SB3's bar: ``transfer: 25% (25000/100000), 12:02 elapsed, ~36:06 left``."""

    def __init__(self, total_steps: int, desc: str) -> None:
        super().__init__()
        self.progress = LoggedProgress(total=total_steps, desc=desc)

    def _on_step(self) -> bool:
        self.progress.update(self.num_timesteps - self.progress.n)
        return True


def progress_callbacks(progress: bool, total_steps: int, desc: str) -> tuple[bool, list[BaseCallback]]:
    """How ``learn`` shows progress: ``(progress_bar, callbacks)``, SB3's own bar on a terminal,
    else a :class:`ProgressLog` (nothing unless ``progress``)."""
    if not progress:
        return False, []
    if interactive():
        return True, []
    return False, [ProgressLog(total_steps, desc)]


class TrainingSeriesRecorder(BaseCallback):
    """Thinned training series of an SB3 DQN run: the loss averaged over blocks of ``every``
    updates and epsilon sampled every ``every`` vectorised steps (MLflow logs each point).

    Subclasses call :meth:`_record_epsilon` from their ``_on_step``.
    """

    def __init__(self, every: int) -> None:
        super().__init__()
        self.every = every
        self.loss_step: list[int] = []
        self.loss: list[float] = []
        self.epsilon_step: list[int] = []
        self.epsilon: list[float] = []
        self._pending_loss: list[float] = []
        self._updates_seen = 0

    def _on_rollout_start(self) -> None:
        self._read_loss()

    def _on_training_end(self) -> None:
        self._read_loss(flush=True)

    def _read_loss(self, flush: bool = False) -> None:
        # DQN.train() logs the mean loss of its gradient steps; it runs between rollouts.
        if self.model._n_updates > self._updates_seen:
            self._updates_seen = self.model._n_updates
            self._pending_loss.append(float(self.model.logger.name_to_value["train/loss"]))
        if self._pending_loss and (flush or len(self._pending_loss) >= self.every):
            self.loss_step.append(self.model.num_timesteps)
            self.loss.append(float(np.mean(self._pending_loss)))
            self._pending_loss = []

    def _record_epsilon(self) -> None:
        if (self.n_calls - 1) % self.every == 0:
            # SB3 moves the schedule on after the callbacks: this is the epsilon of this step.
            self.epsilon_step.append(self.num_timesteps)
            self.epsilon.append(float(self.model.exploration_schedule(self.model._current_progress_remaining)))


class _Recorder(TrainingSeriesRecorder):
    """Records the last ``capacity`` transitions of every env step, plus training metrics.

    Transitions are kept in a ring of observations; a next observation is the following
    observation of the same env, or the terminal observation SB3 puts in ``info`` when the
    episode ended there (the VecEnv has already reset). So the ring stores each image once.
    Epsilon is sampled every ``every`` vectorised steps and the loss averaged over blocks of
    ``every`` updates, so the series stay short for long runs; episodes are all kept.
    """

    def __init__(self, capacity: int, every: int) -> None:
        super().__init__(every)
        self.capacity = capacity
        self.count = 0
        self.ring: dict[str, np.ndarray] | None = None
        self.terminal: dict[int, dict[str, np.ndarray]] = {}
        self.episode_step: list[int] = []
        self.episode_reward: list[float] = []
        self.episode_length: list[int] = []
        self.episode_success: list[bool] = []

    def _init_callback(self) -> None:
        n = self.training_env.num_envs
        self.n_envs = n
        self.is_start = np.ones(n, dtype=bool)
        self.current = {k: np.array(v, copy=True) for k, v in self.model._last_obs.items()}
        shapes = {k: (v.shape[1:], v.dtype) for k, v in self.current.items()}
        cap = self.capacity
        self.ring = {f"obs.{k}": np.zeros((cap, *shape), dtype=dtype) for k, (shape, dtype) in shapes.items()}
        self.ring.update(
            actions=np.zeros(cap, np.int64),
            rewards=np.zeros(cap, np.float32),
            terminated=np.zeros(cap, bool),
            truncated=np.zeros(cap, bool),
            done=np.zeros(cap, bool),
            is_start=np.zeros(cap, bool),
            labels=np.full(cap, -1, np.int64),
        )
        self.any_label = False
        self.layouts: np.ndarray | None = None  # (cap, ...) info["layout"] of every next state, if the env gives one

    def _on_step(self) -> bool:
        assert self.ring is not None
        new_obs, infos = self.locals["new_obs"], self.locals["infos"]
        actions, rewards, dones = self.locals["actions"], self.locals["rewards"], self.locals["dones"]
        self._record_epsilon()
        for i in range(self.n_envs):
            slot = self.count % self.capacity
            self.terminal.pop(self.count - self.capacity, None)
            for key, value in self.current.items():
                self.ring[f"obs.{key}"][slot] = value[i]
            info = infos[i]
            label = info.get("action_label")
            self.any_label |= label is not None
            self.ring["actions"][slot] = int(np.asarray(actions).reshape(-1)[i])
            self.ring["rewards"][slot] = float(rewards[i])
            self.ring["terminated"][slot] = info["opi_terminated"]
            self.ring["truncated"][slot] = info["opi_truncated"]
            self.ring["done"][slot] = bool(dones[i])
            self.ring["is_start"][slot] = self.is_start[i]
            self.ring["labels"][slot] = -1 if label is None else int(label)
            layout = info.get("layout")
            if layout is not None:
                if self.layouts is None:
                    self.layouts = np.zeros((self.capacity, *np.shape(layout)), np.int16)
                self.layouts[slot] = layout
            if dones[i]:
                final = info["terminal_observation"]
                self.terminal[self.count] = {key: np.array(final[key], copy=True) for key in self.current}
                episode = info.get("episode", {})
                self.episode_step.append(self.num_timesteps - self.n_envs + i + 1)
                self.episode_reward.append(float(episode.get("r", np.nan)))
                self.episode_length.append(int(episode.get("l", -1)))
                self.episode_success.append(
                    episode_success(info, bool(self.ring["terminated"][slot]), float(rewards[i]))
                )
            self.is_start[i] = bool(dones[i])
            self.count += 1
        self.current = {k: np.array(v, copy=True) for k, v in new_obs.items()}
        return True

    def store(self) -> TransitionStore:
        """The recorded transitions, oldest first (env-interleaved when ``n_envs > 1``)."""
        assert self.ring is not None
        kept = min(self.count, self.capacity)
        if kept == 0:
            raise ValueError("collect_with_dqn: no transitions were recorded")
        g = np.arange(self.count - kept, self.count)
        slots = g % self.capacity
        keys = list(self.current)
        obs = {k: self.ring[f"obs.{k}"][slots] for k in keys}
        nxt = {k: np.empty_like(v) for k, v in obs.items()}
        done = self.ring["done"][slots]
        within = ~done & (g + self.n_envs < self.count)
        tail = ~done & ~within
        for k in keys:
            nxt[k][within] = self.ring[f"obs.{k}"][(g[within] + self.n_envs) % self.capacity]
            # Transitions of the last vectorised step lead to the envs' current observations.
            nxt[k][tail] = self.current[k][g[tail] % self.n_envs]
            for row in np.nonzero(done)[0]:
                nxt[k][row] = self.terminal[int(g[row])][k]
        return TransitionStore(
            observations=obs,
            actions=self.ring["actions"][slots],
            rewards=self.ring["rewards"][slots],
            next_observations=nxt,
            terminated=self.ring["terminated"][slots],
            truncated=self.ring["truncated"][slots],
            is_start=self.ring["is_start"][slots],
            labels=self.ring["labels"][slots] if self.any_label else None,
            next_layouts=None if self.layouts is None else self.layouts[slots],
        )


def collect_with_dqn(
    env_id: str,
    env_kwargs: dict[str, Any] | None,
    config: DQNConfig,
    seed: int,
    last_n: int = 20_000,
    device: str = "auto",
    progress: bool = False,
    callback: BaseCallback | None = None,
) -> tuple[TransitionStore, DQN, dict[str, Any]]:
    """Train the paper's DQN for ``config.total_steps`` and return its last transitions.

    Every env step is recorded as it happens (observation, action, reward, next observation
    with SB3's auto-reset undone, terminated, truncated, is_start, ``info["action_label"]``);
    the last ``last_n`` form the OPI dataset, in step order; with ``n_envs > 1`` the envs'
    transitions interleave (row ``i + n_envs`` is the same env's step after row ``i``). Same
    seed, same result on CPU. The global torch thread setting is left to the caller. Memory:
    the dataset holds ``2 * last_n`` images (about 2 GB for 20 000 at 112x112, float32) and
    SB3's replay buffer ``2 * buffer_size`` more.

    :param env_id: Gymnasium id of a pucks-world env (``opi/PucksStack2-v0``, ...).
    :param env_kwargs: keyword arguments for ``gymnasium.make``.
    :param config: DQN hyperparameters.
    :param seed: seeds SB3 (python, numpy, torch), the envs (``seed + i`` for env ``i``) and
        the action spaces.
    :param last_n: transitions to keep (>= 1); fewer when training made fewer.
    :param device: torch device for the networks.
    :param progress: show progress: SB3's bar on a terminal, else log lines (:func:`progress_callbacks`).
    :param callback: an extra SB3 callback, called after the recorder at every step.
    :return: ``(store, model, metrics)``. ``metrics`` holds numpy arrays, each series with
        the env steps it belongs to: ``step`` (env steps done when each episode ended) with
        ``episode_reward``, ``episode_length`` and ``episode_success`` (terminated at the
        goal), one entry per episode; ``loss_step`` with ``loss``, the mean Huber loss of
        blocks of updates; ``epsilon_step`` with ``epsilon``, the schedule's value. The loss
        and epsilon series have about 1 000 points at most (every update and every step for
        runs up to 1 000 steps). Also the scalars ``num_timesteps``, ``wall_seconds``,
        ``steps_per_second`` and ``greedy_success_rate`` (:func:`greedy_success_rate` over
        ``config.eval_episodes``).
    :raises ValueError: ``last_n < 1``, or spaces the policy cannot handle.
    """
    if int(last_n) != last_n or last_n < 1:
        raise ValueError(f"collect_with_dqn: last_n must be an integer >= 1, got {last_n!r}")
    env_kwargs = dict(env_kwargs or {})
    vec_env = make_vec_env(env_id, n_envs=config.n_envs, seed=seed, env_kwargs=env_kwargs, wrapper_class=_StepFlags)
    if config.explore_succeed_prob > 0:
        model = make_dqn(vec_env, config, seed=seed, device=device, dqn_class=GuidedExplorationDQN)
        model.succeed_prob = config.explore_succeed_prob  # type: ignore[attr-defined]
    else:
        model = make_dqn(vec_env, config, seed=seed, device=device)
    steps = -(-config.total_steps // config.n_envs) * config.n_envs
    recorder = _Recorder(capacity=min(int(last_n), steps), every=max(1, steps // config.n_envs // _SERIES_POINTS))
    bar, shown = progress_callbacks(progress, config.total_steps, "DQN collect")
    callbacks: list[BaseCallback] = [recorder, *shown] + ([callback] if callback is not None else [])
    start = time.perf_counter()
    model.learn(
        total_timesteps=config.total_steps,
        callback=CallbackList(callbacks),
        log_interval=None,  # type: ignore[arg-type]  (None: SB3 never dumps its logs)
        progress_bar=bar,
    )
    wall = time.perf_counter() - start

    success_rate = greedy_success_rate(model, env_id, env_kwargs, config.eval_episodes, seed=seed + EVAL_SEED_OFFSET)
    store = recorder.store()
    spec = vec_env.envs[0].unwrapped.spec  # type: ignore[attr-defined]
    store.env_id = env_id
    store.env_kwargs = json.loads(json.dumps(dict(spec.kwargs) if spec is not None else env_kwargs, default=str))
    store.metadata = {
        "collector": "dqn",
        "seed": seed,
        "last_n": int(last_n),
        "config": json.loads(json.dumps(asdict(config), default=str)),
    }
    metrics: dict[str, Any] = {
        "step": np.asarray(recorder.episode_step, dtype=np.int64),
        "episode_reward": np.asarray(recorder.episode_reward, dtype=np.float64),
        "episode_length": np.asarray(recorder.episode_length, dtype=np.int64),
        "episode_success": np.asarray(recorder.episode_success, dtype=bool),
        "loss_step": np.asarray(recorder.loss_step, dtype=np.int64),
        "loss": np.asarray(recorder.loss, dtype=np.float64),
        "epsilon_step": np.asarray(recorder.epsilon_step, dtype=np.int64),
        "epsilon": np.asarray(recorder.epsilon, dtype=np.float64),
        "num_timesteps": int(model.num_timesteps),
        "wall_seconds": wall,
        "steps_per_second": model.num_timesteps / max(wall, 1e-9),
        "greedy_success_rate": success_rate,
    }
    return store, model, metrics


def greedy_success_rate(model: DQN, env_id: str, env_kwargs: dict[str, Any], episodes: int, seed: int) -> float:
    """Fraction of ``episodes`` greedy episodes (SB3's ``evaluate_policy``, deterministic
    actions, ties broken at random) that reach the goal in a fresh env; NaN for 0 episodes."""
    if episodes == 0:
        return float("nan")
    env = make_vec_env(env_id, n_envs=1, seed=seed, env_kwargs=env_kwargs)
    successes: list[bool] = []

    def record(local: dict[str, Any], _: dict[str, Any]) -> None:
        if local["done"]:
            info = local["info"]
            terminated = not info.get("TimeLimit.truncated", False)
            successes.append(episode_success(info, terminated, float(local["reward"])))

    evaluate_policy(model, env, n_eval_episodes=episodes, deterministic=True, callback=record, warn=False)
    env.close()
    return float(np.mean(successes))
