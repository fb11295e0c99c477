"""Content-addressed stage cache: a stage's output is stored under a key made from the
stage's own config and its inputs' keys, so a threshold sweep collects its dataset once and a
repeated command recomputes nothing.

Writes are atomic (compute into a private temporary directory, then rename), so parallel
jobs that need the same output never read a half-written one, and a failing job leaves
nothing behind.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import uuid
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from opi_runner import __version__

log = logging.getLogger(__name__)
_DONE = "DONE"


def stage_key(stage: str, config: Mapping[str, Any], inputs: Mapping[str, str] | None = None) -> str:
    """Key of a stage's output: its name, its config, its inputs' keys and the package version."""
    payload = {"stage": stage, "config": config, "inputs": dict(inputs or {}), "version": __version__}
    digest = hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()
    return f"{stage}-{digest[:16]}"


class StageCache:
    """Directories of finished stage outputs under ``root``."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)

    def path(self, key: str) -> Path:
        return self.root / key

    def has(self, key: str) -> bool:
        return (self.path(key) / _DONE).exists()

    def get_or_compute(self, key: str, compute: Callable[[Path], None]) -> tuple[Path, bool]:
        """Return (directory, True) for a cached key, else run ``compute(tmpdir)`` and publish it."""
        final = self.path(key)
        if self.has(key):
            log.info("cache hit %s", key)
            return final, True
        tmp = self.root / f".tmp-{key}-{uuid.uuid4().hex[:8]}"
        tmp.mkdir(parents=True)
        try:
            compute(tmp)
            (tmp / _DONE).write_text("")
            try:
                if final.exists() and not self.has(key):
                    shutil.rmtree(final)  # a leftover without its marker
                os.rename(tmp, final)
            except OSError:
                if not self.has(key):
                    raise
                log.info("another job published %s first; using it", key)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
        return final, False
