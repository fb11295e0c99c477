"""Command-line front of run.py: argument hints that Hydra's parser cannot give."""

from __future__ import annotations

import re
import sys
from collections.abc import Sequence

# `group.key=A,B,other=C`: a second `key=` inside one override's value.
_JOINED_SWEEP = re.compile(r"^(?P<key>[\w.]+)=(?P<values>[^=\s]*?),(?P<other>[A-Za-z_][\w]*)=(?P<rest>.*)$")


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
        group = key.rsplit(".", 1)[0] + "." if "." in key else ""
        fixed = f"{key}={values} {group}{other}={rest}"
        return (
            f"error: '{arg}' puts two keys in one argument. Hydra sweeps one key per argument:\n"
            f"    python run.py -m {fixed}\n"
            f"(every combination of the listed values runs as one job of the grid)"
        )
    return None


def check_argv(argv: Sequence[str]) -> None:
    """Exit with a hint (status 2) for argument forms Hydra would reject with a bare parser error."""
    hint = joined_sweep_hint(argv)
    if hint:
        print(hint, file=sys.stderr)
        raise SystemExit(2)
