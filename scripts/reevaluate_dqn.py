"""The greedy success of the DQNs a collection experiment saved, evaluated again in each precision.

Usage: ``python scripts/reevaluate_dqn.py [--experiment precision-small] [--env pucks_stack3]
[--episodes 100] [--tracking-uri URI] [--caches DIR ...] [--out FILE]``

Every finished DQN collection run names its stage-cache entry (tag ``opi.cache.collect``) and its
commit (``git.commit``); its ``dqn.zip`` is looked up in the cache folders given by ``--caches``,
then in the frozen snapshot of that commit (``scripts/frozen.sh``), then in this checkout's.
Each model is evaluated greedily as the collection stage does it (:func:`~opi_runner.dqn.collect.greedy_success_rate`, the same
evaluation seed), once with its hidden layers in float32 and once in bfloat16
(:class:`~opi_runner.dqn.policy.FCNQNetwork`'s ``precision``). So a difference between the
precisions of ``make reproduce-precision`` is told apart: in the trained weights (it stays when
both act in float32) or in the arithmetic of acting (it goes).

Prints, and writes to ``--out`` as markdown, one row per task and training precision (runs, the
logged greedy success, the two re-evaluations) and Welch's test between the training precisions
when both act in float32.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path
from typing import NamedTuple

from opi_runner.dqn.config import PRECISIONS, check_precision
from opi_runner.project import project_root, snapshot_dir, stage_cache
from opi_runner.reports.markdown import md_table
from opi_runner.reports.stats import difference_text, welch_p
from opi_runner.reports.store import Run, env_kwargs, finished_runs, latest_per

GREEDY = "collect/greedy_success_rate"
PRECISION = "collect.dqn.precision"


class Trial(NamedTuple):
    """One saved DQN: its task, training precision and seed, the greedy success its job logged,
    and the success evaluated again acting in each precision."""

    env: str
    trained: str
    seed: int
    logged: float
    acting: dict[str, float]


def find_model(run: Run, root: Path, caches: list[Path]) -> Path | None:
    """The ``dqn.zip`` of ``run``'s collection: in ``caches``, the snapshot of its commit, or ``root``'s cache."""
    key = run.tags.get("opi.cache.collect")
    if not key:
        return None
    commit = run.tags.get("git.commit", "")
    places = [*caches, *([stage_cache(snapshot_dir(root, commit))] if commit else []), stage_cache(root)]
    return next((cache / key / "dqn.zip" for cache in places if (cache / key / "dqn.zip").is_file()), None)


def reevaluate(model_path: Path, env_id: str, env_kwargs: dict, episodes: int, seed: int) -> dict[str, float]:
    """Greedy success of a saved DQN with its hidden layers in each precision."""
    import torch as th
    from stable_baselines3 import DQN

    from opi_runner.dqn.collect import EVAL_SEED_OFFSET, greedy_success_rate

    model = DQN.load(model_path, device="cpu")
    found = {}
    for precision in PRECISIONS:
        for network in (model.q_net, model.q_net_target):
            network.fcn.precision = check_precision(precision)
        th.manual_seed(seed)  # the random tie breaks among equal Q-values
        found[precision] = greedy_success_rate(model, env_id, env_kwargs, episodes, seed=seed + EVAL_SEED_OFFSET)
    return found


def _mean(values: list[float]) -> str:
    return f"{statistics.fmean(values):.3f}" if values else "-"


def main(argv: list[str] | None = None) -> int:
    root = project_root()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--experiment", default="precision-small")
    parser.add_argument("--env", default="", help="only this env.name (default: every task)")
    parser.add_argument("--episodes", type=int, default=100, help="greedy episodes per model and precision")
    parser.add_argument("--tracking-uri", default=f"sqlite:///{root / 'mlflow.db'}")
    parser.add_argument("--caches", type=Path, nargs="*", default=[], help="stage-cache folders to look in first")
    parser.add_argument("--out", type=Path, default=None, help="also write the table here (markdown)")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")

    runs = [r for r in finished_runs(args.tracking_uri, args.experiment) if GREEDY in r.metrics]
    runs = [r for r in runs if not args.env or r.params["env.name"] == args.env]
    trials: list[Trial] = []
    missing: list[str] = []
    for run in latest_per(runs, ("env.name", PRECISION, "seed")):
        model = find_model(run, root, args.caches)
        if model is None:
            missing.append(f"{run.params['env.name']} seed {run.params['seed']} ({run.tags.get('opi.cache.collect')})")
            continue
        seed = int(run.params["seed"])
        trial = Trial(
            env=run.params["env.name"],
            trained=run.params.get(PRECISION, "float32"),
            seed=seed,
            logged=run.metrics[GREEDY],
            acting=reevaluate(model, run.params["env.id"], env_kwargs(run), args.episodes, seed),
        )
        trials.append(trial)
        print(
            f"{trial.env} {trial.trained} seed {seed}: logged {trial.logged:.2f}, "
            + ", ".join(f"{p} {v:.2f}" for p, v in trial.acting.items()),
            flush=True,
        )
    if missing:
        print(f"no saved model for {len(missing)} runs: {', '.join(missing)}", file=sys.stderr)
    if not trials:
        raise SystemExit(
            f"error: no DQN collection run of {args.experiment!r} with a saved model (--caches, snapshots, {stage_cache(root)})"
        )

    lines = []
    for env in sorted({t.env for t in trials}):
        # Both acting in float32: what each training precision's weights do.
        in_float32 = {p: [t.acting["float32"] for t in trials if t.env == env and t.trained == p] for p in PRECISIONS}
        for trained in PRECISIONS:
            group = [t for t in trials if t.env == env and t.trained == trained]
            if not group:
                continue
            test = ""
            if trained != "float32" and (p := welch_p(in_float32["float32"], in_float32[trained])) is not None:
                test = f"{difference_text(in_float32['float32'], in_float32[trained])}, p {p:.2f}"
            lines.append(
                f"| {env} | {trained} | {len(group)} | {_mean([t.logged for t in group])} | "
                + " | ".join(_mean([t.acting[p] for t in group]) for p in PRECISIONS)
                + f" | {test} |"
            )
    header = ["task", "trained in", "runs", "greedy success logged", *(f"acting in {p}" for p in PRECISIONS)]
    table = md_table([*header, "vs float32, both acting in float32 [95% CI]"], lines)
    print(table, end="")
    if args.out:
        args.out.write_text(
            f"Greedy success of `{args.experiment}`'s DQNs, {args.episodes} episodes each "
            f"(`python scripts/reevaluate_dqn.py`).\n\n{table}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
