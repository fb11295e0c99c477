"""Command-line front of run.py: argument hints that Hydra's parser cannot give."""

from __future__ import annotations

import re
import sys
from collections.abc import Sequence

from opi_runner.pipeline.schema import ConfigError, RunConfig, unknown_key_error

# `group.key=A,B,other=C`: a second `key=` inside one override's value.
_JOINED_SWEEP = re.compile(r"^(?P<key>[\w.]+)=(?P<values>[^=\s]*?),(?P<other>[A-Za-z_][\w.]*)=(?P<rest>.*)$")


def joined_sweep_hint(argv: Sequence[str]) -> str | None:
    """Spell out the sweep for ``thresholds.ta=1,2,tc=0.5,0.9``-style arguments.

    Hydra sweeps one key per argument, so the working form is
    ``thresholds.ta=1,2 thresholds.tc=0.5,0.9``.
    """
    for arg in argv:
        if arg.startswith(("-", "hydra/")) or "'" in arg or '"' in arg:
            continue
        match = _JOINED_SWEEP.match(arg)
        if not match:
            continue
        key, values, other, rest = match["key"], match["values"], match["other"], match["rest"]
        group = key.rsplit(".", 1)[0] + "." if "." in key and "." not in other else ""
        fixed = f"{key}={values} {group}{other}={rest}"
        args = [a if a != arg else fixed for a in argv if a not in ("-m", "--multirun")]
        return (
            f"error: '{arg}' puts two keys in one argument. Hydra sweeps one key per argument:\n"
            f"    {_interpreter()} run.py -m {' '.join(args)}\n"
            f"(every combination of the listed values runs as one job of the grid)"
        )
    return None


def _interpreter() -> str:
    """How to name this Python in a suggested command: ``.venv/bin/python`` when it lives below
    the current directory (the README's form), else ``python`` (an activated environment)."""
    import os

    relative = os.path.relpath(sys.executable)
    return relative if not relative.startswith("..") and not os.path.isabs(relative) else "python"


def _first_line(text: str) -> str:
    return str(text).strip().splitlines()[0] if str(text).strip() else ""


def _composition_error(exc: Exception, overrides: Sequence[str]) -> ConfigError:
    """Hydra's composition error as one line naming the key (and, for an unknown key, the
    valid keys of its group instead of Hydra's "use +key" advice)."""
    from hydra.errors import MissingConfigException
    from omegaconf.errors import ConfigAttributeError, ConfigKeyError

    cause = exc.__cause__
    if isinstance(cause, (ConfigAttributeError, ConfigKeyError)) and getattr(cause, "full_key", None):
        return unknown_key_error(cause.full_key)
    if isinstance(exc, MissingConfigException):
        text = str(exc).split("\nConfig search path")[0]
        found = re.search(r"Could not find '([^']+)'", text)
        options = re.search(r"Available options in '([^']+)':\n((?:\t.*\n?)*)", text)
        if found and options:
            names = ", ".join(o.strip() for o in options[2].split("\n") if o.strip())
            return ConfigError(f"no config {found[1]!r}. Available options in {options[1]!r}: {names}")
        return ConfigError(" ".join(text.split()))
    merging = re.match(r"Error merging override (.*)", _first_line(str(exc)))
    if merging and cause is not None:
        return ConfigError(f"{merging[1]} is not allowed: {_first_line(getattr(cause, 'msg', cause))}")
    return ConfigError(_first_line(str(exc)) + (f": {_first_line(getattr(cause, 'msg', cause))}" if cause else ""))


def compose_checked(overrides: Sequence[str]) -> RunConfig:
    """Compose ``conf/config.yaml`` with ``overrides`` and load it as the job would.

    :raises ConfigError: a Hydra composition error, an unknown key or a value out of range.
    """
    from hydra import compose, initialize_config_dir
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    from opi_runner.pipeline.checks import load_config
    from opi_runner.project import project_root

    with initialize_config_dir(config_dir=str(project_root() / "conf"), version_base="1.3"):
        try:
            cfg = compose(config_name="config", overrides=list(overrides))
        except (HydraException, OmegaConfBaseException) as exc:
            raise _composition_error(exc, overrides) from None
    return load_config(cfg)


def check_overrides(argv: Sequence[str]) -> list[RunConfig]:
    """Compose and validate a single run's job before Hydra starts (no MLflow run, no
    compute). A sweep (``-m``) is checked by the opi sweeper (:mod:`opi_runner.pipeline.sweep`),
    which records refused grid points as FAILED children; Hydra's own flags (``--help``,
    ``--cfg``, ``-cn``) are left to Hydra.

    :return: the checked config, or nothing when the command is not a single run.
    :raises ConfigError: naming the key and what is allowed.
    """
    if any(a.startswith("-") for a in argv):
        return []
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    parser = OverridesParser.create()
    for arg in argv:
        try:
            override = parser.parse_override(arg)
        except HydraException as exc:
            raise ConfigError(f"cannot parse {arg!r}: {_first_line(str(exc))}") from None
        if override.is_sweep_override():
            raise ConfigError(f"{arg} lists several values: sweep them with -m, or write a list as [a,b]")
    return [compose_checked(argv)]


def check_argv(argv: Sequence[str]) -> None:
    """Exit with one ``error:`` line (status 2) for arguments that cannot make a valid job."""
    hint = joined_sweep_hint(argv)
    if hint:
        print(hint, file=sys.stderr)
        raise SystemExit(2)
    from opi_runner.pipeline.checks import preflight

    try:
        for cfg in check_overrides(argv):
            preflight(cfg)  # before Hydra makes its output directory (the job checks again: cheap)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
