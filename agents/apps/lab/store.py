"""The lab service's store: one SQLite file (standard library ``sqlite3``) in WAL mode under the
data directory, with a ``schema_version`` table (a newer file than this code is refused, an older
one is migrated forward, step by step, in one transaction each).

Tables: ``users`` (name, role, scrypt hash of the password, quota overrides), ``sessions`` and
``tokens`` (only the SHA-256 of each secret: a stolen file opens no session), ``experiments`` (what
was asked, its state, queue order, the launcher's pid while it runs, the gate's verdict),
``transitions`` (every state with its time), ``rigs`` (maintenance). Each thread gets its own
connection (:meth:`Store.db`); WAL lets the pages read while the dispatcher writes.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from pathlib import Path
from typing import Any, Iterable

SCHEMA_VERSION = 1

#: The experiment states (CONVENTIONS.md): queued → gating → refused | running → completed |
#: aborted | failed | interrupted; cancelled: taken out of the queue before it started.
STATES = ("queued", "gating", "refused", "running", "completed", "aborted", "failed", "interrupted", "cancelled")
ACTIVE = ("gating", "running")
FINAL = ("refused", "completed", "aborted", "failed", "interrupted", "cancelled")
ROLES = ("student", "instructor")

_MIGRATIONS: dict[int, str] = {
    1: """
    CREATE TABLE users (
        id INTEGER PRIMARY KEY, name TEXT UNIQUE NOT NULL,
        role TEXT NOT NULL CHECK (role IN ('student', 'instructor')),
        pw_hash TEXT NOT NULL, created REAL NOT NULL,
        experiments_per_day INTEGER, rig_minutes_per_week REAL);
    CREATE TABLE sessions (
        id_hash TEXT PRIMARY KEY, user_id INTEGER NOT NULL REFERENCES users(id) ON DELETE CASCADE,
        csrf TEXT NOT NULL, created REAL NOT NULL, expires REAL NOT NULL);
    CREATE TABLE tokens (
        id INTEGER PRIMARY KEY, token_hash TEXT UNIQUE NOT NULL,
        user_id INTEGER NOT NULL REFERENCES users(id) ON DELETE CASCADE, label TEXT NOT NULL, created REAL NOT NULL);
    CREATE TABLE experiments (
        id INTEGER PRIMARY KEY, user_id INTEGER NOT NULL REFERENCES users(id),
        target TEXT NOT NULL, rig_queue INTEGER NOT NULL, spec TEXT NOT NULL, state TEXT NOT NULL,
        queue_key REAL NOT NULL, duration_s REAL NOT NULL, submitted REAL NOT NULL,
        started REAL, ended REAL, pid INTEGER, pid_start INTEGER, endpoint TEXT,
        message TEXT NOT NULL DEFAULT '', verdict TEXT, rc INTEGER, abort_requested REAL);
    CREATE INDEX experiments_state ON experiments (state, queue_key);
    CREATE INDEX experiments_user ON experiments (user_id, id);
    CREATE TABLE transitions (
        experiment_id INTEGER NOT NULL REFERENCES experiments(id), state TEXT NOT NULL,
        at REAL NOT NULL, note TEXT NOT NULL DEFAULT '');
    CREATE INDEX transitions_exp ON transitions (experiment_id);
    CREATE TABLE rigs (name TEXT PRIMARY KEY, maintenance INTEGER NOT NULL DEFAULT 0, note TEXT NOT NULL DEFAULT '');
    """,
}


class StoreError(RuntimeError):
    """The store file cannot be used (a newer schema, not a database)."""


def _row(r: sqlite3.Row | None) -> dict | None:
    return dict(r) if r is not None else None


class Store:
    """The service's SQLite file (``DATA/lab.sqlite3``), one connection per thread."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._local = threading.local()
        self._migrate()

    def db(self) -> sqlite3.Connection:
        """This thread's connection (WAL, foreign keys on, 5 s busy timeout, autocommit)."""
        c = getattr(self._local, "db", None)
        if c is None:
            c = sqlite3.connect(self.path, timeout=5.0, isolation_level=None, check_same_thread=True)
            c.row_factory = sqlite3.Row
            c.execute("PRAGMA journal_mode=WAL")
            c.execute("PRAGMA synchronous=NORMAL")  # WAL: durable at each checkpoint, never corrupt
            c.execute("PRAGMA foreign_keys=ON")
            self._local.db = c
        return c

    def _migrate(self) -> None:
        c = self.db()
        try:
            c.execute("CREATE TABLE IF NOT EXISTS schema_version (version INTEGER NOT NULL)")
        except sqlite3.DatabaseError as e:
            raise StoreError(f"{self.path}: not a lab store ({e})") from None
        row = c.execute("SELECT version FROM schema_version").fetchone()
        have = row[0] if row else 0
        if have > SCHEMA_VERSION:
            raise StoreError(f"{self.path}: schema version {have} is newer than this service's ({SCHEMA_VERSION}); "
                             f"upgrade twotank-lab")
        for v in range(have + 1, SCHEMA_VERSION + 1):
            c.execute("BEGIN IMMEDIATE")
            for stmt in filter(str.strip, _MIGRATIONS[v].split(";")):
                c.execute(stmt)
            c.execute("DELETE FROM schema_version")
            c.execute("INSERT INTO schema_version (version) VALUES (?)", (v,))
            c.execute("COMMIT")

    def version(self) -> int:
        return self.db().execute("SELECT version FROM schema_version").fetchone()[0]

    # -- users ---------------------------------------------------------------------------------

    def add_user(self, name: str, role: str, pw_hash: str) -> int:
        """A new account; ValueError when the name is taken or the role unknown."""
        if role not in ROLES:
            raise ValueError(f"role {role!r}: one of {', '.join(ROLES)}")
        try:
            cur = self.db().execute("INSERT INTO users (name, role, pw_hash, created) VALUES (?, ?, ?, ?)",
                                    (name, role, pw_hash, time.time()))
        except sqlite3.IntegrityError:
            raise ValueError(f"user {name!r} exists already") from None
        return int(cur.lastrowid)

    def remove_user(self, name: str) -> bool:
        """Remove an account and its sessions and tokens (its experiments stay, for the record)."""
        c = self.db()
        u = self.user_by_name(name)
        if u is None:
            return False
        c.execute("BEGIN IMMEDIATE")
        c.execute("DELETE FROM sessions WHERE user_id = ?", (u["id"],))
        c.execute("DELETE FROM tokens WHERE user_id = ?", (u["id"],))
        c.execute("UPDATE users SET pw_hash = '!', role = 'student' WHERE id = ?", (u["id"],))
        c.execute("UPDATE users SET name = ? WHERE id = ?", (f"(removed #{u['id']}) {name}", u["id"]))
        c.execute("COMMIT")
        return True

    def user_by_name(self, name: str) -> dict | None:
        return _row(self.db().execute("SELECT * FROM users WHERE name = ?", (name,)).fetchone())

    def user(self, uid: int) -> dict | None:
        return _row(self.db().execute("SELECT * FROM users WHERE id = ?", (uid,)).fetchone())

    def users(self) -> list[dict]:
        return [dict(r) for r in self.db().execute("SELECT * FROM users WHERE pw_hash != '!' ORDER BY name")]

    def set_password(self, uid: int, pw_hash: str) -> None:
        self.db().execute("UPDATE users SET pw_hash = ? WHERE id = ?", (pw_hash, uid))

    def set_quota(self, uid: int, per_day: int | None, minutes_per_week: float | None) -> None:
        self.db().execute("UPDATE users SET experiments_per_day = ?, rig_minutes_per_week = ? WHERE id = ?",
                          (per_day, minutes_per_week, uid))

    # -- sessions and tokens (hashes only) --------------------------------------------------------

    def add_session(self, id_hash: str, uid: int, csrf: str, ttl_s: float) -> None:
        now = time.time()
        c = self.db()
        c.execute("DELETE FROM sessions WHERE expires < ?", (now,))
        c.execute("INSERT INTO sessions (id_hash, user_id, csrf, created, expires) VALUES (?, ?, ?, ?, ?)",
                  (id_hash, uid, csrf, now, now + ttl_s))

    def session(self, id_hash: str) -> dict | None:
        """The session (``id_hash``, ``csrf``, ``expires``, ``user_id``) and its user's row (every
        column of ``users``), expired or not: one query per request."""
        return _row(self.db().execute(
            "SELECT s.id_hash, s.csrf, s.expires, s.user_id, u.* FROM sessions s JOIN users u ON u.id = s.user_id "
            "WHERE s.id_hash = ?", (id_hash,)).fetchone())

    def drop_session(self, id_hash: str) -> None:
        self.db().execute("DELETE FROM sessions WHERE id_hash = ?", (id_hash,))

    def add_token(self, token_hash: str, uid: int, label: str) -> int:
        cur = self.db().execute("INSERT INTO tokens (token_hash, user_id, label, created) VALUES (?, ?, ?, ?)",
                                (token_hash, uid, label, time.time()))
        return int(cur.lastrowid)

    def token_user(self, token_hash: str) -> dict | None:
        return _row(self.db().execute(
            "SELECT u.* FROM tokens t JOIN users u ON u.id = t.user_id WHERE t.token_hash = ?",
            (token_hash,)).fetchone())

    # -- experiments -----------------------------------------------------------------------------

    def add_experiment(self, uid: int, target: str, rig_queue: bool, spec: dict, duration_s: float) -> int:
        """A new queued experiment (its queue place: after every other)."""
        c, now = self.db(), time.time()
        c.execute("BEGIN IMMEDIATE")
        key = c.execute("SELECT COALESCE(MAX(queue_key), 0) + 1 FROM experiments").fetchone()[0]
        cur = c.execute("INSERT INTO experiments (user_id, target, rig_queue, spec, state, queue_key, duration_s, "
                        "submitted) VALUES (?, ?, ?, ?, 'queued', ?, ?, ?)",
                        (uid, target, int(rig_queue), json.dumps(spec), key, duration_s, now))
        eid = int(cur.lastrowid)
        c.execute("INSERT INTO transitions (experiment_id, state, at) VALUES (?, 'queued', ?)", (eid, now))
        c.execute("COMMIT")
        return eid

    def experiment(self, eid: int) -> dict | None:
        return _row(self.db().execute(
            "SELECT e.*, u.name AS user_name FROM experiments e JOIN users u ON u.id = e.user_id WHERE e.id = ?",
            (eid,)).fetchone())

    def experiments(self, uid: int | None = None, states: Iterable[str] | None = None, limit: int = 200) -> list[dict]:
        """Experiments, newest first: of user ``uid`` (None: everyone's), in ``states`` (None: any)."""
        q = "SELECT e.*, u.name AS user_name FROM experiments e JOIN users u ON u.id = e.user_id WHERE 1=1"
        args: list[Any] = []
        if uid is not None:
            q += " AND e.user_id = ?"
            args.append(uid)
        if states is not None:
            states = list(states)
            q += f" AND e.state IN ({','.join('?' * len(states))})"
            args += states
        q += " ORDER BY e.id DESC LIMIT ?"
        return [dict(r) for r in self.db().execute(q, (*args, limit))]

    def queue(self, target: str | None = None) -> list[dict]:
        """The queued experiments in queue order (of one target, or all)."""
        q = "SELECT e.*, u.name AS user_name FROM experiments e JOIN users u ON u.id = e.user_id WHERE e.state = 'queued'"
        args: tuple = ()
        if target is not None:
            q, args = q + " AND e.target = ?", (target,)
        return [dict(r) for r in self.db().execute(q + " ORDER BY e.queue_key", args)]

    def queued_of(self, target: str, uid: int) -> tuple[int, list[int]]:
        """(experiments queued for ``target``, the ids of user ``uid``'s among them, in queue order)."""
        rows = self.db().execute("SELECT id, user_id FROM experiments WHERE state = 'queued' AND target = ? "
                                 "ORDER BY queue_key", (target,)).fetchall()
        return len(rows), [r[0] for r in rows if r[1] == uid]

    def ahead(self, targets: list[str], queue_key: float) -> tuple[int, float, int]:
        """(queued experiments of ``targets`` before ``queue_key``, their scheduled seconds, how many
        of them are rig runs): a queue place without reading the queue."""
        marks = ",".join("?" * len(targets))
        n, s, rigs = self.db().execute(
            f"SELECT COUNT(*), COALESCE(SUM(duration_s), 0), COALESCE(SUM(rig_queue), 0) FROM experiments "
            f"WHERE state = 'queued' AND target IN ({marks}) AND queue_key < ?", (*targets, queue_key)).fetchone()
        return int(n), float(s), int(rigs)

    def active(self, targets: list[str]) -> list[dict]:
        """The gating or running experiments of ``targets``: duration, start, rig_queue."""
        marks = ",".join("?" * len(targets))
        return [dict(r) for r in self.db().execute(
            f"SELECT duration_s, started, rig_queue FROM experiments WHERE state IN ('gating', 'running') "
            f"AND target IN ({marks})", targets)]

    def transition(self, eid: int, state: str, note: str = "", *, expect: Iterable[str] | None = None,
                   **fields: Any) -> bool:
        """Set experiment ``eid``'s state (and ``fields``), recording the transition with its time;
        with ``expect``, only if its state is one of those (False otherwise: nothing changed)."""
        assert state in STATES, state
        c, now = self.db(), time.time()
        if state in FINAL:
            fields.setdefault("ended", now)
        if note:
            fields.setdefault("message", note)
        sets = ", ".join(["state = ?"] + [f"{k} = ?" for k in fields])
        args: list[Any] = [state, *fields.values(), eid]
        where = "id = ?"
        if expect is not None:
            expect = list(expect)
            where += f" AND state IN ({','.join('?' * len(expect))})"
            args += expect
        c.execute("BEGIN IMMEDIATE")
        cur = c.execute(f"UPDATE experiments SET {sets} WHERE {where}", args)
        ok = cur.rowcount == 1
        if ok:
            c.execute("INSERT INTO transitions (experiment_id, state, at, note) VALUES (?, ?, ?, ?)",
                      (eid, state, now, note))
        c.execute("COMMIT")
        return ok

    def update(self, eid: int, **fields: Any) -> None:
        """Set ``fields`` of experiment ``eid`` (no state change)."""
        sets = ", ".join(f"{k} = ?" for k in fields)
        self.db().execute(f"UPDATE experiments SET {sets} WHERE id = ?", (*fields.values(), eid))

    def transitions(self, eid: int) -> list[dict]:
        return [dict(r) for r in self.db().execute(
            "SELECT state, at, note FROM transitions WHERE experiment_id = ? ORDER BY rowid", (eid,))]

    def move(self, eid: int, to_front: bool) -> bool:
        """Reorder the queue: experiment ``eid`` to the front (or the back) of every queued one."""
        c = self.db()
        c.execute("BEGIN IMMEDIATE")
        lo, hi = c.execute("SELECT MIN(queue_key), MAX(queue_key) FROM experiments WHERE state = 'queued'").fetchone()
        cur = c.execute("UPDATE experiments SET queue_key = ? WHERE id = ? AND state = 'queued'",
                        ((lo or 0) - 1 if to_front else (hi or 0) + 1, eid))
        c.execute("COMMIT")
        return cur.rowcount == 1

    def count_since(self, uid: int, since: float, rig_only: bool = False) -> tuple[int, float]:
        """(experiments, scheduled rig seconds) user ``uid`` submitted since ``since`` that were not
        cancelled or refused (what counts against a quota)."""
        q = ("SELECT COUNT(*), COALESCE(SUM(duration_s), 0) FROM experiments WHERE user_id = ? AND submitted >= ? "
             "AND state NOT IN ('cancelled', 'refused')")
        if rig_only:
            q += " AND rig_queue = 1"
        n, s = self.db().execute(q, (uid, since)).fetchone()
        return int(n), float(s)

    # -- rigs ------------------------------------------------------------------------------------

    def set_maintenance(self, rig: str, on: bool, note: str = "") -> None:
        self.db().execute("INSERT INTO rigs (name, maintenance, note) VALUES (?, ?, ?) ON CONFLICT(name) DO UPDATE "
                          "SET maintenance = excluded.maintenance, note = excluded.note", (rig, int(on), note))

    def maintenance(self) -> dict[str, str]:
        """Rig name → note, for every rig in maintenance."""
        return {r["name"]: r["note"] for r in self.db().execute("SELECT * FROM rigs WHERE maintenance = 1")}
