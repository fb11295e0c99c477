"""DQN collection throughput: env steps/s with training, next to the bare SB3 train-step rate (SPEC 8).

Usage: ``python bench/bench_dqn.py [--steps N] [--train-steps N] [--only NAME]``

For each scale, ``collect_with_dqn`` runs ``learning_starts + steps`` env steps of 2-puck
stacking (so ``steps`` of them with one gradient step each, the paper's setting), then, on the
filled replay buffer, ``model.train(gradient_steps=N, batch_size=32)`` is timed alone, and so
is greedy action selection for one state. Scales:

* 112x112, the paper's network (paper scale);
* 56x56 with the finer network (second conv stride 1, 14x14 maps), the size at which every
  puck stays reachable;
* 56x56 with the slim network of ``scale=small`` (the finer network's output stride with fewer
  and smaller filters, ``conf/scale/small.yaml``);
* 56x56 with the paper's network, for comparison (cheap, but leaves pucks unreachable).

torch runs on one thread (``torch.set_num_threads(1)``): on a shared 2-core machine more threads
make a training step much slower (SPEC 8). Rates are given by wall clock and by process CPU time;
on a busy machine the CPU figure is the one to compare. The whole run takes about two minutes on
an idle 2-core CPU.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import torch as th
from omegaconf import OmegaConf

from opi_runner.dqn import DQNConfig, collect_with_dqn

SMALL_SCALE = Path(__file__).resolve().parents[1] / "conf" / "scale" / "small.yaml"
SLIM_LAYERS = tuple(tuple(layer) for layer in OmegaConf.load(SMALL_SCALE).collect.dqn.conv_layers)
# (name, env kwargs, DQNConfig overrides)
SCALES = (
    ("112x112 paper net", {"num_cells": 4, "cell_size": 28}, {"second_stride": 2}),
    ("56x56 finer net", {"num_cells": 4, "cell_size": 14}, {"second_stride": 1}),
    ("56x56 slim net", {"num_cells": 4, "cell_size": 14}, {"conv_layers": SLIM_LAYERS}),
    ("56x56 paper net", {"num_cells": 4, "cell_size": 14}, {"second_stride": 2}),
)


def _timed(fn) -> tuple[float, float]:
    """(wall seconds, process CPU seconds) of ``fn()``."""
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - wall, time.process_time() - cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=100, help="env steps with training per scale")
    parser.add_argument("--train-steps", type=int, default=20, help="bare gradient steps timed per scale")
    parser.add_argument("--only", default="", help="run only the scales whose name contains this text")
    args = parser.parse_args()

    th.set_num_threads(1)
    print(
        f"torch {th.__version__}, {th.get_num_threads()} thread, {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}"
    )
    header = f"{'scale':<20} {'collect steps/s':>16} {'(cpu)':>8} {'train step ms':>14} {'(cpu)':>8}"
    print(f"{header} {'act ms':>8} {'(cpu)':>8}")
    for name, env_kwargs, network in (scale for scale in SCALES if args.only in scale[0]):
        config = DQNConfig(total_steps=60 + args.steps, optimizer="adam", **network)
        result = {}

        def collect() -> None:
            result["out"] = collect_with_dqn("opi/PucksStack2-v0", env_kwargs, config, seed=0, last_n=1, device="cpu")

        wall, cpu = _timed(collect)
        _, model, metrics = result["out"]
        steps = metrics["num_timesteps"]
        train_wall, train_cpu = _timed(lambda: model.train(gradient_steps=args.train_steps, batch_size=32))
        obs = model.replay_buffer.sample(1).observations
        obs = {k: v.cpu().numpy().reshape(model.observation_space[k].shape or ()) for k, v in obs.items()}
        reps = 50
        act_wall, act_cpu = _timed(lambda: [model.predict(obs, deterministic=True) for _ in range(reps)])
        print(
            f"{name:<20} {steps / wall:>16.1f} {steps / cpu:>8.1f} {1e3 * train_wall / args.train_steps:>14.1f} "
            f"{1e3 * train_cpu / args.train_steps:>8.1f} {1e3 * act_wall / reps:>8.2f} {1e3 * act_cpu / reps:>8.2f}"
        )
    print("collect: env steps/s over learning_starts (60 random steps) + --steps steps with one update each;")
    print("train step: DQN.train on a batch of 32 (online + target pass, backward, optimizer); act: greedy predict().")
    print(f"load average at the end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
