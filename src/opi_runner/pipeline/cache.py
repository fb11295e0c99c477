"""Content-addressed stage cache: a stage's output is stored under a key made from the
stage's own config and its inputs' keys, so a threshold sweep collects its dataset once and a
repeated command recomputes nothing.

Writes are atomic (compute into a private temporary directory, then rename), so parallel
jobs that need the same output never read a half-written one, and a failing job leaves
nothing behind. One job computes a key at a time: it holds a claim (``.lock-<key>``, its pid
and host, kept fresh while it computes) and a job that needs the same key waits for its entry
instead of computing it again, as the Table 1 trials of one source would on a cluster. A claim
whose writer died is taken over; the claim only saves work, the rename keeps entries whole.
Each entry carries a manifest (``MANIFEST.json``: size and sha256 of every file, written last,
inside the renamed directory); an entry whose files do not match it (an
edited ``metrics.json``, a truncated ``partition.pkl``, a missing or extra file, no manifest)
is never used: it is recomputed with a warning naming the file.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import re
import shutil
import socket
import time
import uuid
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

from opi_runner import __version__
from opi_runner.pipeline.liveness import HEARTBEAT_SECONDS, STALE_SECONDS, heartbeat

log = logging.getLogger(__name__)
MANIFEST = "MANIFEST.json"
_MANIFEST_FORMAT = 1
_TMP = ".tmp-"
# .tmp-<what>.<pid>@<host>.<token>; older versions wrote .tmp-<key>-<token> (writer unknown).
_TMP_NAME = re.compile(r"^\.tmp-(?P<what>.+)\.(?P<pid>\d+)@(?P<host>[A-Za-z0-9_-]+)\.(?P<token>[0-9a-f]{8})$")
# A job's claim on the key it computes: .lock-<key>, holding {"pid", "host", "since"}.
_LOCK = ".lock-"
#: Seconds between two looks of a job that waits for another job's entry.
WAIT_POLL_SECONDS = 2.0


def stage_key(stage: str, config: Mapping[str, Any], inputs: Mapping[str, str] | None = None) -> str:
    """Key of a stage's output: its name, its config, its inputs' keys and the package version."""
    payload = {"stage": stage, "config": config, "inputs": dict(inputs or {}), "version": __version__}
    digest = hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()
    return f"{stage}-{digest[:16]}"


def _host() -> str:
    """This host's name as it appears in temporary directory names."""
    return re.sub(r"[^A-Za-z0-9_-]", "-", socket.gethostname().split(".")[0])[:64] or "host"


def _files(directory: Path) -> list[Path]:
    """Every regular file under ``directory`` but the manifest, sorted (links count as files)."""
    return sorted(p for p in directory.rglob("*") if not p.is_dir() and p.relative_to(directory).as_posix() != MANIFEST)


def _sha256(path: Path) -> str:
    with open(path, "rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


# Digests this process already computed, by file identity and change stamps: a job checks an
# entry up to three times (is it cached, the stage's own check, get_or_compute), and hashing a
# pucks dataset takes seconds. A file changed after hashing gets a new ctime, so it is hashed
# again; only files last changed more than RACY_SECONDS before hashing are remembered, so that
# an edit within the same timestamp tick as the change before it cannot keep an old stamp
# (git's "racily clean" rule).
RACY_SECONDS = 2.0
_DIGESTS: dict[tuple[str, int, int, int, int, int], str] = {}


def _verified_sha256(path: Path) -> str:
    """``_sha256(path)``, remembered for the process while the file's stamps stay the same."""
    st = path.stat()
    stamp = (str(path.resolve()), st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)
    if stamp in _DIGESTS:
        return _DIGESTS[stamp]
    digest = _sha256(path)
    if time.time() - max(st.st_mtime, st.st_ctime) > RACY_SECONDS:
        _DIGESTS[stamp] = digest
    return digest


def write_manifest(directory: Path, key: str) -> None:
    """Record the size and sha256 of every file of an entry (call it last, before publishing)."""
    files = {
        p.relative_to(directory).as_posix(): {"bytes": p.stat().st_size, "sha256": _sha256(p)}
        for p in _files(directory)
    }
    manifest = {"format": _MANIFEST_FORMAT, "key": key, "version": __version__, "files": files}
    (directory / MANIFEST).write_text(json.dumps(manifest, indent=1, sort_keys=True))


def entry_damage(directory: Path, key: str) -> str | None:
    """Why the entry in ``directory`` must not be used (naming the file), or None if it is intact."""
    manifest_path = directory / MANIFEST
    if not manifest_path.is_file():
        return f"{manifest_path} is missing (an entry of an older version, or an interrupted copy)"
    try:
        manifest = json.loads(manifest_path.read_text())
        files = manifest["files"]
        if manifest["format"] != _MANIFEST_FORMAT or manifest["key"] != key or not isinstance(files, dict):
            return f"{manifest_path} is not the manifest of {key}"
    except (OSError, ValueError, KeyError, TypeError):
        return f"{manifest_path} is unreadable"
    present = {p.relative_to(directory).as_posix() for p in _files(directory)}
    extra = sorted(present - set(files))
    if extra:
        return f"{directory / extra[0]} is not in the manifest"
    for name, expected in sorted(files.items()):
        path = directory / name
        if name not in present:
            return f"{path} is missing"
        size = path.stat().st_size
        if size != expected.get("bytes"):
            return f"{path} has {size} bytes, the manifest says {expected.get('bytes')}"
        if _verified_sha256(path) != expected.get("sha256"):
            return f"{path} does not match its sha256 in the manifest (edited or corrupted)"
    return None


def _remove(path: Path) -> None:
    """Remove a directory tree or a file, as far as possible."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def _process_alive(pid: int, since: float) -> bool:
    """Whether process ``pid`` of this host runs and started no later than ``since`` (epoch s).

    A pid reused by a process started after the temporary directory was made is not its writer.
    """
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # another user's process: it exists
    try:  # Linux: field 22 of /proc/<pid>/stat is the start time in clock ticks after boot
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        boot = next(
            float(line.split()[1]) for line in Path("/proc/stat").read_text().splitlines() if line.startswith("btime")
        )
        started = boot + int(fields[19]) / os.sysconf("SC_CLK_TCK")
        return started <= since + 2.0  # btime and ticks are whole seconds / coarse
    except (OSError, ValueError, IndexError, StopIteration):
        return True  # no /proc: trust the pid


def _read_claim(lock: Path) -> dict[str, Any] | None:
    """The writer recorded in a claim file, or None (gone, being written, or unreadable)."""
    try:
        owner = json.loads(lock.read_text())
    except (OSError, ValueError):
        return None
    return owner if isinstance(owner, dict) else None


def _claim_stale(lock: Path, owner: dict[str, Any] | None) -> bool:
    """Whether a claim's writer is gone: a dead (or reused) pid on this host, or, for another
    host or an unreadable claim, no refresh for ``STALE_SECONDS``."""
    try:
        age = time.time() - lock.stat().st_mtime
    except OSError:
        return False  # just released: look again
    if owner is not None and owner.get("host") == _host():
        try:
            return not _process_alive(int(owner["pid"]), since=float(owner["since"]))
        except (KeyError, TypeError, ValueError):
            pass
    return age > STALE_SECONDS


def _describe(owner: dict[str, Any] | None) -> str:
    if owner is None:
        return "writer unknown"
    return f"pid {owner.get('pid')} on {owner.get('host')}"


class StageCache:
    """Directories of finished stage outputs under ``root``, each verified against its manifest."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)
        self._warned: set[tuple[str, str]] = set()

    def path(self, key: str) -> Path:
        return self.root / key

    def damage(self, key: str) -> str | None:
        """Why the entry of ``key`` exists but must not be used, or None (intact or absent)."""
        final = self.path(key)
        if not final.exists():
            return None
        try:  # hashing is ~1 GB/s: a few seconds for the largest (pucks) datasets
            problem = entry_damage(final, key) if final.is_dir() else f"{final} is not a directory"
        except OSError as exc:  # a file vanished or cannot be read
            problem = f"{exc.filename or final} cannot be read: {exc.strerror or exc}"
        if problem is not None and (key, problem) not in self._warned:
            self._warned.add((key, problem))
            log.warning("stage cache entry %s is damaged and will not be used: %s", key, problem)
        return problem

    def has(self, key: str) -> bool:
        """Whether an intact entry of ``key`` exists (a damaged one logs a warning and counts as absent)."""
        return self.path(key).exists() and self.damage(key) is None

    def get_or_compute(self, key: str, compute: Callable[[Path], None]) -> tuple[Path, bool]:
        """Return (directory, True) for an intact cached key, else run ``compute(tmpdir)`` and
        publish its output (replacing a damaged entry).

        While another live job computes the same key, wait for its entry and return it as a hit;
        if that job fails or dies, compute it here.
        """
        final = self.path(key)
        if self.has(key):
            log.info("cache hit %s", key)
            return final, True
        with self._claim(key) as claimed:
            if not claimed:
                return final, True
            return self._compute(key, compute), False

    def _compute(self, key: str, compute: Callable[[Path], None]) -> Path:
        """Run ``compute`` into a temporary directory and publish it as the entry of ``key``."""
        final = self.path(key)
        if final.exists():
            log.warning("recomputing stage cache entry %s", key)
        tmp = self._temp_dir(key)
        tmp.mkdir(parents=True)
        try:
            compute(tmp)
            write_manifest(tmp, key)
            try:
                if final.exists() and not self.has(key):
                    self._discard(final, key)
                os.rename(tmp, final)
            except OSError:
                if not self.has(key):
                    raise
                log.info("another job published %s first; using it", key)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
        return final

    def _lock_path(self, key: str) -> Path:
        return self.root / f"{_LOCK}{key}"

    @contextlib.contextmanager
    def _claim(self, key: str) -> Iterator[bool]:
        """Hold the claim to compute ``key`` (yields True), kept fresh while held and removed
        after; or yield False once the entry another job computed is published."""
        lock = self._lock_path(key)
        mine = self._acquire(key, lock)
        if mine is None:
            yield False
            return
        try:
            with heartbeat(lambda: os.utime(lock), every=HEARTBEAT_SECONDS):
                yield True
        finally:
            if _read_claim(lock) == mine:  # not a claim that replaced ours while we were stopped
                lock.unlink(missing_ok=True)

    def _acquire(self, key: str, lock: Path) -> dict[str, Any] | None:
        """Take the claim on ``key``, waiting while a live writer holds it; None once that
        writer's entry is published."""
        self.root.mkdir(parents=True, exist_ok=True)
        waiting_since: float | None = None
        while True:
            try:
                fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                owner = _read_claim(lock)
                if self.has(key):
                    log.info("cache hit %s (computed by another job meanwhile)", key)
                    return None
                if _claim_stale(lock, owner):
                    log.warning("the claim on %s of a writer that is gone (%s) is taken over", key, _describe(owner))
                    lock.unlink(missing_ok=True)
                elif waiting_since is None:
                    waiting_since = time.monotonic()
                    log.info("waiting for %s: another job computes it (%s)", key, _describe(owner))
                else:
                    time.sleep(WAIT_POLL_SECONDS)
                continue
            mine = {"pid": os.getpid(), "host": _host(), "since": time.time()}
            with os.fdopen(fd, "w") as fh:
                json.dump(mine, fh)
            if waiting_since is None:
                return mine
            if self.has(key):  # its writer published, then let go
                lock.unlink(missing_ok=True)
                log.info("cache hit %s (computed by another job meanwhile)", key)
                return None
            log.info(
                "computing %s after waiting %.0f s: its other writer ended without it",
                key,
                time.monotonic() - waiting_since,
            )
            return mine

    def remove_stale_temp_dirs(self, max_age_minutes: float = 24 * 60) -> list[Path]:
        """Remove the ``.tmp-*`` directories and ``.lock-*`` claims of writers that died (a
        killed job); return them.

        A directory written on this host is stale when its writer process is gone; one written
        on another host, or by an older version (writer unknown), when nothing in it changed
        for ``max_age_minutes``. A live writer's directory is never touched. Safe to call while
        other jobs write to the cache.

        :param max_age_minutes: age after which a directory of an unknown or remote writer is stale (> 0).
        """
        if not max_age_minutes > 0:
            raise ValueError(f"max_age_minutes must be > 0, got {max_age_minutes!r}")
        if not self.root.is_dir():
            return []
        host, now, removed = _host(), time.time(), []
        for lock in sorted(self.root.glob(f"{_LOCK}*")):
            if _claim_stale(lock, _read_claim(lock)):
                lock.unlink(missing_ok=True)
                log.info("removed the stale claim %s", lock)
                removed.append(lock)
        for tmp in sorted(self.root.glob(f"{_TMP}*")):
            try:  # the last change; its writer was alive then
                changed = max([tmp.lstat().st_mtime, *(p.lstat().st_mtime for p in tmp.rglob("*"))])
            except OSError:
                continue  # its writer just renamed or removed it
            match = _TMP_NAME.match(tmp.name)
            if match and match["host"] == host:
                stale = not _process_alive(int(match["pid"]), since=changed)
            else:
                stale = now - changed > 60 * max_age_minutes
            if stale:
                _remove(tmp)
                if not tmp.exists():
                    log.info("removed stale temporary cache directory %s", tmp)
                    removed.append(tmp)
        return removed

    def _temp_dir(self, what: str) -> Path:
        return self.root / f"{_TMP}{what}.{os.getpid()}@{_host()}.{uuid.uuid4().hex[:8]}"

    def _discard(self, final: Path, key: str) -> None:
        """Move a damaged entry out of the way in one rename (readers never see it half deleted)."""
        aside = self._temp_dir(f"damaged-{key}")
        os.rename(final, aside)
        _remove(aside)
