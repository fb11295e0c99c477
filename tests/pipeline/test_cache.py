"""The stage cache: reuse of classifier fits across jobs (CachedFitClassifier), the integrity of
entries (never use a damaged one), the removal of killed writers' temporary directories, and one
writer per key (a job waits for the entry another live job computes)."""

from __future__ import annotations

import contextlib
import json
import logging
import multiprocessing
import os
import pickle
import shutil
import signal
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from opi_runner.classifiers import DecisionTreeBlockClassifier
from opi_runner.classifiers.base import StateActionClassifier
from opi_runner.pipeline import cache as cache_module
from opi_runner.pipeline.cache import MANIFEST, StageCache
from opi_runner.pipeline.cached_classifier import CachedFitClassifier


class CountingTree(DecisionTreeBlockClassifier):
    fits = 0

    def fit(self, states, actions, labels, num_blocks, *, seed):
        CountingTree.fits += 1
        return super().fit(states, actions, labels, num_blocks, seed=seed)


def test_a_fit_of_the_same_inputs_is_reused_and_predicts_the_same(tmp_path) -> None:
    rng = np.random.default_rng(0)
    states, actions = rng.integers(0, 3, (200, 4)).astype(np.float32), rng.integers(0, 5, 200)
    labels = (states[:, 0] + actions) % 3
    cache, settings = StageCache(tmp_path), {"classifier": "tree"}

    def fitted(labels, seed=0, dataset="collect-a", settings=settings):
        classifier = CachedFitClassifier(CountingTree(5), cache, settings, dataset)
        metrics = classifier.fit(states, actions, labels, 3, seed=seed)
        return classifier, metrics

    CountingTree.fits = 0
    first, metrics = fitted(labels)
    assert isinstance(first, StateActionClassifier)  # a classifier: nothing unwraps it
    again, metrics_again = fitted(labels)
    assert CountingTree.fits == 1 and metrics_again == metrics
    assert again.inner is not first.inner  # loaded from the cache, not shared in memory
    np.testing.assert_array_equal(again.predict_all_actions(states)[0], first.predict_all_actions(states)[0])
    assert again.num_actions == 5
    # Any input that can change the fit changes the key.
    fitted((labels + 1) % 3)
    fitted(labels, seed=1)
    fitted(labels, dataset="collect-b")
    fitted(labels, settings={"classifier": "other"})
    assert CountingTree.fits == 5


# ----------------------------------------------------------------------------- integrity
def write_entry(out: Path) -> None:
    """An entry with each kind of file the stages write."""
    (out / "metrics.json").write_text(json.dumps({"plan/mean_episode_reward": 98.6}))
    (out / "series.json").write_text(json.dumps({"step": [3, 7], "episode_reward": [0.0, 100.0]}))
    with open(out / "partition.pkl", "wb") as fh:
        pickle.dump({"num_blocks": 15, "labels": list(range(200))}, fh)
    np.savez(out / "dataset.npz", observations=np.arange(1000.0), actions=np.arange(1000) % 16)
    (out / "sub").mkdir()
    (out / "sub" / "part.bin").write_bytes(b"\x00" * 64)


def truncate(name: str):
    def damage(entry: Path) -> None:
        path = entry / name
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])

    return damage


def flip_a_byte(name: str):
    def damage(entry: Path) -> None:
        data = bytearray((entry / name).read_bytes())
        data[len(data) // 2] ^= 0xFF
        (entry / name).write_bytes(bytes(data))

    return damage


def edit_metrics(entry: Path) -> None:  # another value, same length: only the checksum tells
    path = entry / "metrics.json"
    path.write_text(path.read_text().replace("98.6", "99.9"))


DAMAGE = {
    "metrics.json edited": (edit_metrics, "metrics.json"),
    "partition.pkl truncated": (truncate("partition.pkl"), "partition.pkl"),
    "series.json truncated": (truncate("series.json"), "series.json"),
    "dataset.npz truncated": (truncate("dataset.npz"), "dataset.npz"),
    "dataset.npz byte flipped": (flip_a_byte("dataset.npz"), "dataset.npz"),
    "nested file emptied": (lambda e: (e / "sub" / "part.bin").write_bytes(b""), "sub/part.bin"),
    "file deleted": (lambda e: (e / "series.json").unlink(), "series.json"),
    "extra file": (lambda e: (e / "dqn.zip").write_bytes(b"PK"), "dqn.zip"),
    "manifest missing": (lambda e: (e / MANIFEST).unlink(), MANIFEST),
    "manifest truncated": (truncate(MANIFEST), MANIFEST),
    "manifest of another entry": (
        lambda e: (e / MANIFEST).write_text((e / MANIFEST).read_text().replace("plan-0", "plan-1")),
        MANIFEST,
    ),
    "older version (DONE, no manifest)": (
        lambda e: ((e / MANIFEST).unlink(), (e / "DONE").write_text("")),
        MANIFEST,
    ),
    "entry is a file": (lambda e: (shutil.rmtree(e), e.write_text("")), ""),
}


class Counting:
    def __init__(self) -> None:
        self.calls = 0

    def __call__(self, out: Path) -> None:
        self.calls += 1
        write_entry(out)


def read_entry(entry: Path) -> tuple:
    with np.load(entry / "dataset.npz") as data, open(entry / "partition.pkl", "rb") as fh:
        return (
            json.loads((entry / "metrics.json").read_text()),
            json.loads((entry / "series.json").read_text()),
            pickle.load(fh),
            data["observations"].sum(),
            sorted(p.relative_to(entry).as_posix() for p in entry.rglob("*")),
        )


def test_an_intact_entry_is_a_hit_with_a_manifest_of_every_file(tmp_path) -> None:
    cache, compute = StageCache(tmp_path), Counting()
    path, cached = cache.get_or_compute("plan-0", compute)
    assert not cached and cache.has("plan-0") and cache.damage("plan-0") is None
    manifest = json.loads((path / MANIFEST).read_text())
    names = {"metrics.json", "series.json", "partition.pkl", "dataset.npz", "sub/part.bin"}
    assert set(manifest["files"]) == names and manifest["key"] == "plan-0"
    assert manifest["files"]["sub/part.bin"]["bytes"] == 64
    assert cache.get_or_compute("plan-0", compute) == (path, True) and compute.calls == 1
    assert [p.name for p in tmp_path.iterdir()] == ["plan-0"]  # no temporary directory left


@pytest.mark.parametrize("kind", list(DAMAGE))
def test_a_damaged_entry_is_recomputed_with_a_warning_naming_the_file(tmp_path, caplog, kind: str) -> None:
    damage, name = DAMAGE[kind]
    cache, compute = StageCache(tmp_path), Counting()
    path, _ = cache.get_or_compute("plan-0", compute)
    expected = read_entry(path)
    damage(path)

    # A reader that may not recompute (a stage left out of ``stages``) sees no entry.
    with caplog.at_level(logging.WARNING, logger="opi_runner.pipeline.cache"):
        assert not StageCache(tmp_path).has("plan-0")
    assert str(path / name) in caplog.text and "damaged" in caplog.text

    again, cached = cache.get_or_compute("plan-0", compute)
    assert (again, cached, compute.calls) == (path, False, 2)
    assert read_entry(again) == expected  # the recomputed output, not the damaged one
    assert cache.get_or_compute("plan-0", compute) == (path, True) and compute.calls == 2
    assert [p.name for p in tmp_path.iterdir()] == ["plan-0"]  # the damaged copy is gone


def test_a_damaged_entry_another_job_replaced_first_is_used(tmp_path) -> None:
    cache = StageCache(tmp_path)
    path, _ = cache.get_or_compute("plan-0", write_entry)
    edit_metrics(path)

    def compute(out: Path) -> None:  # meanwhile a job that did not see our claim publishes an intact entry
        write_entry(out)
        shutil.rmtree(path)
        StageCache(tmp_path)._compute("plan-0", write_entry)

    assert cache.get_or_compute("plan-0", compute) == (path, False)
    assert cache.has("plan-0") and read_entry(path)[0] == {"plan/mean_episode_reward": 98.6}


def test_a_failing_compute_leaves_the_damaged_entry_unused(tmp_path) -> None:
    cache = StageCache(tmp_path)
    path, _ = cache.get_or_compute("plan-0", write_entry)
    edit_metrics(path)

    def fail(out: Path) -> None:
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        cache.get_or_compute("plan-0", fail)
    assert not cache.has("plan-0")
    assert [p.name for p in tmp_path.iterdir()] == ["plan-0"]


@pytest.mark.slow
def test_a_corrupted_stage_output_is_recomputed_end_to_end(runner) -> None:
    """The issue's report: an edited metrics.json was reported as the result (rc 0), truncated
    partition.pkl / series.json gave an unnamed unpickling / JSON error on every rerun."""
    runner("scale=smoke", "pictures=false")
    cache = runner.tmp / "cache"
    (plan,) = cache.glob("plan-*")
    (partition,) = cache.glob("partition-*")
    (collect,) = cache.glob("collect-*")
    metrics = json.loads((plan / "metrics.json").read_text())
    reward = metrics["plan/mean_episode_reward"]
    (plan / "metrics.json").write_text(json.dumps({**metrics, "plan/mean_episode_reward": reward + 1000}))
    truncate("partition.pkl")(partition)
    truncate("series.json")(collect)
    proc = runner("scale=smoke", "pictures=false")
    log = proc.stdout + proc.stderr
    for path in (plan / "metrics.json", partition / "partition.pkl", collect / "series.json"):
        assert f"{path} " in log  # the warning names the damaged file
    second, first = runner.runs()  # newest first
    assert second.data.metrics["plan/mean_episode_reward"] == reward == first.data.metrics["plan/mean_episode_reward"]
    assert second.data.metrics["collect/episodes"] == first.data.metrics["collect/episodes"]


# ----------------------------------------------------------------------------- temporary directories
def _killed_writer(root: Path) -> None:
    def compute(out: Path) -> None:
        (out / "partial.bin").write_bytes(b"x" * 10)
        os.kill(os.getpid(), signal.SIGKILL)  # as a SIGKILLed job dies, mid-compute

    StageCache(root).get_or_compute("partition-0", compute)


def test_temporary_directories_of_dead_writers_are_removed(tmp_path, monkeypatch) -> None:
    cache = StageCache(tmp_path)
    writer = multiprocessing.get_context("fork").Process(target=_killed_writer, args=(tmp_path,))
    writer.start()
    writer.join(30)
    assert writer.exitcode == -signal.SIGKILL
    (dead,) = tmp_path.glob(".tmp-partition-0*")
    assert f".{writer.pid}@" in dead.name

    host = dead.name.split("@")[1].rsplit(".", 1)[0]
    now = time.time()

    def make(name: str, changed: float = now) -> Path:
        path = tmp_path / name
        (path / "sub").mkdir(parents=True)
        (path / "sub" / "f").write_text("x")
        for p in (path / "sub" / "f", path / "sub", path):
            os.utime(p, (changed, changed))
        return path

    live = make(f".tmp-plan-0.{os.getpid()}@{host}.0123abcd")  # this process writes it
    reused = make(f".tmp-plan-1.{os.getpid()}@{host}.0123abce", now - 7200)  # before this process began
    remote_old = make(".tmp-plan-2.123@elsewhere.0123abcf", now - 7200)
    remote_new = make(".tmp-plan-3.123@elsewhere.0123abd0")
    legacy_old = make(".tmp-plan-4-0123abd1", now - 7200)  # older versions: no writer in the name
    legacy_new = make(".tmp-plan-5-0123abd2")
    cache.get_or_compute("plan-6", write_entry)

    # Three hours later, with a 4-hour limit: a live writer's directory stays whatever its age.
    monkeypatch.setattr(cache_module, "time", SimpleNamespace(time=lambda: now + 3 * 3600))
    removed = cache.remove_stale_temp_dirs(max_age_minutes=4 * 60)
    claim = tmp_path / ".lock-partition-0"  # the killed writer's claim on its key
    assert sorted(removed) == sorted([claim, dead, reused, remote_old, legacy_old])
    left = {p.name for p in tmp_path.iterdir()}
    assert left == {live.name, remote_new.name, legacy_new.name, "plan-6"}
    assert cache.has("plan-6")
    with pytest.raises(ValueError, match="max_age_minutes"):
        cache.remove_stale_temp_dirs(max_age_minutes=0)
    assert StageCache(tmp_path / "absent").remove_stale_temp_dirs() == []


def test_an_entry_checked_again_is_not_hashed_again_unless_a_file_changed(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(cache_module, "RACY_SECONDS", 0.0)  # the files were just written
    monkeypatch.setattr(cache_module, "_DIGESTS", {})
    hashed: list[str] = []
    sha256 = cache_module._sha256
    monkeypatch.setattr(cache_module, "_sha256", lambda path: hashed.append(path.name) or sha256(path))
    cache = StageCache(tmp_path)
    path, _ = cache.get_or_compute("plan-0", write_entry)
    hashed.clear()
    assert cache.has("plan-0") and cache.has("plan-0")
    assert sorted(hashed) == ["dataset.npz", "metrics.json", "part.bin", "partition.pkl", "series.json"]
    time.sleep(0.05)  # past the filesystem's timestamp tick
    edit_metrics(path)  # same size: only a new hash can tell
    assert not cache.has("plan-0")
    assert hashed[-1] == "metrics.json"


def test_a_file_changed_just_before_hashing_is_hashed_every_time(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(cache_module, "_DIGESTS", {})  # RACY_SECONDS as shipped: 2 s
    cache = StageCache(tmp_path)
    cache.get_or_compute("plan-0", write_entry)
    assert cache.has("plan-0")
    assert cache_module._DIGESTS == {}  # written a moment ago: nothing remembered


def _slow_writer(root: Path, started: Path, fail: bool) -> None:
    def compute(out: Path) -> None:
        started.touch()
        time.sleep(1.5)
        if fail:
            raise RuntimeError("the writer fails")
        write_entry(out)

    with contextlib.suppress(RuntimeError):
        StageCache(root).get_or_compute("collect-0", compute)


def _start_slow_writer(root: Path, fail: bool = False) -> multiprocessing.Process:
    started = root / "started"
    writer = multiprocessing.get_context("fork").Process(target=_slow_writer, args=(root / "cache", started, fail))
    writer.start()
    deadline = time.monotonic() + 30
    while not started.exists() and time.monotonic() < deadline:
        time.sleep(0.02)
    assert started.exists(), "the writer never began computing"
    return writer


@pytest.fixture
def quick_polls(monkeypatch):
    monkeypatch.setattr(cache_module, "WAIT_POLL_SECONDS", 0.05)


def test_a_job_waits_for_the_entry_another_live_job_computes(tmp_path, quick_polls, caplog) -> None:
    writer = _start_slow_writer(tmp_path)
    computed: list[Path] = []
    with caplog.at_level(logging.INFO, logger=cache_module.__name__):
        path, cached = StageCache(tmp_path / "cache").get_or_compute("collect-0", computed.append)
    writer.join(30)
    assert writer.exitcode == 0
    assert cached and computed == []  # the other job's entry, not a second computation
    assert StageCache(tmp_path / "cache").has("collect-0") and (path / "metrics.json").is_file()
    assert "waiting for collect-0: another job computes it (pid" in caplog.text
    assert not list((tmp_path / "cache").glob(".lock-*"))  # the writer released its claim


def test_a_waiting_job_computes_the_key_when_its_writer_fails(tmp_path, quick_polls, caplog) -> None:
    writer = _start_slow_writer(tmp_path, fail=True)
    with caplog.at_level(logging.INFO, logger=cache_module.__name__):
        path, cached = StageCache(tmp_path / "cache").get_or_compute("collect-0", write_entry)
    writer.join(30)
    assert not cached and (path / "metrics.json").is_file()
    assert "computing collect-0 after waiting" in caplog.text


def test_the_claim_of_a_killed_writer_is_taken_over_at_once(tmp_path, caplog) -> None:
    writer = multiprocessing.get_context("fork").Process(target=_killed_writer, args=(tmp_path,))
    writer.start()
    writer.join(30)
    assert (tmp_path / ".lock-partition-0").is_file()
    start = time.monotonic()
    _, cached = StageCache(tmp_path).get_or_compute("partition-0", write_entry)
    assert not cached and time.monotonic() - start < 5
    assert f"writer that is gone (pid {writer.pid} on" in caplog.text


def _publish(cache: StageCache, key: str) -> None:
    """An entry as another host's job publishes it: computed elsewhere, renamed into place."""
    tmp = cache.root / f".tmp-{key}.1@elsewhere.0123abcd"
    tmp.mkdir()
    write_entry(tmp)
    cache_module.write_manifest(tmp, key)
    os.rename(tmp, cache.path(key))


def test_another_hosts_claim_is_waited_for_while_fresh_and_taken_over_once_stale(tmp_path, quick_polls) -> None:
    cache = StageCache(tmp_path)
    fresh = tmp_path / ".lock-plan-0"
    fresh.write_text(json.dumps({"pid": 1, "host": "elsewhere", "since": time.time()}))
    publisher = threading.Timer(0.5, _publish, args=(cache, "plan-0"))
    publisher.start()
    computed: list[Path] = []
    _, cached = cache.get_or_compute("plan-0", computed.append)
    publisher.join()
    assert cached and computed == []
    assert fresh.exists()  # the other host's claim: only its owner removes it

    stale = tmp_path / ".lock-plan-1"
    stale.write_text(json.dumps({"pid": 1, "host": "elsewhere", "since": 0.0}))
    old = time.time() - cache_module.STALE_SECONDS - 60
    os.utime(stale, (old, old))  # no refresh for longer than a live writer's heartbeat allows
    _, cached = cache.get_or_compute("plan-1", write_entry)
    assert not cached and not stale.exists()
