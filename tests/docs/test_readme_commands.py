"""Every ``run.py`` command the documentation shows composes and validates as written.

The pages are the README, ``docs/*.md`` and each study's ``results/*/README.md``. Their commands
are what a researcher copies; a renamed group, template or setting must fail here, not in their
shell. Each command (``.venv/bin/python run.py ...``, or ``python run.py ...`` in an activated
venv) is composed in-process (``cli.compose_checked``, what ``run.py`` itself runs first), a
sweep with the first value of each swept key and of each template's grid; examples that show an
``error:`` answer are checked to give one. The ``make`` targets the pages name exist, and no page
tells who ran what when (that is the run archive's and git's).
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

import opi_runner.pipeline  # noqa: F401  (schema and resolvers)
from opi_runner.pipeline import checks, cli
from opi_runner.pipeline.schema import ConfigError

ROOT = Path(__file__).resolve().parents[2]
TEMPLATES = ROOT / "multirun_templates" / "sweep"
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "results").glob("*/README.md"))]
# Commands for `.venv-ray` (the ray extra, a venv of its own) need that venv's launcher plugin.
COMMAND = re.compile(r"(?:^|`|\$ )(?:\.venv/bin/)?python run\.py([^`\n]*)")


def page_name(page: Path) -> str:
    return str(page.relative_to(ROOT))


def readme_commands(page: Path) -> list[tuple[int, str, str | None]]:
    """``(line, arguments, the error shown for it or None)`` of each run.py command of ``page``,
    continuation lines joined."""
    lines = page.read_text().splitlines()
    found = []
    for number, line in enumerate(lines, 1):
        match = COMMAND.search(line)
        if not match:
            continue
        args = match[1]
        follow = number
        while args.rstrip().endswith("\\") and follow < len(lines):
            args = args.rstrip()[:-1] + " " + lines[follow].strip()
            follow += 1
        args = args.split("  #")[0].strip()
        answer = lines[follow].strip() if follow < len(lines) else ""
        found.append((number, args, answer.removeprefix("error: ") if answer.startswith("error: ") else None))
    return found


def first_of_each_sweep(args: list[str]) -> list[str]:
    """A sweep's first job: ``key=a,b`` -> ``key=a`` (Hydra's parser decides what sweeps)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parser = OverridesParser.create()
    single = []
    for arg in args:
        override = parser.parse_override(arg)
        if override.is_sweep_override():
            value = next(iter(override.sweep_string_iterator()))
            arg = f"{override.get_key_element()}={value}"
        single.append(arg)
    return single


# Hydra's own flags (``--help``, ``--cfg``) are Hydra's to answer.
COMMANDS = [
    (page_name(page), *c)
    for page in PAGES
    for c in readme_commands(page)
    if not any(a.startswith("--") and a != "--multirun" for a in shlex.split(c[1]))
]


def test_the_pages_have_commands() -> None:
    assert len(COMMANDS) >= 30
    by_page = {name for name, *_ in COMMANDS}
    assert {"README.md", "docs/configuration.md", "docs/sweeps.md"} <= by_page


def with_template_grid(argv: list[str]) -> list[str]:
    """``+sweep=NAME`` also sweeps the template's ``hydra.sweeper.params``: add their first job
    (a value given on the command line replaces the template's)."""
    from omegaconf import OmegaConf

    given = {a.split("=", 1)[0].lstrip("+~") for a in argv}
    extra = []
    for arg in argv:
        if arg.startswith("+sweep="):
            template = OmegaConf.load(TEMPLATES / f"{arg.split('=', 1)[1]}.yaml")
            params = OmegaConf.select(template, "hydra.sweeper.params") or {}
            extra += [f"{key}={value}" for key, value in params.items() if key.lstrip("+") not in given]
    return [*argv, *extra]


def check(argv: list[str], tmp_path: Path) -> None:
    """What run.py checks before any compute: compose, load and (but for a GPU command on
    this GPU-less machine) preflight."""
    # Where to log is the reader's choice; the README's overrides may not depend on it.
    where = [f"tracking.uri=sqlite:///{tmp_path}/mlflow.db", f"cache_dir={tmp_path}/cache"]
    cfg = cli.compose_checked([*first_of_each_sweep(with_template_grid(argv)), *where])
    if cfg.device != "cuda":
        checks.preflight(cfg)


@pytest.mark.parametrize("page, line, args, shown_error", COMMANDS, ids=[f"{c[0]}:{c[1]}" for c in COMMANDS])
def test_readme_command_runs_as_shown(page: str, line: int, args: str, shown_error: str | None, tmp_path: Path) -> None:
    argv = [a for a in shlex.split(args) if a not in ("-m", "--multirun")]
    where = f"{page} line {line}"
    if shown_error is not None:
        hint = cli.joined_sweep_hint(argv)
        if hint is not None:
            assert hint.splitlines()[0] == f"error: {shown_error}", where
            return
        with pytest.raises(ConfigError) as raised:
            check(argv, tmp_path)
        # A sweep names the grid point first (pipeline.sweep.compose_error); the reason is the same.
        assert shown_error.split(" does not compose: ")[-1] == str(raised.value), where
        return
    try:
        check(argv, tmp_path)
    except ConfigError as error:
        pytest.fail(f"{where}: run.py {args}\n  -> error: {error}")


MAKE = re.compile(r"(?:^|`|\$ |; )make ([a-z.][\w./*-]*)")  # `make reproduce-*`: every reproduce- target


def make_targets() -> set[str]:
    """The Makefile's targets as make reads them (variables expanded), from its database."""
    import subprocess

    database = subprocess.run(["make", "-pRrq", ":"], cwd=ROOT, capture_output=True, text=True).stdout
    return set(re.findall(r"^([\w./-]+):(?!=)", database, re.MULTILINE))


TARGETS = make_targets()


@pytest.mark.parametrize("page", PAGES, ids=page_name)
def test_the_make_targets_a_page_names_exist(page: Path) -> None:
    from fnmatch import fnmatch

    named = {m[1] for line in page.read_text().splitlines() for m in MAKE.finditer(line)}
    assert {name for name in named if not any(fnmatch(t, name) for t in TARGETS)} == set(), page_name(page)


# Who ran what when is provenance (results/*/runs/*.jsonl, git), not documentation.
RUN_LOG = re.compile(
    r"\bsessions? \d|\blanes? [A-Z]\b|\bstints?\b|\b(?:[01]\d|2[0-3]):[0-5]\d\b|\bload (?:average )?\d",
    re.IGNORECASE,
)


@pytest.mark.parametrize("page", PAGES, ids=page_name)
def test_no_page_tells_who_ran_what_when(page: Path) -> None:
    lines = [f"{n}: {line}" for n, line in enumerate(page.read_text().splitlines(), 1) if RUN_LOG.search(line)]
    assert lines == [], page_name(page)
