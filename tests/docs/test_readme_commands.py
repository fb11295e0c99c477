"""Every ``run.py`` command the README shows composes and validates as written.

The README's commands are what a researcher copies; a renamed group, template or setting must
fail here, not in their shell. Each command is composed in-process (``cli.compose_checked``,
what ``run.py`` itself runs first), a sweep with the first value of each swept key and of each
template's grid; examples that show an ``error:`` answer are checked to give one.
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
README = ROOT / "README.md"
TEMPLATES = ROOT / "multirun_templates" / "sweep"
# Commands for `.venv-ray` (the ray extra, a venv of its own) need that venv's launcher plugin.
COMMAND = re.compile(r"(?:^|`|\$ )\.venv/bin/python run\.py([^`\n]*)")


def readme_commands() -> list[tuple[int, str, str | None]]:
    """``(line, arguments, the error shown for it or None)`` of each run.py command,
    continuation lines joined."""
    lines = README.read_text().splitlines()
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
    c for c in readme_commands() if not any(a.startswith("--") and a != "--multirun" for a in shlex.split(c[1]))
]


def test_the_readme_has_commands() -> None:
    assert len(COMMANDS) >= 15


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


@pytest.mark.parametrize("line, args, shown_error", COMMANDS, ids=[f"README:{c[0]}" for c in COMMANDS])
def test_readme_command_runs_as_shown(line: int, args: str, shown_error: str | None, tmp_path: Path) -> None:
    argv = [a for a in shlex.split(args) if a not in ("-m", "--multirun")]
    if shown_error is not None:
        hint = cli.joined_sweep_hint(argv)
        if hint is not None:
            assert hint.splitlines()[0] == f"error: {shown_error}", f"README line {line}"
            return
        with pytest.raises(ConfigError) as raised:
            check(argv, tmp_path)
        # A sweep names the grid point first (pipeline.sweep.compose_error); the reason is the same.
        assert shown_error.split(" does not compose: ")[-1] == str(raised.value), f"README line {line}"
        return
    try:
        check(argv, tmp_path)
    except ConfigError as error:
        pytest.fail(f"README line {line}: run.py {args}\n  -> error: {error}")
