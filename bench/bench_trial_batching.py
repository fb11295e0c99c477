"""Would batching a Table 1 cell's trials into one grouped network speed up a DQN update?

Issue #12 suggests training the trials of a cell as one model, several DQNs through one grouped
convolution, so that the slim network's small convolutions fill the cores. This benchmark
measures the idea before anyone builds the lockstep training loop it needs: ``G`` copies of the
``scale=small`` network (``conf/scale/small.yaml``'s layers, 56x56 input) as one network whose
convolutions have ``groups=G``, against one copy, each doing a DQN update's work on a batch of
32 per trial (a target pass without gradients, an online pass, backward, Adam). It prints the
time per trial-update for each ``G`` and memory format, and the gain over ``G = 1``.

Usage: ``python bench/bench_trial_batching.py [--groups 1 2 5] [--updates N] [--rounds N]``

One torch thread, as a sweep's jobs run. Measured on this 2-core machine (the README's speed
section has the figures): no gain worth a lockstep loop, see there.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import torch as th
import yaml
from torch import nn

ROOT = Path(__file__).resolve().parents[1]
BATCH, SIZE = 32, 56


def slim_layers() -> list[list[int]]:
    """(filters, kernel, stride) per layer of the ``scale=small`` DQN."""
    scale = yaml.safe_load((ROOT / "conf" / "scale" / "small.yaml").read_text())
    return scale["collect"]["dqn"]["conv_layers"]


def grouped_net(layers: list[list[int]], groups: int) -> nn.Sequential:
    """``groups`` independent copies of the network as one: every convolution has ``groups``."""
    modules: list[nn.Module] = []
    channels = 1
    for i, (filters, kernel, stride) in enumerate(layers):
        padding = (kernel - 1) // 2 if stride == 1 else (kernel - stride) // 2
        modules.append(nn.Conv2d(channels * groups, filters * groups, kernel, stride, padding, groups=groups))
        if i < len(layers) - 1:
            modules.append(nn.ReLU())
        channels = filters
    return nn.Sequential(*modules)


def seconds_per_update(groups: int, channels_last: bool, updates: int) -> float:
    """Wall seconds of one grouped update (all ``groups`` trials at once)."""
    th.manual_seed(0)
    layers = slim_layers()
    online, target = grouped_net(layers, groups), grouped_net(layers, groups)
    fmt = th.channels_last if channels_last else th.contiguous_format
    online, target = online.to(memory_format=fmt), target.to(memory_format=fmt)
    optimizer = th.optim.Adam(online.parameters(), lr=1e-4)
    obs = th.randn(BATCH, groups, SIZE, SIZE).contiguous(memory_format=fmt)
    next_obs = th.randn(BATCH, groups, SIZE, SIZE).contiguous(memory_format=fmt)

    def update() -> None:
        with th.no_grad():
            bootstrap = target(next_obs).amax(dim=(2, 3))
        loss = nn.functional.smooth_l1_loss(online(obs).mean(dim=(2, 3)), bootstrap)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    for _ in range(5):
        update()
    start = time.perf_counter()
    for _ in range(updates):
        update()
    return (time.perf_counter() - start) / updates


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--groups", type=int, nargs="+", default=[1, 2, 5])
    parser.add_argument("--updates", type=int, default=40)
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds; medians are reported")
    args = parser.parse_args()
    th.set_num_threads(1)
    print(f"load average before: {os.getloadavg()[0]:.2f}")
    print("| memory format | trials per network | ms per trial-update | vs one trial |")
    print("|---|---|---|---|")
    for channels_last in (False, True):
        times: dict[int, list[float]] = {g: [] for g in args.groups}
        for _ in range(args.rounds):
            for g in args.groups:
                times[g].append(seconds_per_update(g, channels_last, args.updates) / g)
        single = statistics.median(times[args.groups[0]])
        for g in args.groups:
            per_trial = statistics.median(times[g])
            fmt = "channels_last" if channels_last else "contiguous"
            print(f"| {fmt} | {g} | {per_trial * 1e3:.1f} | {single / per_trial:.2f}x |")
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
