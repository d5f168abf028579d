"""The results store: one SQLite row per trial (standard library only).

A row is ``pending`` until its trial's result arrives, then ``done`` (with the result) or
``failed`` (with the error; the next sweep retries it). Each result is committed in its own
transaction (WAL mode), so killing the sweep at any moment loses only the trials that were
running, which are still ``pending`` and run again next time; a ``done`` trial never runs twice.
A lock file keeps two sweeps from sharing a store.
"""

from __future__ import annotations

import json
import os
import sqlite3
import time
from collections.abc import Iterable, Iterator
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


class StoreError(RuntimeError):
    """The results store cannot be used (locked by another sweep, or from another version)."""


class ResultsStore:
    """A sweep's SQLite database. Only the sweep's driver process writes it."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.db = sqlite3.connect(self.path, timeout=30.0, isolation_level=None)
        self.db.row_factory = sqlite3.Row
        self.db.execute("PRAGMA journal_mode=WAL")
        self.db.execute("PRAGMA synchronous=NORMAL")
        self.db.executescript(SCHEMA)
        row = self.db.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
        if row is None:
            self.db.execute("INSERT INTO meta VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
        elif int(row["value"]) != SCHEMA_VERSION:
            raise StoreError(f"{self.path} has results schema {row['value']}; this cqi writes {SCHEMA_VERSION}")
        self._lock_file: Any = None

    def close(self) -> None:
        self.unlock()
        self.db.close()

    def __enter__(self) -> ResultsStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the sweep lock ------------------------------------------------------------------------
    def lock(self) -> None:
        """Claim the store for one sweep; the OS releases the lock if the process dies."""
        if fcntl is None:
            return
        self._lock_file = open(str(self.path) + ".lock", "w")  # noqa: SIM115 (held for the sweep's life)
        try:
            fcntl.flock(self._lock_file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self._lock_file.close()
            self._lock_file = None
            raise StoreError(f"another sweep is using {self.path}; wait for it or use another --db") from None

    def unlock(self) -> None:
        if self._lock_file is not None and fcntl is not None:
            fcntl.flock(self._lock_file, fcntl.LOCK_UN)
            self._lock_file.close()
            self._lock_file = None

    # -- writing -------------------------------------------------------------------------------
    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        self.db.execute("BEGIN IMMEDIATE")
        try:
            yield self.db
        except BaseException:
            self.db.execute("ROLLBACK")
            raise
        self.db.execute("COMMIT")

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
    def pending(self, keys: Iterable[str]) -> list[dict[str, Any]]:
        """The specs of the given trials that are not done yet (pending or failed), in order."""
        wanted = list(keys)
        status = {r["key"]: r for r in self.db.execute("SELECT key, status, spec FROM trials")}
        return [json.loads(status[k]["spec"]) for k in wanted if status[k]["status"] != "done"]

    def counts(self, keys: Iterable[str]) -> dict[str, int]:
        """How many of the given trials are pending, done, failed."""
        status = dict(self.db.execute("SELECT key, status FROM trials").fetchall())
        out: dict[str, int] = {}
        for k in keys:
            out[status[k]] = out.get(status[k], 0) + 1
        return out

    def results(self, experiment: str | None = None, keys: Iterable[str] | None = None) -> list[dict[str, Any]]:
        """Finished trials with their spec, metrics, snapshots and policy, decoded."""
        rows = self.db.execute(
            "SELECT * FROM trials WHERE status = 'done'"
            + (" AND experiment = ?" if experiment else "")
            + " ORDER BY rowid",
            (experiment,) if experiment else (),
        ).fetchall()
        wanted = None if keys is None else set(keys)
        out = []
        for r in rows:
            if wanted is not None and r["key"] not in wanted:
                continue
            out.append(
                {
                    "key": r["key"],
                    "spec": json.loads(r["spec"]),
                    "metrics": json.loads(r["metrics"]),
                    "snapshots": json.loads(r["snapshots"]),
                    "policy": json.loads(r["policy"]),
                    "started": r["started"],
                    "finished": r["finished"],
                    "attempts": r["attempts"],
                }
            )
        return out

    def row(self, key: str) -> dict[str, Any] | None:
        r = self.db.execute("SELECT * FROM trials WHERE key = ?", (key,)).fetchone()
        return None if r is None else dict(r)
