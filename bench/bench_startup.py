"""Whole-process time of a blocks-world job, ``python run.py``, and what its imports cost.

Usage: ``python bench/bench_startup.py [--runs N] [--baseline REV] [--top N] [run.py overrides ...]``

Each run is a fresh ``python run.py`` subprocess (the default job: blocks world, decision tree)
into a temporary MLflow store, stage cache and Hydra output folder. One untimed run first
creates the store (an existing store is the usual case), then ``--runs`` timed runs with seeds
1, 2, ... (so no stage comes from the cache), alternating with the same runs of the baseline
commit's ``run.py``, ``conf/`` and ``src/`` (``git archive``) when ``--baseline`` is given. It
reports the median wall time and the median CPU time (user + system) of the process: on a
busy machine the CPU figure is the one to compare. Last, one ``python -X importtime`` run of
this tree lists the top-level imports that cost the most (cumulative, as Python measures them),
and the floor: the same number of bare interpreters that import only the job's third-party
modules (those that run imported at the top level: hydra, mlflow's store, scikit-learn, ...),
which no change to this project's code can go below, and each package's share of it alone.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from io import BytesIO
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def extract(rev: str, into: Path) -> Path:
    """``run.py``, ``conf/`` and ``src/`` of commit ``rev`` under ``into``."""
    archive = subprocess.run(
        ["git", "archive", rev, "run.py", "conf", "src"], cwd=ROOT, capture_output=True, check=True
    ).stdout
    with tarfile.open(fileobj=BytesIO(archive)) as tar:
        tar.extractall(into, filter="data")
    return into


def timed_process(command: list[str], **kwargs) -> tuple[float, float, subprocess.CompletedProcess[str]]:
    """(wall s, CPU s of the child: user + system, the process) of one subprocess."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    proc = subprocess.run(command, capture_output=True, text=True, **kwargs)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime), proc


def run_job(tree: Path, store: Path, seed: int, overrides: list[str], python_flags: tuple[str, ...] = ()):
    """One ``run.py`` process; returns (wall s, CPU s, stderr)."""
    command = [
        sys.executable,
        *python_flags,
        str(tree / "run.py"),
        f"tracking.uri=sqlite:///{store / 'mlflow.db'}",
        f"tracking.artifact_root={store / 'mlruns'}",
        f"cache_dir={store / 'cache'}",
        f"hydra.run.dir={store / 'outputs' / str(seed)}",
        f"seed={seed}",
        *overrides,
    ]
    env = dict(os.environ, PYTHONPATH=str(tree / "src"), OPI_PROJECT_ROOT=str(tree), OMP_NUM_THREADS="1")
    wall, cpu, proc = timed_process(command, cwd=store, env=env)
    if proc.returncode != 0:
        raise SystemExit(f"run.py failed ({proc.returncode}):\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}")
    return wall, cpu, proc.stderr


def import_offenders(stderr: str, top: int) -> list[tuple[float, str]]:
    """(cumulative seconds, module) of the costliest imports at the top two nesting levels."""
    rows = []
    for line in stderr.splitlines():
        if not line.startswith("import time:") or "cumulative" in line:
            continue
        _, cumulative, name = line.split(":", 1)[1].split("|")
        depth = (len(name) - len(name.lstrip())) // 2
        if depth <= 1:
            rows.append((int(cumulative) / 1e6, name.rstrip()))
    return sorted(rows, reverse=True)[:top]


def third_party_imports(stderr: str) -> list[str]:
    """The modules a run imported at the top level of ``-X importtime``'s tree that are neither
    the standard library nor this project, in import order."""
    names: list[str] = []
    for line in stderr.splitlines():
        if not line.startswith("import time:") or "cumulative" in line:
            continue
        name = line.split("|")[2].rstrip()
        root = name.strip().split(".")[0]
        top_level = len(name) - len(name.lstrip()) <= 1
        if top_level and root not in sys.stdlib_module_names and root not in ("opi_runner", "_distutils_hack"):
            names.append(name.strip())
    return list(dict.fromkeys(names))


def import_floor(modules: list[str], runs: int) -> tuple[float, float]:
    """Median (wall, CPU) seconds of a bare interpreter importing ``modules``; as in the job, an
    optional module that is not installed (mlflow probes for pyspark) is skipped."""
    code = (
        "import importlib\nfor m in %r:\n    try:\n        importlib.import_module(m)\n    except ImportError:\n        pass"
        % (modules,)
    )
    env = dict(os.environ, OMP_NUM_THREADS="1")
    rows = []
    for _ in range(runs):
        wall, cpu, proc = timed_process([sys.executable, "-c", code], env=env)
        proc.check_returncode()
        rows.append((wall, cpu))
    return statistics.median(w for w, _ in rows), statistics.median(c for _, c in rows)


#: Modules that come with another package's import, timed with it (top-level name -> package).
COMES_WITH = {
    "hydra_plugins": "hydra",
    "antlr4": "hydra",
    "omegaconf": "hydra",
    "sqlalchemy": "mlflow",
    "alembic": "mlflow",
    "pyspark": "mlflow",
    "PIL": "matplotlib",
}


def by_package(modules: list[str]) -> dict[str, list[str]]:
    """``modules`` grouped by the package that brings them (:data:`COMES_WITH`), in import order."""
    groups: dict[str, list[str]] = {}
    for module in modules:
        root = module.split(".")[0]
        groups.setdefault(COMES_WITH.get(root, root), []).append(module)
    return groups


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5, help="timed runs per tree")
    parser.add_argument("--baseline", default="", help="git revision to time alongside, e.g. 3f828ea")
    parser.add_argument("--top", type=int, default=15, help="import offenders to list")
    parser.add_argument("overrides", nargs="*", help="run.py overrides (default: the default job)")
    args = parser.parse_args()

    load = os.getloadavg()
    print(f"{os.cpu_count()} CPUs, load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; {args.runs} runs per tree")
    with tempfile.TemporaryDirectory() as tmp:
        trees = {"current": ROOT}
        if args.baseline:
            trees = {"baseline": extract(args.baseline, Path(tmp) / "baseline"), **trees}
        stores = {name: Path(tmp) / f"store-{name}" for name in trees}
        for name, tree in trees.items():
            stores[name].mkdir()
            run_job(tree, stores[name], 0, args.overrides)  # creates the store
        times: dict[str, list[tuple[float, float]]] = {name: [] for name in trees}
        for seed in range(1, args.runs + 1):
            for name, tree in trees.items():
                times[name].append(run_job(tree, stores[name], seed, args.overrides)[:2])
        for name, rows in times.items():
            wall = statistics.median(w for w, _ in rows)
            cpu = statistics.median(c for _, c in rows)
            print(
                f"{name:<9} median wall {wall:6.2f} s   CPU {cpu:6.2f} s   (walls: {', '.join(f'{w:.2f}' for w, _ in rows)})"
            )
        _, _, stderr = run_job(ROOT, stores["current"], args.runs + 1, args.overrides, ("-X", "importtime"))
    print(f"costliest imports of the current tree (cumulative s, -X importtime, one run; top {args.top}):")
    for seconds, module in import_offenders(stderr, args.top):
        print(f"  {seconds:6.2f}  {module}")
    modules = third_party_imports(stderr)
    wall, cpu = import_floor(modules, args.runs)
    print(
        f"floor: a bare interpreter importing the job's {len(modules)} third-party modules, median wall {wall:6.2f} s   CPU {cpu:6.2f} s"
    )
    print(f"  ({', '.join(modules)})")
    # Each package alone (shared dependencies such as numpy count in each, so these add up to more).
    alone = {package: import_floor(group, args.runs)[0] for package, group in by_package(modules).items()}
    bare = import_floor([], args.runs)[0]
    print(
        "  each package alone, median wall: "
        + ", ".join(f"{package} {seconds:.2f} s" for package, seconds in alone.items())
        + f"; the interpreter itself {bare:.2f} s"
    )
    load = os.getloadavg()
    print(f"load average at the end {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")


if __name__ == "__main__":
    main()
