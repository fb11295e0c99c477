"""How the options of each Table 1 source behave in the target task, and when each trial first succeeded.

For every FINISHED options run of an MLflow experiment (e.g. ``table1-small``): load its source
partition from the stage cache (the run's ``opi.cache.partition`` tag under its ``cache_dir``),
build the options exactly as the transfer stage does (:meth:`OptionSet.from_quotient` with the
run's T_c), start each option from ``--episodes`` fresh start states of the target task and
record how many steps it runs before it terminates (an option that runs into the 20-step cap
eats the whole episode, leaving the DQN nothing to act on). Next to that, from the run's
``transfer/success`` history: the step of the first successful episode and how many episodes
succeeded. One markdown row per trial.

Usage::

    .venv/bin/python scripts/options_diagnostics.py --experiment table1-small --tracking-uri sqlite:///mlflow.db
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
from mlflow.tracking import MlflowClient
from omegaconf import OmegaConf

import opi_runner  # noqa: F401  (registers the opi/ envs)
from opi_runner.pipeline.stages import StageResult, load_partition
from opi_runner.quotient import QuotientMDP
from opi_runner.transfer.options import Option, OptionSet


def option_lengths(option: Option, env: gym.Env, episodes: int, seed: int) -> np.ndarray:
    """Steps ``option`` runs from each of ``episodes`` fresh start states of ``env``."""
    lengths = np.zeros(episodes, dtype=np.int64)
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        option.reset()
        while (action := option.step(obs)) is not None:
            obs, _, terminated, truncated, _ = env.step(action)
            lengths[episode] += 1
            if terminated or truncated:
                break
    return lengths


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--experiment", default="table1-small")
    parser.add_argument("--tracking-uri", default="sqlite:///mlflow.db")
    parser.add_argument("--episodes", type=int, default=20, help="start states per option")
    parser.add_argument("--seed", type=int, default=1000, help="seed of the first start state")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")

    client = MlflowClient(args.tracking_uri)
    experiment = client.get_experiment_by_name(args.experiment)
    if experiment is None:
        parser.error(f"no MLflow experiment {args.experiment!r} in {args.tracking_uri}")
    runs = [
        run
        for run in client.search_runs([experiment.experiment_id], "attributes.status = 'FINISHED'", max_results=10_000)
        if run.data.params.get("transfer.method") == "options" and "opi.cache.partition" in run.data.tags
    ]
    if not runs:
        parser.error(f"experiment {args.experiment!r} has no finished options run")

    print(
        "| pair | seed | option (target state) | mean length | max | runs into the cap | first success at step | successful episodes |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for run in sorted(runs, key=lambda r: (r.data.params.get("transfer.name", ""), int(r.data.params.get("seed", 0)))):
        params = run.data.params
        config = OmegaConf.load(client.download_artifacts(run.info.run_id, "config/config.yaml"))
        target = OmegaConf.to_container(config.transfer.target_env, resolve=True)
        key = run.data.tags["opi.cache.partition"]
        partition_dir = Path(params["cache_dir"]) / key
        if not (partition_dir / "partition.pkl").exists():
            print(
                f"| {params.get('transfer.name', '?')} | {params.get('seed')} | source not in the stage cache ({partition_dir}) |"
            )
            continue
        result = load_partition(StageResult(key, partition_dir, cached=True))
        options = OptionSet.from_quotient(
            QuotientMDP.from_partition(result), result.classifier, tc=float(params["thresholds.tc"]), rng=args.seed
        )
        env = gym.make(target["id"], **target["kwargs"])
        successes = client.get_metric_history(run.info.run_id, "transfer/success")
        won = sorted(m.step for m in successes if m.value > 0)
        first = str(won[0]) if won else "never"
        for option in options:
            lengths = option_lengths(option, env, args.episodes, args.seed)
            capped = int((lengths >= option.max_length).sum())
            name = f"{option.target}{' (source goal)' if option.targets_goal else ''}"
            print(
                f"| {params.get('transfer.name', '?')} | {params.get('seed')} | {name} | {lengths.mean():.1f} "
                f"| {lengths.max()} | {capped}/{args.episodes} | {first} | {len(won)} |",
                flush=True,
            )
        env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
