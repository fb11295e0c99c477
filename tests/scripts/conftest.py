"""Tests of scripts/: the scripts run as subprocesses or are loaded by path; the hand-built
stacking fixtures of tests/transfer are shared with them."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "transfer"))
