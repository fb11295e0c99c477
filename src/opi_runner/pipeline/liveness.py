"""Who owns a run or a cache temporary, and whether that owner still lives.

A job that dies by SIGKILL (OOM killer, ``kill -9``, a lost node) cannot end its MLflow run.
So every run records its process id and host when it opens and refreshes a heartbeat tag
while it lives; the next sweep or job can then tell a dead owner from a live one (the stage
cache does the same for its temporaries: ``StageCache.remove_stale_temp_dirs``).
No psutil: ``/proc`` and ``os.kill(pid, 0)`` are enough on Linux, where the project runs.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

log = logging.getLogger(__name__)

HOST_TAG = "opi.host"
PID_TAG = "opi.pid"
HEARTBEAT_TAG = "opi.heartbeat"
HEARTBEAT_SECONDS = 60.0
# A run whose heartbeat (or, with none, whose start) is older than this is dead: ten missed
# beats, so a loaded machine or a briefly locked sqlite store does not look like a death.
STALE_SECONDS = 600.0


LAUNCHER_ENV = "OPI_LAUNCHER_PID"


def mark_launcher() -> None:
    """Record this process as the sweep's launcher; its workers inherit the variable."""
    os.environ[LAUNCHER_ENV] = str(os.getpid())


def is_launcher() -> bool:
    """Whether this process launched the sweep (or runs a single job): not a worker."""
    return os.environ.get(LAUNCHER_ENV, str(os.getpid())) == str(os.getpid())


def host() -> str:
    return socket.gethostname()


def pid_alive(pid: int) -> bool:
    """Whether a process with this id exists on this host (a zombie counts as dead)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return True
    return state != "Z"


def owner_dead(pid: int, hostname: str) -> bool | None:
    """True/False for an owner on this host; None when it ran elsewhere (cannot tell)."""
    if hostname != host():
        return None
    return not pid_alive(pid)


def descendants(pid: int | None = None) -> list[int]:
    """Every live descendant process of ``pid`` (default: this one), children first."""
    root = os.getpid() if pid is None else pid
    parent_of: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        parent_of[int(entry.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    found, frontier = [], [root]
    while frontier:
        kids = [p for p, pp in parent_of.items() if pp in frontier]
        found.extend(kids)
        frontier = kids
    return found


def ignores_sigterm(pid: int) -> bool:
    """Whether the process ignores SIGTERM (``SigIgn`` in /proc): resource trackers do, and
    they exit by themselves once the processes they serve are gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("SigIgn:"):
                return bool(int(line.split()[1], 16) & (1 << (signal.SIGTERM - 1)))
    except (OSError, ValueError):
        pass
    return False


def end_descendants(grace: float = 5.0) -> list[int]:
    """SIGTERM every descendant of this process (a job ends its run KILLED on it), wait up to
    ``grace`` seconds, then SIGKILL what is left. Processes that ignore SIGTERM are left to
    end with this one. Returns the processes it signalled."""
    procs = [p for p in descendants() if not ignores_sigterm(p)]
    for pid in procs:
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGTERM)
    deadline = time.monotonic() + grace
    while time.monotonic() < deadline and any(pid_alive(p) for p in procs):
        _reap_children()
        time.sleep(0.1)
    for pid in procs + [p for p in descendants() if not ignores_sigterm(p)]:
        if pid_alive(pid):
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)
    _reap_children()
    return procs


def _reap_children() -> None:
    """Collect our exited children so they do not linger as zombies."""
    with contextlib.suppress(ChildProcessError, OSError):
        while os.waitpid(-1, os.WNOHANG)[0]:
            pass


@contextlib.contextmanager
def heartbeat(beat: Callable[[], None], every: float = HEARTBEAT_SECONDS) -> Iterator[None]:
    """Call ``beat()`` every ``every`` seconds in a daemon thread, for the duration."""
    stop = threading.Event()

    def loop() -> None:
        while not stop.wait(every):
            try:
                beat()
            except Exception as exc:  # noqa: BLE001 - a missed beat must not kill the job
                log.debug("heartbeat failed: %s", exc)

    thread = threading.Thread(target=loop, name="opi-heartbeat", daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(timeout=5)
