"""Tests of scripts/: the scripts run as subprocesses or are loaded by path; the hand-built
stacking fixtures of tests/transfer are shared with them."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest

SCRIPTS = Path(__file__).resolve().parents[2] / "scripts"
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "transfer"))


@pytest.fixture
def load_script():
    """``load_script("name")``: the module ``scripts/name.py``, loaded by path (scripts are no package)."""

    def load(name: str) -> ModuleType:
        spec = importlib.util.spec_from_file_location(name, SCRIPTS / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module

    return load
