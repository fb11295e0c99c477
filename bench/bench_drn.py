"""State Projection throughput of the DRN classifier, next to a bare forward pass.

For each image size and filter cap it times, on the same pucks-world states:

* ``bare``: the network's batched forward pass alone (per-pixel logits of the hand's maps,
  upsampled to full size), batch by batch as ``predict_all_actions`` batches them;
* ``projection``: ``DRNBlockClassifier.predict_all_actions`` (the same forward passes plus the
  calibrated argmax / max over blocks on the device and the transfer of int16 blocks and
  float32 confidences).

The two are interleaved and the median of ``--repeats`` runs is reported, so load from other
processes affects both alike. Projection should reach >= 0.8x the bare pass; the script exits
with status 1 when a configuration does not.

With ``--formats`` it instead times one training step (batch 64) in the default memory format
and in channels_last, interleaved, for the filter caps where channels_last is safe (>= 16, see
``opi_runner.classifiers.drn.memory_format_for``): the evidence for the format ``fit`` uses.

Usage::

    .venv/bin/python bench/bench_drn.py            # 112 and 56 px, filters 32 and 16
    .venv/bin/python bench/bench_drn.py --threads 2  # only when nothing else heavy runs
    .venv/bin/python bench/bench_drn.py --formats    # train step: contiguous vs channels_last
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch

from opi_runner.classifiers.drn import DilatedResidualNetwork, DRNBlockClassifier, memory_format_for
from opi_runner.envs.pucks_world import PucksWorldEnv

NUM_BLOCKS = 5  # a typical stack-2 partition size; the head's width barely matters


def pucks_states(size: int, count: int, seed: int) -> dict[str, np.ndarray]:
    """``count`` 2-puck states, every other one holding a puck."""
    env = PucksWorldEnv(task="stack", num_pucks=2, num_cells=size // 28, cell_size=28)
    rng = np.random.default_rng(seed)
    images, hands = [], []
    for i in range(count):
        obs, _ = env.reset(seed=seed + i)
        if i % 2:
            obs, *_ = env.step(int(rng.choice(np.flatnonzero(env.successful_action_mask()))))
        images.append(obs["image"])
        hands.append(int(obs["hand"]))
    return {"image": np.stack(images), "hand": np.asarray(hands, dtype=np.int64)}


def fitted_classifier(states: dict[str, np.ndarray], filters: int, batch: int, device: str) -> DRNBlockClassifier:
    """A classifier fitted for one step: throughput does not depend on the weights."""
    n = len(states["hand"])
    size = states["image"].shape[-1]
    rng = np.random.default_rng(0)
    clf = DRNBlockClassifier(
        filters=filters, steps=1, batch_size=8, predict_batch_size=batch, train_eval_samples=8, device=device
    )
    labels = np.arange(n) % NUM_BLOCKS
    clf.fit(states, rng.integers(0, size * size, n), labels, NUM_BLOCKS, seed=0)
    return clf


def bare_pass(clf: DRNBlockClassifier, states: dict[str, np.ndarray]) -> None:
    """The network alone, batch by batch, outputs left on the device."""
    network = clf.network_
    assert network is not None
    network.eval()
    images, hands = states["image"], states["hand"]
    with torch.inference_mode():
        for lo in range(0, len(hands), clf.predict_batch_size):
            x = torch.from_numpy(images[lo : lo + clf.predict_batch_size]).to(clf.device)
            x = x.contiguous(memory_format=clf.memory_format)
            h = torch.from_numpy(hands[lo : lo + clf.predict_batch_size]).to(clf.device)
            network(x, h)
        if clf.device.type == "cuda":
            torch.cuda.synchronize()


def train_step_seconds(size: int, filters: int, memory_format: torch.memory_format, steps: int) -> float:
    """Median seconds of one SGD step of batch 64 on random images (first step excluded)."""
    torch.manual_seed(0)
    network = DilatedResidualNetwork(NUM_BLOCKS, filters).to(memory_format=memory_format)
    optimizer = torch.optim.SGD(network.parameters(), lr=0.1, momentum=0.9)
    x = torch.rand(64, 1, size, size).contiguous(memory_format=memory_format)
    hand = torch.randint(0, 2, (64,))
    labels = torch.randint(0, NUM_BLOCKS, (64,))
    pixels = torch.randint(0, size * size, (64,))
    times = []
    for _ in range(steps + 1):
        start = time.perf_counter()
        maps = network(x, hand).flatten(2)
        logits = maps.gather(2, pixels.view(-1, 1, 1).expand(-1, NUM_BLOCKS, 1)).squeeze(2)
        loss = torch.nn.functional.cross_entropy(logits, labels)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        times.append(time.perf_counter() - start)
    return float(np.median(times[1:]))


def compare_formats(sizes: list[int], filters: list[int], repeats: int) -> None:
    print(f"{'size':>5} {'filters':>7} {'contiguous ms':>14} {'channels_last ms':>17} {'speed-up':>9}")
    for size in sizes:
        for width in filters:
            if memory_format_for(width) is not torch.channels_last:
                print(f"{size:>5} {width:>7}   channels_last unsafe at this width: not timed")
                continue
            steps = 3 if size >= 112 else 6
            pairs = [
                (
                    train_step_seconds(size, width, torch.contiguous_format, steps),
                    train_step_seconds(size, width, torch.channels_last, steps),
                )
                for _ in range(repeats)
            ]
            plain = float(np.median([p for p, _ in pairs]))
            last = float(np.median([c for _, c in pairs]))
            print(f"{size:>5} {width:>7} {plain * 1e3:>14.0f} {last * 1e3:>17.0f} {plain / last:>8.2f}x", flush=True)


def timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[112, 56])
    parser.add_argument("--filters", type=int, nargs="+", default=[32, 16])
    parser.add_argument(
        "--states", type=int, nargs="+", default=None, help="states per size (default 64 at 112, 256 at 56)"
    )
    parser.add_argument("--batch", type=int, default=64, help="states per forward pass")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (2 only on an idle 2-core machine)")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--formats", action="store_true", help="time a train step per memory format instead")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.formats:
        print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, CPU train step, batch 64")
        compare_formats(args.sizes, args.filters, args.repeats)
        return 0
    counts = args.states or [max(64, (112 // s) ** 2 * 64) for s in args.sizes]
    if len(counts) != len(args.sizes):
        parser.error("--states needs one count per size")

    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, device {args.device}, batch {args.batch}")
    print(f"{'size':>5} {'filters':>7} {'states':>6} {'bare states/s':>14} {'projection states/s':>20} {'ratio':>6}")
    ok = True
    for size, count in zip(args.sizes, counts):
        states = pucks_states(size, count, seed=0)
        for filters in args.filters:
            clf = fitted_classifier(states, filters, args.batch, args.device)
            # Warm-up: first calls allocate and pick kernels.
            warm = {k: v[: args.batch] for k, v in states.items()}
            bare_pass(clf, warm)
            clf.predict_all_actions(warm)
            bare, projection = [], []
            for _ in range(args.repeats):
                bare.append(timed(lambda: bare_pass(clf, states)))
                projection.append(timed(lambda: clf.predict_all_actions(states)))
            bare_rate = count / float(np.median(bare))
            projection_rate = count / float(np.median(projection))
            ratio = projection_rate / bare_rate
            ok &= ratio >= 0.8
            print(
                f"{size:>5} {filters:>7} {count:>6} {bare_rate:>14.1f} {projection_rate:>20.1f} {ratio:>6.2f}"
                f"{'' if ratio >= 0.8 else '  < 0.8'}",
                flush=True,
            )
    print("projection >= 0.8x bare pass:", "yes" if ok else "NO")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
