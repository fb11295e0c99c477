"""scripts/gpu_check.sh: the GPU check prepared for a lent machine refuses to start without its wheels."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "gpu_check.sh"


def test_without_wheels_it_names_the_step_that_makes_them(tmp_path: Path) -> None:
    # A checkout without .whl/: the script runs from the root above its own folder.
    (tmp_path / "scripts").mkdir()
    shutil.copy(SCRIPT, tmp_path / "scripts" / "gpu_check.sh")
    proc = subprocess.run(["bash", "scripts/gpu_check.sh"], cwd=tmp_path, capture_output=True, text=True)
    assert proc.returncode == 2
    assert "run 'scripts/gpu_check.sh wheels' here first" in proc.stderr
