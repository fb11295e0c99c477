"""Environment throughput: steps/s and resets/s of every registered ``opi/`` id (SPEC 8).

Usage: ``python bench/bench_envs.py [--steps N] [--resets N] [--seconds S]``

Every env is built with ``gymnasium.make(id)`` (so with the wrappers it adds) at its registered
size (112x112 for the pucks world) and driven by

* (a) a uniform random policy over all actions, resets included (the reference's measurement;
  the actions are drawn in bulk beforehand so the figure is the env's, not the sampler's);
* (b) a policy that only takes succeeding actions, one drawn uniformly from
  ``successful_action_mask()`` at every step (the mask is part of the cost);
* plain ``reset()`` calls.

Rates are reported by wall clock and by process CPU time: on a shared machine the CPU figure is
the one to compare with the reference (measured on a 2-core CPU, SPEC 8). A measurement stops at
its step count or its time budget, whichever comes first, so the whole run stays near a minute.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from collections.abc import Callable

import gymnasium as gym
import numpy as np

import opi_runner  # noqa: F401  (registers the opi/ ids)
from opi_runner.envs import ENV_SPECS

# SPEC 8: the reference's numpy envs under a uniform random policy on a 2-core CPU.
REFERENCE_STEPS = {
    "opi/PucksStack2-v0": 55_000,
    "opi/PucksWorld-v0": 55_000,  # the same task (2-puck stacking)
    "opi/PucksStack3-v0": 39_000,
    "opi/PucksTwoStacks-v0": 30_000,
    "opi/BlocksWorld-v0": 141_000,
}
REFERENCE_RESETS = {"opi/PucksStack3-v0": 6_700}


def _timed(loop: Callable[[float], int], budget_s: float) -> tuple[float, float, int]:
    """Run ``loop(deadline) -> count``; return (count/wall s, count/CPU s, count)."""
    wall0, cpu0 = time.perf_counter(), time.process_time()
    count = loop(wall0 + budget_s)
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    return count / wall, count / max(cpu, 1e-9), count


def bench_random(env: gym.Env, steps: int, budget_s: float, seed: int = 0) -> tuple[float, float, int]:
    """Uniform random actions over the whole action space, resets included."""
    actions = np.random.default_rng(seed).integers(0, env.action_space.n, size=steps).tolist()
    step, reset = env.step, env.reset

    def loop(deadline: float) -> int:
        done = 0
        for start in range(0, steps, 1000):
            for a in actions[start : start + 1000]:
                _, _, terminated, truncated, _ = step(a)
                if terminated or truncated:
                    reset()
            done = min(start + 1000, steps)
            if time.perf_counter() > deadline:
                break
        return done

    env.reset(seed=seed)
    return _timed(loop, budget_s)


def bench_succeeding(env: gym.Env, steps: int, budget_s: float, seed: int = 0) -> tuple[float, float, int]:
    """Only actions that change the state, one uniformly from ``successful_action_mask()``."""
    mask_fn = env.unwrapped.successful_action_mask
    rng = np.random.default_rng(seed)
    step, reset = env.step, env.reset

    def loop(deadline: float) -> int:
        for i in range(steps):
            choices = np.flatnonzero(mask_fn())
            _, _, terminated, truncated, _ = step(int(choices[int(rng.random() * len(choices))]))
            if terminated or truncated:
                reset()
            if i % 256 == 255 and time.perf_counter() > deadline:
                return i + 1
        return steps

    env.reset(seed=seed)
    return _timed(loop, budget_s)


def bench_resets(env: gym.Env, resets: int, budget_s: float, seed: int = 0) -> tuple[float, float, int]:
    """Plain ``reset()`` calls (seeded once)."""
    reset = env.reset

    def loop(deadline: float) -> int:
        for i in range(resets):
            reset()
            if i % 256 == 255 and time.perf_counter() > deadline:
                return i + 1
        return resets

    env.reset(seed=seed)
    return _timed(loop, budget_s)


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:,.0f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=100_000, help="random-policy steps per env (default 100000)")
    parser.add_argument("--resets", type=int, default=5_000, help="resets per env (default 5000)")
    parser.add_argument("--seconds", type=float, default=2.5, help="time budget per measurement (default 2.5)")
    args = parser.parse_args()
    if args.steps < 1 or args.resets < 1 or args.seconds <= 0:
        parser.error("--steps and --resets must be >= 1 and --seconds > 0")

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"# Environment throughput\n\n{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"load average {load:.2f} at start; Python {platform.python_version()}, numpy {np.__version__}, "
        f"gymnasium {gym.__version__}. Steps/s and resets/s as wall clock / process CPU time.\n"
    )
    header = (
        "| env id | random steps/s (wall / CPU) | reference | succeeding-actions steps/s (wall / CPU) "
        "| resets/s (wall / CPU) | reference resets/s |"
    )
    print(header)
    print("|---|---|---|---|---|---|")
    notes = []
    total0 = time.perf_counter()
    for env_id in ENV_SPECS:
        try:
            env = gym.make(env_id)
        except (ImportError, AttributeError, gym.error.Error) as exc:  # module not written yet
            print(
                f"| {env_id} | skipped | {_fmt(REFERENCE_STEPS.get(env_id))} | skipped | skipped | "
                f"{_fmt(REFERENCE_RESETS.get(env_id))} |"
            )
            notes.append(f"{env_id}: skipped ({type(exc).__name__}: {exc})")
            continue
        random_wall, random_cpu, _ = bench_random(env, args.steps, args.seconds)
        if hasattr(env.unwrapped, "successful_action_mask"):
            succ_wall, succ_cpu, _ = bench_succeeding(env, max(args.steps // 5, 1), args.seconds)
            succeeding = f"{_fmt(succ_wall)} / {_fmt(succ_cpu)}"
        else:
            succeeding = "n/a (no successful_action_mask)"
        reset_wall, reset_cpu, _ = bench_resets(env, args.resets, args.seconds / 2)
        env.close()
        print(
            f"| {env_id} | {_fmt(random_wall)} / {_fmt(random_cpu)} | {_fmt(REFERENCE_STEPS.get(env_id))} "
            f"| {succeeding} | {_fmt(reset_wall)} / {_fmt(reset_cpu)} | {_fmt(REFERENCE_RESETS.get(env_id))} |",
            flush=True,
        )
    print()
    for note in notes:
        print(f"- {note}")
    load_end = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"- total {time.perf_counter() - total0:.1f} s; load average {load_end:.2f} at the end")


if __name__ == "__main__":
    main()
