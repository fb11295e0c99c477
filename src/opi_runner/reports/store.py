"""The reports' one door to MLflow: finished runs of an experiment, as plain records; the
committed archive of those records that lets a report outlive its store (:func:`report_runs`);
and the first contact with a sqlite store that jobs and reports share (:func:`open_client`)."""

from __future__ import annotations

import argparse
import ast
import json
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from opi_runner.project import project_root

_READY: set[str] = set()
#: The prefixes of the tags a job sets itself (pipeline.job), which the records keep.
PROJECT_TAGS = ("git.", "opi.")


def open_client(uri: str):
    """An ``MlflowClient`` for ``uri`` whose store is fully created.

    MLflow builds a sqlite store's tables on first contact from any process; two processes
    doing so at once (a job and a reader polling for its run, two jobs on a fresh store) race
    on the schema migration and one of them is left with a broken store. A lock file beside
    the database serialises that first contact; later calls in the process skip it.
    """
    import fcntl

    import mlflow

    if uri in _READY or not uri.startswith("sqlite:///"):
        return mlflow.MlflowClient(uri)
    database = Path(uri.removeprefix("sqlite:///"))
    database.parent.mkdir(parents=True, exist_ok=True)
    with open(f"{database}.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        made = mlflow.MlflowClient(uri)  # creates or migrates the tables
    _READY.add(uri)
    return made


@dataclass(frozen=True)
class Run:
    """One finished job: its flattened config (``params``), last metric values, the per-step
    history of the metrics asked for, its MLflow run id, start and end (ms since the epoch), and
    the project's own tags (``git.*``: the commit it ran; ``opi.*``: its config hash, seed,
    overrides)."""

    params: dict[str, str]
    metrics: dict[str, float]
    history: dict[str, list[tuple[int, float]]] = field(default_factory=dict)
    start_time: int = 0
    run_id: str = ""
    tags: dict[str, str] = field(default_factory=dict)
    end_time: int = 0


def env_kwargs(run: Run) -> dict[str, Any]:
    """The env's keyword arguments as the run logged them (``env.kwargs.*``), back as the Python
    values they were (``'28'`` -> 28, ``'None'`` -> None)."""
    prefix = "env.kwargs."
    return {k[len(prefix) :]: _param_value(v) for k, v in run.params.items() if k.startswith(prefix)}


def _param_value(text: str) -> Any:
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def finished_runs(uri: str, experiment: str, history: Sequence[str] = (), missing_ok: bool = False) -> list[Run]:
    """Every FINISHED run of ``experiment`` (oldest first), with the histories of ``history``.

    :raises SystemExit: the store or the experiment does not exist (nothing was run into it),
        unless ``missing_ok``: then there are no runs.
    """
    if uri.startswith("sqlite:///") and not Path(uri.removeprefix("sqlite:///")).is_file():
        if missing_ok:
            return []
        raise SystemExit(f"error: no MLflow store at {uri}; run its `make reproduce-*` first")
    client = open_client(uri)
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        if missing_ok:
            return []
        raise SystemExit(f"error: no MLflow experiment {experiment!r} in {uri}; run its `make reproduce-*` first")
    found = client.search_runs([exp.experiment_id], filter_string="attributes.status = 'FINISHED'", max_results=50_000)
    runs = []
    for r in sorted(found, key=lambda r: r.info.start_time):
        series = {}
        for name in history:
            if name in r.data.metrics:
                points = client.get_metric_history(r.info.run_id, name)
                series[name] = sorted((int(m.step), float(m.value)) for m in points)
        tags = {k: v for k, v in r.data.tags.items() if k.startswith(PROJECT_TAGS)}
        runs.append(
            Run(
                dict(r.data.params),
                dict(r.data.metrics),
                series,
                int(r.info.start_time),
                r.info.run_id,
                tags,
                int(r.info.end_time or 0),
            )
        )
    return runs


def results_dir(experiment: str, root: Path | None = None) -> Path:
    """Where the report of ``experiment`` writes: ``results/<experiment>/`` (``table1-small``,
    ``fig5-smoke``, ...), so that the results of one scale never replace another's."""
    return (project_root() if root is None else root) / "results" / experiment


def archive_path(out: Path, experiment: str) -> Path:
    """Where a report keeps the runs behind it: ``<out>/runs/<experiment>.jsonl``, beside what it
    wrote (named by its experiment, so that a folder given to two experiments never mixes their runs)."""
    return out / "runs" / f"{experiment}.jsonl"


def read_archive(path: Path) -> list[Run]:
    """The runs of an archive (:func:`write_archive`), oldest first; none if it does not exist.

    :raises SystemExit: a line is not a run record (names the file, the line and what is wrong).
    """
    if not path.is_file():
        return []
    runs = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        try:
            record = json.loads(line)
            runs.append(
                Run(
                    params={str(k): str(v) for k, v in record["params"].items()},
                    metrics={str(k): float(v) for k, v in record["metrics"].items()},
                    history={k: [(int(s), float(v)) for s, v in points] for k, points in record["history"].items()},
                    start_time=int(record["start_time"]),
                    run_id=str(record["run_id"]),
                    tags={str(k): str(v) for k, v in record["tags"].items()},
                    end_time=int(record["end_time"]),
                )
            )
        except (ValueError, TypeError, KeyError, AttributeError) as error:
            raise SystemExit(
                f"error: {path}:{number} is not a run record ({type(error).__name__}: {error}); "
                "each line is one JSON object with run_id, start_time, end_time, params, metrics, history and tags"
            ) from None
    return sorted(runs, key=lambda r: r.start_time)


def write_archive(path: Path, runs: Sequence[Run]) -> None:
    """Write ``runs`` to ``path``, one JSON object per line, oldest first (keys sorted, so that
    a commit's diff shows the runs that changed). NaN metrics (a target never reached) are
    written as Python's json writes them. The file is replaced at once: a report stopped
    midway leaves the old archive."""
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [
        json.dumps(
            {
                "run_id": r.run_id,
                "start_time": r.start_time,
                "end_time": r.end_time,
                "params": r.params,
                "metrics": r.metrics,
                "history": {k: [list(p) for p in v] for k, v in r.history.items()},
                "tags": r.tags,
            },
            sort_keys=True,
        )
        for r in sorted(runs, key=lambda r: r.start_time)
    ]
    partial = path.with_name(f".{path.name}.tmp")
    partial.write_text("".join(f"{line}\n" for line in lines))
    partial.replace(path)


def report_runs(
    uri: str, experiment: str, history: Sequence[str], archive: Path | None, *, update: bool = True
) -> list[Run]:
    """A report's runs: the store's finished runs of ``experiment`` and those kept in
    ``archive`` (a run in both counts once, as the store has it), oldest first; the union is
    written back to ``archive`` (unless ``update`` is False: a query that writes nothing;
    a report writes it with its results instead, :func:`write_results`).

    The archive is committed with the report's results: a store lives in one checkout, and a
    table that takes several sessions' runs (Table 1, Figure 5) would otherwise lose the runs of
    every checkout but the last. With ``archive`` None only the store counts.

    :raises SystemExit: neither the store nor the archive holds a run of ``experiment``.
    """
    kept = read_archive(archive) if archive is not None else []
    stored = finished_runs(uri, experiment, history, missing_ok=bool(kept))
    merged = {r.run_id: r for r in kept}
    merged.update({r.run_id: r for r in stored})
    runs = sorted(merged.values(), key=lambda r: r.start_time)
    if archive is not None and update:
        write_archive(archive, runs)
    return runs


def latest_per(runs: Sequence[Run], keys: Sequence[str] | Callable[[Run], Hashable]) -> list[Run]:
    """The latest run of each grid point, a point being the runs' values of the params ``keys``
    or, for a callable, its value for the run (in any order; the result is oldest first, as
    :func:`finished_runs` gives runs).

    A rerun of an unchanged config is skipped by the sweep, but one from a commit whose config
    differs is a new run of the same point (its stages often come from the stage cache): the
    report counts each point once, as its latest run."""
    point = keys if callable(keys) else lambda r: tuple(r.params.get(k) for k in keys)
    latest = {point(r): r for r in sorted(runs, key=lambda r: r.start_time)}
    return sorted(latest.values(), key=lambda r: r.start_time)


def report_parser(doc: str | None, scales: Sequence[str] = ("smoke", "small", "paper")) -> argparse.ArgumentParser:
    """``--scale`` (the experiment is ``<report>-<scale>``), ``--out``, ``--tracking-uri``,
    ``--archive``, ``--force``."""
    root = project_root()
    parser = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scale", choices=list(scales), default="small")
    parser.add_argument(
        "--out", type=Path, default=None, help="where to write (default: results/<experiment>/, one folder per scale)"
    )
    parser.add_argument("--tracking-uri", default=f"sqlite:///{root / 'mlflow.db'}")
    parser.add_argument("--experiment", default=None, help="MLflow experiment (default: <report>-<scale>)")
    parser.add_argument(
        "--archive",
        type=Path,
        default=None,
        help="the committed runs the report adds to the store's and keeps up to date "
        "(default: <out>/runs/<experiment>.jsonl; --no-archive: the store's runs only)",
    )
    parser.add_argument("--no-archive", action="store_true", help="read and write no archive")
    parser.add_argument(
        "--force",
        action="store_true",
        help="replace committed results in <out> even when this report's runs are not those of its committed archive",
    )
    return parser


def parsed_out(args: argparse.Namespace, experiment: str) -> Path:
    """The folder ``args`` name for ``experiment``'s results (:func:`report_parser`): ``--out``,
    or ``results/<experiment>/``; it is set on ``args.out`` too."""
    if args.out is None:
        args.out = results_dir(experiment)
    return args.out


def parsed_archive(args: argparse.Namespace, experiment: str) -> Path | None:
    """The archive ``args`` name for ``experiment`` (:func:`report_parser`), None for none."""
    if args.no_archive:
        return None
    return args.archive or archive_path(parsed_out(args, experiment), experiment)


def parsed_runs(args: argparse.Namespace, experiment: str, history: Sequence[str] = ()) -> list[Run]:
    """:func:`report_runs` of the store and archive ``args`` name (:func:`report_parser`),
    writing nothing: the report writes the archive with its results (:func:`write_report`)."""
    parsed_out(args, experiment)
    return report_runs(args.tracking_uri, experiment, history, parsed_archive(args, experiment), update=False)


def write_report(
    args: argparse.Namespace, experiment: str, runs: Sequence[Run], write: Callable[[Path], object]
) -> None:
    """Write a report's results into ``args.out`` and its runs into its archive, as
    :func:`write_results` allows (``--force``)."""
    archive = parsed_archive(args, experiment)
    kept = None if archive is None else (archive, runs)
    write_results(parsed_out(args, experiment), write, force=args.force, archive=kept)


def _tracked(path: Path) -> bool:
    """Whether git tracks ``path`` (a committed result); False outside a repository or without git."""
    import subprocess

    try:
        found = subprocess.run(
            ["git", "ls-files", "--error-unmatch", "--", path.name], cwd=path.parent, capture_output=True, check=False
        )
    except OSError:
        return False
    return found.returncode == 0


def write_results(
    out: Path,
    write: Callable[[Path], object],
    *,
    force: bool = False,
    archive: tuple[Path, Sequence[Run]] | None = None,
) -> None:
    """``write(folder)`` into a staging folder beside ``out``, then what it wrote into ``out``
    (and the runs into ``archive``), so that committed results are never replaced by others.

    A file git tracks is replaced only where its content stays the same, or with ``force``: if
    a table (any file but a picture or the archive) would change, nothing is written and the
    report stops, naming them. Tables that come out as committed (a faithful rerun) leave the
    committed pictures and archive as they are too, so that ``git status`` stays clean (a
    picture's bytes also depend on what its caption says, e.g. a run's time; the new runs stay in
    the store). Untracked files (another scale's folder, a scratch ``--out``) are written freely.

    :raises SystemExit: a tracked file would change and ``force`` is False.
    """
    import os
    import shutil
    import tempfile

    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.staging-", dir=out.parent))
    try:
        write(staging)
        moves = {out / p.relative_to(staging): p for p in sorted(staging.rglob("*")) if p.is_file()}
        if archive is not None:
            write_archive(staging / ".runs.jsonl", archive[1])
            moves[archive[0]] = staging / ".runs.jsonl"
        changed = [t for t, p in moves.items() if t.is_file() and t.read_bytes() != p.read_bytes() and _tracked(t)]
        kept = [t for t in changed if t.suffix == ".png" or (archive is not None and t == archive[0])]
        tables = [t for t in changed if t not in kept]
        if tables and not force:
            names = ", ".join(str(t.relative_to(out)) for t in tables)
            raise SystemExit(
                f"error: this report would replace committed results in {out} with other ones ({names}). "
                "Nothing written. Give it its own place (--out DIR, or OUT=DIR for make), or replace them on "
                "purpose: --force (FORCE=1 for make)."
            )
        if kept and not force:
            names = ", ".join(str(t.relative_to(out) if t.is_relative_to(out) else t) for t in kept)
            print(f"the tables are the committed ones; left as committed: {names} (--force replaces them)")
            for target in kept:
                del moves[target]
        for target, staged in moves.items():
            target.parent.mkdir(parents=True, exist_ok=True)
            try:
                os.replace(staged, target)
            except OSError:  # another filesystem (an --archive elsewhere)
                shutil.copyfile(staged, target)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
