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
import pickle
import shutil
import uuid
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from opi_runner import __version__
from opi_runner.pipeline import liveness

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
        # The owner in the name lets the next sweep remove it if this process is killed.
        tmp = self.root / f".tmp-{key}-{liveness.owner()}-{uuid.uuid4().hex[:8]}"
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


class CachedFitClassifier:
    """A classifier whose ``fit`` is looked up in a :class:`StageCache` first.

    OPI retrains its classifier on every iteration, and the jobs of a T_a x T_c grid train on
    the same dataset with the same labels and seeds until their thresholds make the partitions
    differ (the first iteration's labels are always the reward split). The key is the
    classifier's settings, the dataset's key, the labels, the actions and the seed, so a
    cached fit is the fit this job would have made. Everything else is delegated.
    """

    def __init__(self, inner: Any, cache: StageCache, settings: Mapping[str, Any], dataset_key: str) -> None:
        self.inner = inner
        self.cache = cache
        self.settings = dict(settings)
        self.dataset_key = dataset_key

    def fit(self, states: Any, actions: Any, labels: Any, num_blocks: int, *, seed: int) -> dict[str, float]:
        digest = hashlib.sha256()
        for array in (actions, labels):
            array = np.ascontiguousarray(array)
            digest.update(f"{array.dtype}{array.shape}".encode())
            digest.update(array.tobytes())
        spec = {
            "settings": self.settings,
            "num_blocks": int(num_blocks),
            "seed": int(seed),
            "pairs": digest.hexdigest(),
        }
        key = stage_key("fit", spec, {"collect": self.dataset_key})

        def compute(out: Path) -> None:
            metrics = self.inner.fit(states, actions, labels, num_blocks, seed=seed)
            with open(out / "classifier.pkl", "wb") as fh:
                pickle.dump((self.inner, metrics), fh)

        path, _ = self.cache.get_or_compute(key, compute)
        with open(path / "classifier.pkl", "rb") as fh:
            self.inner, metrics = pickle.load(fh)
        return metrics

    def __getattr__(self, name: str) -> Any:
        # num_actions, predict_proba, predict_all_actions, ...: the fitted classifier's.
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)
