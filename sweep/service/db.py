"""The service state: one SQLite file in WAL mode with durable commits (``synchronous = FULL``).

Tables: ``tokens`` (hashed bearer tokens), ``campaigns`` (one row per submission: owner, spec, state,
requests, cached progress), ``events`` (per campaign, numbered 1, 2, 3, ... with no gaps: the number is
taken in the same transaction as the change it records, so a killed service never skips or repeats
one) and ``idempotency`` (``Idempotency-Key`` -> campaign, per owner).

The service process writes through one connection and reads through a second one: in WAL mode a
reader never waits for a writer, so a poll on the event loop does not stall while a commit of a unit's
progress waits for its fsync in a thread (a disk busy with atlas writes can take 50-100 ms for one).
``sweep serve token ...`` opens its own (``busy_timeout`` makes it wait for the service's short
transactions, never fail).
"""

from __future__ import annotations

import contextlib
import json
import sqlite3
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

__all__ = ["Database", "ACTIVE", "TERMINAL", "STATES"]

STATES = ("queued", "running", "cancelling", "succeeded", "failed", "cancelled")
ACTIVE = ("queued", "running", "cancelling")
TERMINAL = ("succeeded", "failed", "cancelled")
SCHEMA_VERSION = 2  # 2: tokens.expires

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS tokens (
    id TEXT PRIMARY KEY, user TEXT NOT NULL, hash TEXT NOT NULL UNIQUE, admin INTEGER NOT NULL DEFAULT 0,
    created REAL NOT NULL, revoked REAL, expires REAL);
CREATE TABLE IF NOT EXISTS campaigns (
    number INTEGER PRIMARY KEY AUTOINCREMENT,
    id TEXT NOT NULL UNIQUE,
    owner TEXT NOT NULL,
    state TEXT NOT NULL,
    priority INTEGER NOT NULL DEFAULT 0,
    spec_json TEXT NOT NULL,
    spec_hash TEXT NOT NULL,
    store TEXT NOT NULL,
    created REAL NOT NULL,
    updated REAL NOT NULL,
    started REAL,
    finished REAL,
    cancel_requested INTEGER NOT NULL DEFAULT 0,
    resubmit_requested INTEGER NOT NULL DEFAULT 0,
    retry_failed INTEGER NOT NULL DEFAULT 0,
    runs INTEGER NOT NULL DEFAULT 0,
    message TEXT,
    units_total INTEGER NOT NULL DEFAULT 0,
    units_done INTEGER NOT NULL DEFAULT 0,
    units_failed INTEGER NOT NULL DEFAULT 0,
    points_total INTEGER NOT NULL DEFAULT 0,
    points_done INTEGER NOT NULL DEFAULT 0,
    points_failed INTEGER NOT NULL DEFAULT 0,
    run_points INTEGER NOT NULL DEFAULT 0,
    run_started REAL,
    last_seq INTEGER NOT NULL DEFAULT 0);
CREATE INDEX IF NOT EXISTS campaigns_state ON campaigns (state);
CREATE INDEX IF NOT EXISTS campaigns_owner ON campaigns (owner, state);
CREATE INDEX IF NOT EXISTS campaigns_hash ON campaigns (spec_hash, state);
CREATE TABLE IF NOT EXISTS events (
    campaign_id TEXT NOT NULL, seq INTEGER NOT NULL, time REAL NOT NULL, type TEXT NOT NULL, data TEXT NOT NULL,
    PRIMARY KEY (campaign_id, seq));
CREATE TABLE IF NOT EXISTS idempotency (
    owner TEXT NOT NULL, key TEXT NOT NULL, body_hash TEXT NOT NULL, campaign_id TEXT NOT NULL, created REAL NOT NULL,
    PRIMARY KEY (owner, key));
"""


class Database:
    """A thin layer over one sqlite3 connection. Every method is one short transaction."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.RLock()  # the writer connection
        self._read_lock = threading.Lock()  # the reader connection
        self._tokens: tuple[int, list[dict[str, Any]]] | None = None
        self.conn = sqlite3.connect(self.path, timeout=30, isolation_level=None, check_same_thread=False)
        self.conn.row_factory = sqlite3.Row
        self.conn.execute("PRAGMA busy_timeout = 30000")
        mode = self.conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
        if mode.lower() != "wal":
            raise RuntimeError(f"SQLite refused WAL mode on {self.path} (got {mode!r})")
        self.conn.execute("PRAGMA synchronous = FULL")
        self.conn.execute("PRAGMA foreign_keys = ON")
        with self._lock:
            self.conn.executescript(_SCHEMA)
        with self.transaction() as c:
            c.execute("INSERT OR IGNORE INTO meta (key, value) VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
            self._migrate(c)
        self.reader = sqlite3.connect(self.path, timeout=30, isolation_level=None, check_same_thread=False)
        self.reader.row_factory = sqlite3.Row
        self.reader.execute("PRAGMA busy_timeout = 30000")
        self.reader.execute("PRAGMA query_only = ON")

    @staticmethod
    def _migrate(c: sqlite3.Connection) -> None:
        """Bring a state file of an older version up to :data:`SCHEMA_VERSION` (additive changes only)."""
        version = int(c.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()[0])
        if version > SCHEMA_VERSION:
            raise RuntimeError(f"the state file is of schema version {version}, newer than this sweep "
                               f"({SCHEMA_VERSION}); upgrade sweep")
        if version < 2 and "expires" not in {r[1] for r in c.execute("PRAGMA table_info(tokens)")}:
            c.execute("ALTER TABLE tokens ADD COLUMN expires REAL")
        c.execute("UPDATE meta SET value = ? WHERE key = 'schema_version'", (str(SCHEMA_VERSION),))

    def close(self) -> None:
        with self._read_lock:
            self.reader.close()
        with self._lock:
            self.conn.close()

    @contextlib.contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """``BEGIN IMMEDIATE`` ... ``COMMIT`` (rolled back on an exception)."""
        with self._lock:
            self.conn.execute("BEGIN IMMEDIATE")
            try:
                yield self.conn
            except BaseException:
                self.conn.execute("ROLLBACK")
                raise
            self.conn.execute("COMMIT")

    def query(self, sql: str, params: tuple | dict = ()) -> list[dict[str, Any]]:
        """A read, through the reader connection: it sees every committed transaction and waits for none.
        (Reads inside a write transaction go through that transaction's connection.)"""
        with self._read_lock:
            return [dict(r) for r in self.reader.execute(sql, params).fetchall()]

    def one(self, sql: str, params: tuple | dict = ()) -> dict[str, Any] | None:
        rows = self.query(sql, params)
        return rows[0] if rows else None

    # ---------------------------------------------------------------- tokens
    def add_token(self, token_id: str, user: str, token_hash: str, admin: bool, expires: float | None = None) -> None:
        with self.transaction() as c:
            c.execute("INSERT INTO tokens (id, user, hash, admin, created, expires) VALUES (?, ?, ?, ?, ?, ?)",
                      (token_id, user, token_hash, int(admin), time.time(), expires))

    def revoke_tokens(self, name_or_id: str) -> int:
        with self.transaction() as c:
            cur = c.execute("UPDATE tokens SET revoked = ? WHERE revoked IS NULL AND (id = ? OR user = ?)",
                            (time.time(), name_or_id, name_or_id))
            return cur.rowcount

    def active_tokens(self) -> list[dict[str, Any]]:
        """The tokens not revoked (expired ones included: :func:`~sweep.service.auth.authenticate` checks
        ``expires``), re-read only when the database changed (the reader's ``PRAGMA data_version`` moves
        with every commit of another connection: the service's writer, or ``sweep serve token revoke``)."""
        with self._read_lock:
            version = self.reader.execute("PRAGMA data_version").fetchone()[0]
        if self._tokens is None or self._tokens[0] != version:
            self._tokens = (version, self.query("SELECT id, user, hash, admin, expires FROM tokens "
                                                 "WHERE revoked IS NULL"))
        return self._tokens[1]

    def all_tokens(self) -> list[dict[str, Any]]:
        return self.query("SELECT id, user, admin, created, revoked, expires FROM tokens ORDER BY created")

    def has_tokens(self, *, ever: bool = False) -> bool:
        """Any active token (``ever``: any token at all, also revoked ones)."""
        where = "" if ever else " WHERE revoked IS NULL"
        return self.one(f"SELECT 1 AS x FROM tokens{where} LIMIT 1") is not None

    # ---------------------------------------------------------------- campaigns
    def campaign(self, cid: str) -> dict[str, Any] | None:
        return self.one("SELECT * FROM campaigns WHERE id = ?", (cid,))

    def insert_campaign(self, c: sqlite3.Connection, row: dict[str, Any]) -> None:
        """Insert a new campaign (state ``queued``) and its first event, inside the caller's transaction."""
        now = time.time()
        row = dict(row, state="queued", created=now, updated=now, last_seq=0)
        cols = ", ".join(row)
        c.execute(f"INSERT INTO campaigns ({cols}) VALUES ({', '.join('?' * len(row))})", tuple(row.values()))
        self.append_event(c, row["id"], "submitted", {"state": "queued", "owner": row["owner"],
                                                       "priority": row["priority"], "spec_hash": row["spec_hash"]})

    @staticmethod
    def append_event(c: sqlite3.Connection, cid: str, kind: str, data: dict[str, Any]) -> int:
        """The next event of a campaign, numbered in the same transaction as the change it records."""
        seq = c.execute("UPDATE campaigns SET last_seq = last_seq + 1, updated = ? WHERE id = ? RETURNING last_seq",
                        (time.time(), cid)).fetchone()[0]
        c.execute("INSERT INTO events (campaign_id, seq, time, type, data) VALUES (?, ?, ?, ?, ?)",
                  (cid, seq, time.time(), kind, json.dumps(data, allow_nan=False)))
        return seq

    def set_state(self, cid: str, state: str, event: dict[str, Any] | None = None, **fields: Any) -> int:
        """Change a campaign's state (the dispatcher only) and record it as a ``state`` event."""
        fields["state"] = state
        now = time.time()
        if state == "running":
            fields.setdefault("started", now)
        if state in TERMINAL:
            fields.setdefault("finished", now)
        with self.transaction() as c:
            self._update(c, cid, fields)
            return self.append_event(c, cid, "state", {"state": state, **(event or {})})

    def update(self, cid: str, event: tuple[str, dict[str, Any]] | None = None, **fields: Any) -> int | None:
        """Update cached fields (progress, requests), optionally with an event, in one transaction."""
        with self.transaction() as c:
            self._update(c, cid, fields)
            if event is not None:
                return self.append_event(c, cid, event[0], event[1])
        return None

    @staticmethod
    def _update(c: sqlite3.Connection, cid: str, fields: dict[str, Any]) -> None:
        if not fields:
            return
        fields = dict(fields, updated=time.time())
        sets = ", ".join(f"{k} = ?" for k in fields)
        c.execute(f"UPDATE campaigns SET {sets} WHERE id = ?", (*fields.values(), cid))

    def events(self, cid: str, after: int = 0, limit: int = 100) -> list[dict[str, Any]]:
        rows = self.query("SELECT seq, time, type, data FROM events WHERE campaign_id = ? AND seq > ? "
                          "ORDER BY seq LIMIT ?", (cid, after, limit))
        for r in rows:
            r["data"] = json.loads(r["data"])
        return rows

    def delete_campaign(self, cid: str) -> None:
        with self.transaction() as c:
            c.execute("DELETE FROM events WHERE campaign_id = ?", (cid,))
            c.execute("DELETE FROM idempotency WHERE campaign_id = ?", (cid,))
            c.execute("DELETE FROM campaigns WHERE id = ?", (cid,))
