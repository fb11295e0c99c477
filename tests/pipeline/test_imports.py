"""A job without a network never imports torch (issue 12: torch is a third of a blocks-world job's start-up)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

HEAVY = ("torch", "stable_baselines3")

# Runs run.py in this interpreter, then reports which heavy modules it loaded.
_PROBE = """
import atexit, json, runpy, sys
atexit.register(lambda: print("LOADED=" + json.dumps([m for m in {heavy!r} if m in sys.modules])))
sys.argv = {argv!r}
runpy.run_path({run_py!r}, run_name="__main__")
"""


def _loaded_modules(runner, *overrides: str) -> list[str]:
    argv = [str(ROOT / "run.py"), *runner.args(*overrides)]
    code = _PROBE.format(heavy=HEAVY, argv=argv, run_py=str(ROOT / "run.py"))
    proc = subprocess.run([sys.executable, "-c", code], cwd=runner.tmp, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"run.py failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}"
    line = next(x for x in proc.stdout.splitlines() if x.startswith("LOADED="))
    return json.loads(line.removeprefix("LOADED="))


def test_blocks_world_job_never_imports_torch(runner) -> None:
    # scale=small sets collect.dqn.conv_layers, so validation checks the DQN layers too.
    assert _loaded_modules(runner, "env=blocks_world", "scale=small") == []


def test_the_probe_sees_torch_when_a_job_imports_it(runner) -> None:
    # The same probe with a DQN collector (a few steps): torch is there, so the check above can fail.
    loaded = _loaded_modules(
        runner,
        "env=pucks_stack2",
        "scale=smoke",
        "collect=dqn",
        "collect.steps=30",
        "collect.last_n=30",
        "stages=[collect]",
        "pictures=false",
    )
    assert "torch" in loaded
