"""What a ``make reproduce-*`` will run, said before it runs: its jobs, the CPU hours they took
when the committed results were made, where its results go, and the quick form to try first.

    python -m opi_runner.reports.plan table1 --scale small
    python -m opi_runner.reports.plan table1 --scale small --ask   # then asks before the jobs start

The jobs are the grid points of the scale's sweep templates
(``multirun_templates/sweep/<name>_<scale>*.yaml``, as the make target runs them). The estimate
is the ``job/seconds`` of the committed runs of those points
(``results/<name>-<scale>/runs/<name>-<scale>.jsonl``,
the latest run of each), so it is what they cost on the machine that ran them. ``--ask`` (what
``make reproduce-*`` gives when no SCALE was named) asks on a terminal and stops without one:
nothing ever waits on a stdin that no one types into.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path

from opi_runner.project import project_root
from opi_runner.reports.store import Run, archive_path, read_archive, results_dir

Point = frozenset[tuple[str, str]]


def sweep_values(text: object) -> list[str]:
    """The values of one sweeper param as the templates write them: ``range(stop)``,
    ``range(start, stop[, step])`` or a comma list (a single value too)."""
    text = str(text).strip()
    if text.startswith("range(") and text.endswith(")"):
        return [str(v) for v in range(*(int(a) for a in text[len("range(") : -1].split(",")))]
    return [v.strip() for v in text.split(",")]


def _key(override: str) -> str:
    return override.lstrip("+~")


def template_params(template: Path) -> dict[str, list[str]]:
    """A sweep template's ``hydra.sweeper.params``, each expanded (:func:`sweep_values`)."""
    import yaml

    doc = yaml.safe_load(template.read_text())
    params = ((doc or {}).get("hydra") or {}).get("sweeper", {}).get("params") or {}
    return {_key(k): sweep_values(v) for k, v in params.items()}


def grid_points(templates: Sequence[Path]) -> list[Point]:
    """The distinct jobs of ``templates`` (two templates sharing a point count it once), in order."""
    import itertools

    points: dict[Point, None] = {}
    for template in templates:
        params = template_params(template)
        for values in itertools.product(*params.values()):
            points[frozenset(zip(params, values, strict=True))] = None
    return list(points)


def run_point(run: Run, constants: dict[str, dict[str, str]]) -> dict[str, str]:
    """The overrides a job ran with (its ``opi.overrides`` tag), filled in with the single-valued
    params of the template it names (a sweep leaves a constant out of a job's overrides)."""
    given = dict(w.split("=", 1) for w in shlex.split(run.tags.get("opi.overrides", "")) if "=" in w)
    given = {_key(k): v for k, v in given.items()}
    return {**constants.get(given.get("sweep", ""), {}), **given}


def job_seconds(points: Sequence[Point], runs: Iterable[Run], templates: Sequence[Path]) -> dict[Point, float]:
    """Each point's ``job/seconds`` in ``runs``, from its latest run (a point no run matches has none)."""
    constants = {t.stem: {k: v[0] for k, v in template_params(t).items() if len(v) == 1} for t in templates}
    seconds: dict[Point, float] = {}
    for run in sorted(runs, key=lambda r: r.start_time):
        if "job/seconds" not in run.metrics:
            continue  # a sweep's parent run
        ran = run_point(run, constants)
        for point in points:
            if all(ran.get(k) == v for k, v in point):
                seconds[point] = run.metrics["job/seconds"]
    return seconds


def plan_text(name: str, scale: str, make: str, root: Path) -> str:
    """What ``make <make>`` runs at ``scale``, what that cost, where it writes, the smoke form."""
    templates = sorted((root / "multirun_templates" / "sweep").glob(f"{name}_{scale}*.yaml"))
    if not templates:
        raise SystemExit(f"error: no sweep template multirun_templates/sweep/{name}_{scale}*.yaml")
    experiment = f"{name}-{scale}"
    out = results_dir(experiment, root)
    archive = archive_path(out, experiment)
    points = grid_points(templates)
    seconds = job_seconds(points, read_archive(archive), templates)
    names = ", ".join(f"multirun_templates/sweep/{t.name}" for t in templates)
    lines = [f"make {make} SCALE={scale}: {len(points)} jobs ({names}) into the MLflow experiment {experiment}"]
    if seconds:
        hours = sum(seconds.values()) / 3600
        left = len(points) - len(seconds)
        lines.append(
            f"  estimated {hours:.1f} CPU hours: the job/seconds of the committed runs of {len(seconds)} of these "
            f"jobs ({archive.relative_to(root)})"
            + (f"; {left} jobs have no committed run (cache hits of others, or never run)" if left else "")
        )
    else:
        lines.append(f"  no committed runs at this scale ({archive.relative_to(root)}): no estimate")
    lines += [
        "  a job already FINISHED in the store is skipped; finished stages come from the stage cache",
        f"  then its report writes {out.relative_to(root)}/ (another scale's results stay as they are)",
    ]
    if scale != "smoke":
        lines.append(f"  the quick check of the same pipeline: make {make} SCALE=smoke")
    return "\n".join(lines)


def confirmed(make: str, scale: str, stdin=None) -> bool:
    """Ask on a terminal whether to start; without one, say how to start it and do not."""
    stdin = sys.stdin if stdin is None else stdin
    if not stdin.isatty():
        print(
            f"not started: no SCALE was named and there is no terminal to ask. Start it with make {make} SCALE={scale}"
        )
        print(f"(or YES=1), or try make {make} SCALE=smoke first.")
        return False
    answer = input(f"start it (SCALE={scale})? [y/N] ").strip().lower()
    return answer in ("y", "yes")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("name", help="the sweep templates' name: table1, fig5, precision, fig3, fig3_wolfe")
    parser.add_argument("--scale", default="small")
    parser.add_argument("--make", default=None, help="the make target to name (default: reproduce-<name>)")
    parser.add_argument("--ask", action="store_true", help="ask before starting (stop without a terminal)")
    args = parser.parse_args(argv)
    make = args.make or f"reproduce-{args.name}"
    print(plan_text(args.name, args.scale, make, project_root()), flush=True)
    if args.ask and not confirmed(make, args.scale):
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
