"""The sqlite file behind a local MLflow store: whole or absent, checked on first contact.

MLflow creates a fresh store's tables in place, in some 60 schema migrations (a second or
more); a process killed meanwhile leaves a file that every later client refuses
(``table _alembic_tmp_metrics already exists``). Here the tables are made in a temporary file
beside the store and renamed into place (``os.replace``), under the lock file that serialises
every process's first contact (the one :func:`opi_runner.reports.store.open_client` takes),
so the store is either absent or complete. A store left half-made anyway (by a reader's
first contact, an older checkout) holds no run: it is made anew, with a warning. A store whose
pages are damaged is refused with the key named instead of being logged into.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import os
import sqlite3
from collections.abc import Iterator
from pathlib import Path

from opi_runner.pipeline.schema import ConfigError

log = logging.getLogger(__name__)

#: Where temporaries of a store being created live (beside it, so the rename stays on one
#: filesystem); any left when the lock is taken belong to a process that died creating one.
TEMP_INFIX = ".creating-"
#: Files sqlite keeps beside a database; a killed writer's journal must not meet a new file.
_SIDE_FILES = ("-journal", "-wal", "-shm")
#: Stores this process has found sound (checked once per process: see :func:`check_pages`)
#: and found complete (:func:`ensure`).
_SOUND: set[Path] = set()
_COMPLETE: set[Path] = set()


class StoreError(ConfigError):
    """The store cannot be used as it is (damaged pages, a schema this MLflow cannot read)."""


def database_path(uri: str) -> Path | None:
    """The file of a ``sqlite:///`` URI (query string dropped); None for other stores."""
    if not uri.startswith("sqlite:///"):
        return None
    return Path(uri.removeprefix("sqlite:///").split("?")[0])


def _setting(key: str, database: Path) -> str:
    """``tracking.uri='sqlite:////a/mlflow.db'``: how errors name the store (checks' idiom)."""
    return f"{key}={f'sqlite:///{database}'!r}"


@contextlib.contextmanager
def first_contact_lock(database: Path) -> Iterator[None]:
    """The lock beside the database that serialises first contact (``<db>.lock``, the same
    file ``reports.store.open_client`` locks); released when the holder exits or dies."""
    with open(f"{database}.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        yield


def check_pages(database: Path, key: str = "tracking.uri") -> None:
    """Refuse a store whose pages are damaged (sqlite's ``quick_check``), once per process.

    ``quick_check`` reads every page but skips index-content checks: on a 105 MB store it took
    0.1 s with the file in the page cache and 1.2 s cold (``integrity_check``: 0.5 s warm), so a
    job pays it once on first contact.

    :raises StoreError: naming ``key``, the file and sqlite's first complaint.
    """
    if database in _SOUND or not database.is_file() or database.stat().st_size == 0:
        return
    try:
        with contextlib.closing(sqlite3.connect(database, timeout=60)) as db:
            problems = [row[0] for row in db.execute("PRAGMA quick_check(5)")]
    except sqlite3.DatabaseError as exc:
        problems = [str(exc)]
    if problems != ["ok"]:
        raise StoreError(
            f"{_setting(key, database)}: the MLflow store is damaged (sqlite quick_check: {problems[0]}); "
            f"nothing was logged to it. Recover what it holds with `sqlite3 {database} .recover`, or move it "
            "aside and name a new store"
        )
    _SOUND.add(database)


def _schema(database: Path) -> tuple[str | None, set[str], int]:
    """The store's schema revision (None: no ``alembic_version``), its tables, and how many
    runs and named experiments it holds (what rebuilding it would lose)."""
    with contextlib.closing(sqlite3.connect(database, timeout=60)) as db:
        tables = {row[0] for row in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        revision = None
        if "alembic_version" in tables:
            row = db.execute("SELECT version_num FROM alembic_version").fetchone()
            revision = row[0] if row else None
        held = 0
        if "runs" in tables:
            held += db.execute("SELECT COUNT(*) FROM runs").fetchone()[0]
        if "experiments" in tables:  # experiment 0, "Default", comes with every store
            held += db.execute("SELECT COUNT(*) FROM experiments WHERE experiment_id != 0").fetchone()[0]
    return revision, tables, held


def _create(database: Path) -> None:
    """Make a complete store at ``database``: the tables in a temporary file beside it, then
    one rename. A kill at any moment leaves the old file (or none) and a temporary."""
    import sqlalchemy
    from mlflow.store.db.utils import _initialize_tables, _verify_schema

    temporary = database.with_name(f"{database.name}{TEMP_INFIX}{os.getpid()}")
    engine = sqlalchemy.create_engine(f"sqlite:///{temporary}", poolclass=sqlalchemy.pool.NullPool)
    try:
        _initialize_tables(engine)
        _verify_schema(engine)
    finally:
        engine.dispose()
    with open(temporary, "rb") as fh:
        os.fsync(fh.fileno())
    for suffix in _SIDE_FILES:  # a hot journal would be "rolled back" into the new file
        Path(f"{database}{suffix}").unlink(missing_ok=True)
    os.replace(temporary, database)
    directory = os.open(database.parent, os.O_RDONLY)
    try:
        os.fsync(directory)
    finally:
        os.close(directory)


def ensure(database: Path, key: str = "tracking.uri") -> None:
    """Leave a complete, sound MLflow store at ``database`` (its directory must exist).

    Under the first-contact lock: remove temporaries of creators that died; create a missing
    (or empty) store atomically; make anew, with a warning, one left half-made (a schema short
    of this MLflow's, no run, no experiment); refuse a damaged one, or one at another schema
    revision that holds runs (MLflow's upgrade is the user's call).

    :raises StoreError: naming ``key`` and what to do.
    """
    if database in _COMPLETE:
        return
    if not database.parent.is_dir():  # preflight refuses it first; other callers get told too
        raise StoreError(f"{_setting(key, database)}: the directory {database.parent} does not exist; create it")
    from mlflow.store.db.utils import _get_latest_schema_revision

    with first_contact_lock(database):
        for temporary in database.parent.glob(f"{database.name}{TEMP_INFIX}*"):
            temporary.unlink(missing_ok=True)  # the lock is ours: its creator is gone
        if not database.exists() or database.stat().st_size == 0:
            _create(database)
            _SOUND.add(database)
            _COMPLETE.add(database)
            return
        check_pages(database, key)
        revision, tables, held = _schema(database)
        head = _get_latest_schema_revision()
        half_made = sorted(t for t in tables if t.startswith("_alembic_tmp_"))
        if revision == head and not half_made:
            _COMPLETE.add(database)
            return
        if held:
            raise StoreError(
                f"{_setting(key, database)}: the MLflow store's schema is at revision {revision}, this MLflow "
                f"needs {head}, and it holds {held} runs and experiments; back it up, then "
                f"`mlflow db upgrade sqlite:///{database}`"
            )
        log.warning(
            "the MLflow store %s was left half-made (schema revision %s of %s%s, no runs) by a process killed "
            "while creating it; made it anew",
            database,
            revision,
            head,
            f", leftover {', '.join(half_made)}" if half_made else "",
        )
        _create(database)
        _COMPLETE.add(database)
