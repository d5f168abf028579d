"""The results store: one SQLite row per trial (standard library only).

A row is ``pending`` until its trial's result arrives, then ``done`` (with the result) or
``failed`` (with the error; the next sweep retries it). Each result is committed in its own
transaction (WAL mode), so killing the sweep at any moment loses only the trials that were
running, which are still ``pending`` and run again next time; a ``done`` trial never runs twice.
A lock file beside the store's real file (symbolic links resolved) keeps two sweeps from sharing
a store. ``ResultsStore(path, read_only=True)`` reads a store, even while a sweep writes it,
without creating or changing anything.

A store that cannot be used (a damaged file, a read-only file or filesystem, a full disk, a lock
held too long) is a :class:`StoreError` of one line naming the store, what happened and the fix
(:func:`database_problem`, which ``cqi tune`` uses for Optuna's storage too). A damaged file is
found before anything is written to it (``PRAGMA quick_check`` when opened for writing), and a
failed write is rolled back by SQLite: what the store held stays as it was.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import sqlite3
import time
import urllib.parse
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from cqi.experiments.config import Trial

try:
    import fcntl
except ImportError:  # Windows: no advisory locks; run one sweep per store at a time
    fcntl = None  # type: ignore[assignment]

SCHEMA_VERSION = 1

SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS trials (
    key TEXT PRIMARY KEY,
    experiment TEXT NOT NULL,
    setup TEXT NOT NULL,
    env TEXT NOT NULL,
    algo TEXT NOT NULL,
    trial INTEGER NOT NULL,
    seed INTEGER NOT NULL,
    spec TEXT NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('pending', 'done', 'failed')),
    attempts INTEGER NOT NULL DEFAULT 0,
    started REAL,
    finished REAL,
    worker TEXT,
    metrics TEXT,
    policy TEXT,
    snapshots TEXT,
    error TEXT
);
CREATE INDEX IF NOT EXISTS trials_by_experiment ON trials (experiment, status);
"""


SQLITE_HEADER = b"SQLite format 3\x00"


class StoreError(RuntimeError):
    """The results store cannot be used (a folder, not SQLite, locked by another sweep, from
    another version...). The message starts with the store's path, so that a command can put its
    flag in front: ``--db results.sqlite: another sweep is using it``."""


# What SQLite's failures mean for a user, and the fix: (error names, words in the message, what
# happened, the fix). Error names are Python 3.11's ``sqlite_errorname``; the words match older
# Pythons and SQLAlchemy's wrapped messages.
PROBLEMS = (
    (("SQLITE_FULL",), ("database or disk is full",), "the disk is full",
     "free space on its disk (or move the file and give its new path), then run the same command again: "
     "it goes on from what is stored, which the failed write left intact"),
    (("SQLITE_READONLY",), ("readonly database", "read-only"), "it cannot be written",
     "make the file and its folder writable (or copy the file to a writable place and give that path), "
     "then run the command again"),
    (("SQLITE_CORRUPT", "SQLITE_NOTADB"), ("malformed", "file is not a database"), "the database file is damaged",
     "nothing was written to it; recover what it holds with `sqlite3 {file} .recover | sqlite3 {recovered}` and "
     "use {recovered}, or start another file"),
    (("SQLITE_BUSY", "SQLITE_LOCKED"), ("database is locked", "database table is locked"),
     "another process kept it locked too long", "wait for that process to finish, then run the command again"),
    (("SQLITE_IOERR",), ("disk i/o error",), "its disk failed to read or write it",
     "check the disk (and that the file is on a local filesystem), then run the command again"),
    (("SQLITE_CANTOPEN",), ("unable to open database file",), "the file cannot be opened",
     "check that it and its folder exist and are readable and writable, then run the command again"),
)  # fmt: skip


def database_error(error: BaseException) -> BaseException | None:
    """The database driver's error behind ``error`` (itself, or one of its causes and contexts:
    Optuna and SQLAlchemy wrap SQLite's, and Optuna's own bookkeeping can fail on top of it), if any."""
    try:
        from sqlalchemy.exc import DBAPIError
    except ImportError:  # (the sweeps need no SQLAlchemy)
        DBAPIError = ()  # type: ignore[assignment,misc]
    seen: set[int] = set()
    todo = [error]
    while todo:
        e = todo.pop(0)
        if id(e) in seen:
            continue
        seen.add(id(e))
        if isinstance(e, sqlite3.Error):
            return e
        if isinstance(e, DBAPIError) and isinstance(e.orig, BaseException):
            todo.insert(0, e.orig)
            if not isinstance(e.orig, sqlite3.Error):
                return e.orig  # another database's driver
        todo += [c for c in (e.__cause__, e.__context__) if c is not None]
    return None


def database_problem(error: BaseException, file: str | os.PathLike[str] | None = None) -> str | None:
    """``error`` (or what caused it) as a database failure in words: "the disk is full
    (database or disk is full); free space ..."; None when no database failed. ``file``, the
    database's file when known, is named in the fix."""
    found = database_error(error)
    if found is None:
        return None
    message = " ".join(str(found).split())[:200] or type(found).__name__
    name = getattr(found, "sqlite_errorname", "") or ""
    shown = Path(file) if file is not None else Path("FILE")
    recovered = shown.with_name(f"{shown.stem}-recovered{shown.suffix}")
    for names, words, what, fix in PROBLEMS:
        if name.startswith(names) or any(w in message.lower() for w in words):
            return f"{what} ({message}); {fix.format(file=shown, recovered=recovered)}"
    return f"the database failed ({message}); run the command again, and if it fails again give another file"


class StoreFailure(StoreError):
    """A store that was open failed (a full disk, a damaged page, ...): :class:`StoreError`."""


def guarded(method: Callable[..., Any]) -> Callable[..., Any]:
    """A :class:`ResultsStore` method whose database failures become one-line StoreErrors."""

    @functools.wraps(method)
    def call(self: ResultsStore, *args: Any, **kwargs: Any) -> Any:
        try:
            return method(self, *args, **kwargs)
        except sqlite3.Error as e:
            raise StoreFailure(f"{self.label}: {database_problem(e, self.path)}") from None

    return call


def check_store_path(path: str | os.PathLike[str], *, must_exist: bool = False) -> Path:
    """``path`` can be (or become) a results store: not a folder, in an existing folder, and
    either absent (unless ``must_exist``), empty, or an SQLite file. Raises :class:`StoreError`
    without creating anything."""
    p = Path(path)
    if p.is_dir():
        raise StoreError(f"{path}: is a folder; give a file such as {p / 'results.sqlite'}")
    if not p.exists():
        if must_exist:
            raise StoreError(f"{path}: no such file")
        folder = p.parent
        if not folder.exists():
            raise StoreError(f"{path}: the folder {folder} does not exist; create it first")
        if not folder.is_dir():
            raise StoreError(f"{path}: {folder} is a file, not a folder")
        return p
    try:
        with open(p, "rb") as handle:
            header = handle.read(len(SQLITE_HEADER))
    except OSError as e:
        raise StoreError(f"{path}: cannot read it ({e.strerror or e})") from None
    if header and header != SQLITE_HEADER:
        raise StoreError(f"{path}: is not an SQLite file, so not a results store")
    return p


class ResultsStore:
    """A sweep's SQLite database. Only the sweep's driver process writes it.

    ``read_only``: open an existing store for reading (``cqi results``); nothing is created or
    changed, and a sweep may be writing it meanwhile."""

    def __init__(self, path: str | os.PathLike[str], *, read_only: bool = False) -> None:
        self.path = check_store_path(path, must_exist=read_only)
        self.read_only = read_only
        self.label = str(path)
        """How messages name the store (``--db results.sqlite`` once a command has opened it)."""
        self._lock_file: Any = None
        real = self.path.resolve()
        writable = os.access(real.parent, os.W_OK) and (not real.exists() or os.access(real, os.W_OK))
        if not read_only and not writable:
            raise StoreError(
                f"{path}: it cannot be written (the file, its folder or its filesystem is read-only); "
                "make them writable, or copy the file to a writable place and give that path"
            )
        try:
            if read_only:
                # On read-only media no one can write it, and SQLite could not make the shared-memory
                # file its WAL mode reads through: read it as immutable.
                uri = "file:" + urllib.parse.quote(str(real)) + "?mode=ro" + ("" if writable else "&immutable=1")
                self.db = sqlite3.connect(uri, uri=True, timeout=30.0, isolation_level=None)
            else:
                self.db = sqlite3.connect(self.path, timeout=30.0, isolation_level=None)
        except sqlite3.Error as e:
            raise StoreError(f"{path}: cannot open it: {database_problem(e, path)}") from None
        self.db.row_factory = sqlite3.Row
        try:
            self._check_schema(path)
        except BaseException:
            self.db.close()
            raise

    def _check_schema(self, path: str | os.PathLike[str]) -> None:
        """Refuse anything but a results store of this schema (or a new, empty file) before
        changing a byte; then, for writing, WAL mode and the tables."""
        try:
            tables = {r[0] for r in self.db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
            if tables and not {"meta", "trials"} <= tables:
                raise StoreError(f"{path}: is an SQLite database but not a results store (it has no trials table)")
            if not tables and self.read_only:
                raise StoreError(f"{path}: is empty, not a results store")
            if tables:
                row = self.db.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
                if row is None or row["value"] != str(SCHEMA_VERSION):
                    found = "no schema version" if row is None else f"results schema {row['value']}"
                    raise StoreError(f"{path}: has {found}; this cqi reads and writes schema {SCHEMA_VERSION}")
            if not self.read_only:
                if tables:  # nothing is written into a damaged file
                    check = [r[0] for r in self.db.execute("PRAGMA quick_check(3)")]
                    if check != ["ok"]:
                        raise sqlite3.DatabaseError(f"database disk image is malformed ({'; '.join(check)})")
                self.db.execute("PRAGMA journal_mode=WAL")
                self.db.execute("PRAGMA synchronous=NORMAL")
                self.db.executescript(SCHEMA)
                if not tables:
                    self.db.execute("INSERT INTO meta VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
        except sqlite3.Error as e:
            raise StoreError(f"{path}: cannot use it as a results store: {database_problem(e, path)}") from None

    def close(self) -> None:
        self.unlock()
        with contextlib.suppress(sqlite3.Error):
            self.db.close()

    def __enter__(self) -> ResultsStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the sweep lock ------------------------------------------------------------------------
    @property
    def lock_path(self) -> Path:
        """The lock file: beside the store's real file, so that every name of the store (a
        symbolic link, a relative path) locks the same file."""
        real = self.path.resolve()
        return real.with_name(real.name + ".lock")

    def lock(self) -> None:
        """Claim the store for one sweep; the OS releases the lock if the process dies."""
        if fcntl is None or self._lock_file is not None:
            return
        if self.read_only:
            raise StoreError(f"{self.path}: opened read-only; a sweep cannot lock it")
        try:
            self._lock_file = open(self.lock_path, "w")  # noqa: SIM115 (held for the sweep's life)
        except OSError as e:
            raise StoreError(f"{self.path}: cannot create its lock file {self.lock_path} ({e.strerror or e})") from None
        try:
            fcntl.flock(self._lock_file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self._lock_file.close()
            self._lock_file = None
            raise StoreError(f"{self.path}: another sweep is using it; wait for it or use another store") from None

    def unlock(self) -> None:
        if self._lock_file is not None and fcntl is not None:
            fcntl.flock(self._lock_file, fcntl.LOCK_UN)
            self._lock_file.close()
            self._lock_file = None

    # -- writing -------------------------------------------------------------------------------
    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """One transaction: committed whole, or rolled back (SQLite rolls back a failed write
        itself; a failure is a :class:`StoreFailure` naming the store and the fix)."""
        try:
            self.db.execute("BEGIN IMMEDIATE")
            try:
                yield self.db
                self.db.execute("COMMIT")
            except BaseException:
                if self.db.in_transaction:
                    with contextlib.suppress(sqlite3.Error):
                        self.db.execute("ROLLBACK")
                raise
        except sqlite3.Error as e:
            raise StoreFailure(f"{self.label}: {database_problem(e, self.path)}") from None

    def add(self, trials: Iterable[Trial]) -> None:
        """Register trials (those already known keep their rows and results)."""
        rows = [
            (t.key, t.experiment, t.setup, t.env, t.algo, t.trial, t.seed, json.dumps(t.to_dict(), sort_keys=True))
            for t in trials
        ]
        with self.transaction() as db:
            db.executemany(
                "INSERT OR IGNORE INTO trials (key, experiment, setup, env, algo, trial, seed, spec, status) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, 'pending')",
                rows,
            )

    def finish(self, key: str, result: dict[str, Any], started: float, finished: float, worker: str) -> None:
        with self.transaction() as db:
            db.execute(
                "UPDATE trials SET status = 'done', attempts = attempts + 1, started = ?, finished = ?, worker = ?, "
                "metrics = ?, policy = ?, snapshots = ?, error = NULL WHERE key = ?",
                (
                    started,
                    finished,
                    worker,
                    json.dumps(result["metrics"]),
                    json.dumps(result["policy"]),
                    json.dumps(result["snapshots"]),
                    key,
                ),
            )

    def fail(self, key: str, error: str, started: float | None, worker: str | None) -> None:
        with self.transaction() as db:
            db.execute(
                "UPDATE trials SET status = 'failed', attempts = attempts + 1, started = ?, finished = ?, worker = ?, "
                "error = ? WHERE key = ?",
                (started, time.time(), worker, error, key),
            )

    # -- reading -------------------------------------------------------------------------------
    @guarded
    def experiments(self) -> list[str]:
        """The experiments with trials in the store, in the order they were first added."""
        rows = self.db.execute("SELECT experiment, MIN(rowid) AS first FROM trials GROUP BY experiment ORDER BY first")
        return [r["experiment"] for r in rows]

    @guarded
    def trials(self, experiment: str | None = None) -> list[dict[str, Any]]:
        """Every trial, whatever its status, decoded: ``key``, ``spec``, ``status``, ``attempts``,
        ``started``, ``finished``, ``worker``, ``error``, and ``metrics``, ``snapshots``,
        ``policy`` (``None`` unless done)."""
        rows = self.db.execute(
            "SELECT * FROM trials" + (" WHERE experiment = ?" if experiment else "") + " ORDER BY rowid",
            (experiment,) if experiment else (),
        ).fetchall()
        return [decode(r) for r in rows]

    @guarded
    def pending(self, keys: Iterable[str]) -> list[dict[str, Any]]:
        """The specs of the given trials that are not done yet (pending or failed), in order."""
        wanted = list(keys)
        status = {r["key"]: r for r in self.db.execute("SELECT key, status, spec FROM trials")}
        return [json.loads(status[k]["spec"]) for k in wanted if status[k]["status"] != "done"]

    @guarded
    def counts(self, keys: Iterable[str]) -> dict[str, int]:
        """How many of the given trials are pending, done, failed."""
        status = dict(self.db.execute("SELECT key, status FROM trials").fetchall())
        out: dict[str, int] = {}
        for k in keys:
            out[status[k]] = out.get(status[k], 0) + 1
        return out

    @guarded
    def results(self, experiment: str | None = None, keys: Iterable[str] | None = None) -> list[dict[str, Any]]:
        """Finished trials with their spec, metrics, snapshots and policy, decoded."""
        rows = self.db.execute(
            "SELECT * FROM trials WHERE status = 'done'"
            + (" AND experiment = ?" if experiment else "")
            + " ORDER BY rowid",
            (experiment,) if experiment else (),
        ).fetchall()
        wanted = None if keys is None else set(keys)
        return [decode(r) for r in rows if wanted is None or r["key"] in wanted]

    @guarded
    def row(self, key: str) -> dict[str, Any] | None:
        r = self.db.execute("SELECT * FROM trials WHERE key = ?", (key,)).fetchone()
        return None if r is None else dict(r)


def decode(row: sqlite3.Row) -> dict[str, Any]:
    """A trial's row with its JSON columns decoded (``None`` where the column is empty)."""

    def load(column: str) -> Any:
        return None if row[column] is None else json.loads(row[column])

    return {
        "key": row["key"],
        "spec": json.loads(row["spec"]),
        "status": row["status"],
        "metrics": load("metrics"),
        "snapshots": load("snapshots"),
        "policy": load("policy"),
        "started": row["started"],
        "finished": row["finished"],
        "attempts": row["attempts"],
        "worker": row["worker"],
        "error": row["error"],
    }
