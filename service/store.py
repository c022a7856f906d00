"""The job store: scenes, layouts, bakes and each bake's event log, in one SQLite file (WAL).

Connections are per thread; writes are serialised by one lock so that a read-check-write (idempotency,
the concurrency limit, terminal states) is atomic. Event `seq` is per bake and dense from 1; `pos`
orders all events of the store and is the cursor of the multiplexed stream.
"""

from __future__ import annotations

import bisect
import json
import sqlite3
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any

SCHEMA = """
CREATE TABLE IF NOT EXISTS scenes (
    id TEXT NOT NULL, tenant TEXT NOT NULL, filename TEXT NOT NULL, info TEXT NOT NULL,
    created REAL NOT NULL, PRIMARY KEY (id, tenant));
CREATE TABLE IF NOT EXISTS layouts (
    id TEXT NOT NULL, tenant TEXT NOT NULL, body TEXT NOT NULL, info TEXT NOT NULL,
    created REAL NOT NULL, PRIMARY KEY (id, tenant));
CREATE TABLE IF NOT EXISTS bakes (
    id TEXT PRIMARY KEY, tenant TEXT NOT NULL, scene TEXT NOT NULL, layout TEXT NOT NULL,
    quality TEXT NOT NULL, status TEXT NOT NULL, stages TEXT NOT NULL, created REAL NOT NULL,
    started REAL, finished REAL, error TEXT, idempotency_key TEXT, request_hash TEXT,
    volume_sha256 TEXT);
CREATE UNIQUE INDEX IF NOT EXISTS bakes_idempotency ON bakes (tenant, idempotency_key)
    WHERE idempotency_key IS NOT NULL;
CREATE INDEX IF NOT EXISTS bakes_tenant ON bakes (tenant, created);
CREATE TABLE IF NOT EXISTS events (
    pos INTEGER PRIMARY KEY AUTOINCREMENT, bake TEXT NOT NULL, tenant TEXT NOT NULL,
    seq INTEGER NOT NULL, kind TEXT NOT NULL, data TEXT NOT NULL, UNIQUE (bake, seq));
CREATE INDEX IF NOT EXISTS events_tenant ON events (tenant, pos);
"""

STAGE_NAMES = ("prepare", "irradiance", "depth", "assemble")


def stage_names(quality: dict[str, Any]) -> tuple[str, ...]:
    """A bake's stages, as the job graph runs them (`worker.graph.bake_stages`: the cache estimator adds
    `cache_seed` and `cache` after prepare)."""
    from worker.graph import bake_stages
    from worker.quality import Quality

    return bake_stages(Quality(**quality))


class BakeStatus(StrEnum):
    QUEUED = "queued"
    RUNNING = "running"
    CANCELLING = "cancelling"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"

    @property
    def terminal(self) -> bool:
        return self in TERMINAL


TERMINAL = frozenset({BakeStatus.SUCCEEDED, BakeStatus.FAILED, BakeStatus.CANCELLED})
ACTIVE = (BakeStatus.QUEUED.value, BakeStatus.RUNNING.value, BakeStatus.CANCELLING.value)


@dataclass
class BakeRow:
    id: str
    tenant: str
    scene: str
    layout: str
    quality: dict[str, Any]
    status: BakeStatus
    stages: list[dict[str, Any]]
    created: float
    started: float | None
    finished: float | None
    error: str | None
    idempotency_key: str | None
    request_hash: str | None
    volume_sha256: str | None

    @property
    def progress(self) -> float:
        """Fraction of the four stages done, each stage weighted equally."""
        if self.status is BakeStatus.SUCCEEDED:
            return 1.0
        fractions = [min(1.0, s["done"] / s["total"]) if s["total"] else 0.0 for s in self.stages]
        return sum(fractions) / max(len(self.stages), 1)


@dataclass(frozen=True)
class EventRow:
    """pos: cursor over all events of the store; seq: the bake's own sequence; text: the data as JSON."""

    pos: int
    bake: str
    tenant: str
    seq: int
    kind: str
    text: str

    @property
    def data(self) -> dict[str, Any]:
        return json.loads(self.text)


# Events appended by this process stay in memory too, so that many streams following the tail do not
# each query SQLite on every wake-up. Only this process writes the store, so the tail is complete.
RECENT_EVENTS = 8192


class IdempotencyConflict(Exception):
    """The key is known for this tenant with a different request body."""


class ConcurrencyLimit(Exception):
    def __init__(self, active: int):
        self.active = active


class Store:
    def __init__(self, path: Path):
        self.path = Path(path)
        self._local = threading.local()
        self._write = threading.RLock()
        self._recent: list[EventRow] = []
        self._pending: list[EventRow] = []
        with self._write:
            self._db().executescript(SCHEMA)

    def _db(self) -> sqlite3.Connection:
        db = getattr(self._local, "db", None)
        if db is None:
            db = sqlite3.connect(self.path, timeout=30, isolation_level=None, check_same_thread=False)
            db.row_factory = sqlite3.Row
            db.execute("PRAGMA journal_mode=WAL")
            db.execute("PRAGMA synchronous=NORMAL")
            db.execute("PRAGMA busy_timeout=30000")
            self._local.db = db
        return db

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        with self._write:
            db = self._db()
            db.execute("BEGIN IMMEDIATE")
            try:
                yield db
            except BaseException:
                db.execute("ROLLBACK")
                self._pending.clear()
                raise
            db.execute("COMMIT")
            # published in pos order, under the write lock, and only once durable
            if self._pending:
                if len(self._recent) + len(self._pending) > 2 * RECENT_EVENTS:
                    # a new list: readers holding the old one keep a consistent view
                    self._recent = self._recent[-RECENT_EVENTS:]
                self._recent.extend(self._pending)
                self._pending.clear()

    # ---- scenes ------------------------------------------------------------------------------------

    def add_scene(self, scene_id: str, tenant: str, filename: str, info: dict[str, Any]) -> None:
        with self._tx() as db:
            db.execute("INSERT OR IGNORE INTO scenes VALUES (?, ?, ?, ?, ?)",
                       (scene_id, tenant, filename, json.dumps(info), time.time()))

    def scene(self, scene_id: str, tenant: str) -> dict[str, Any] | None:
        row = self._db().execute("SELECT info FROM scenes WHERE id = ? AND tenant = ?",
                                 (scene_id, tenant)).fetchone()
        return json.loads(row["info"]) if row else None

    def delete_scene(self, scene_id: str, tenant: str) -> tuple[bool, list[str], bool]:
        """(existed, the tenant's unfinished bakes using it, whether any tenant still holds it).

        Deletes only when none of the tenant's unfinished bakes use it. A tenant cannot delete a scene its
        own unfinished bake uses, so when no tenant holds it no unfinished bake needs its file."""
        with self._tx() as db:
            if db.execute("SELECT 1 FROM scenes WHERE id = ? AND tenant = ?", (scene_id, tenant)).fetchone() is None:
                return False, [], True
            # only the caller's bakes: another tenant's bake of the same scene holds its own copy
            users = [r["id"] for r in db.execute(
                f"SELECT id FROM bakes WHERE scene = ? AND tenant = ? AND status IN ({','.join('?' * len(ACTIVE))})",
                (scene_id, tenant, *ACTIVE))]
            if users:
                return True, users, True
            db.execute("DELETE FROM scenes WHERE id = ? AND tenant = ?", (scene_id, tenant))
            held = db.execute("SELECT 1 FROM scenes WHERE id = ?", (scene_id,)).fetchone() is not None
            return True, [], held

    # ---- layouts -----------------------------------------------------------------------------------

    def add_layout(self, layout_id: str, tenant: str, body: dict[str, Any], info: dict[str, Any]) -> None:
        with self._tx() as db:
            db.execute("INSERT OR IGNORE INTO layouts VALUES (?, ?, ?, ?, ?)",
                       (layout_id, tenant, json.dumps(body), json.dumps(info), time.time()))

    def layout(self, layout_id: str, tenant: str) -> tuple[dict[str, Any], dict[str, Any]] | None:
        """(body, info) of a stored layout."""
        row = self._db().execute("SELECT body, info FROM layouts WHERE id = ? AND tenant = ?",
                                 (layout_id, tenant)).fetchone()
        return (json.loads(row["body"]), json.loads(row["info"])) if row else None

    def layout_body(self, layout_id: str) -> dict[str, Any] | None:
        row = self._db().execute("SELECT body FROM layouts WHERE id = ? LIMIT 1", (layout_id,)).fetchone()
        return json.loads(row["body"]) if row else None

    # ---- bakes -------------------------------------------------------------------------------------

    def create_bake(self, bake_id: str, tenant: str, scene: str, layout: str, quality: dict[str, Any],
                    idempotency_key: str | None, request_hash: str,
                    max_active: int) -> tuple[BakeRow, bool]:
        """(bake, created). An existing bake is returned for a known key with the same request hash."""
        with self._tx() as db:
            if idempotency_key is not None:
                row = db.execute("SELECT * FROM bakes WHERE tenant = ? AND idempotency_key = ?",
                                 (tenant, idempotency_key)).fetchone()
                if row is not None:
                    if row["request_hash"] != request_hash:
                        raise IdempotencyConflict()
                    return _bake(row), False
            active = db.execute(
                f"SELECT COUNT(*) FROM bakes WHERE tenant = ? AND status IN ({','.join('?' * len(ACTIVE))})",
                (tenant, *ACTIVE)).fetchone()[0]
            if active >= max_active:
                raise ConcurrencyLimit(active)
            now = time.time()
            stages = [{"name": name, "done": 0, "total": 0} for name in stage_names(quality)]
            db.execute("INSERT INTO bakes (id, tenant, scene, layout, quality, status, stages, created, "
                       "idempotency_key, request_hash) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                       (bake_id, tenant, scene, layout, json.dumps(quality), BakeStatus.QUEUED.value,
                        json.dumps(stages), now, idempotency_key, request_hash))
            self._append(db, bake_id, tenant, "state", {"status": BakeStatus.QUEUED.value})
            return _bake(db.execute("SELECT * FROM bakes WHERE id = ?", (bake_id,)).fetchone()), True

    def bake(self, bake_id: str, tenant: str | None = None) -> BakeRow | None:
        if tenant is None:
            row = self._db().execute("SELECT * FROM bakes WHERE id = ?", (bake_id,)).fetchone()
        else:
            row = self._db().execute("SELECT * FROM bakes WHERE id = ? AND tenant = ?",
                                     (bake_id, tenant)).fetchone()
        return _bake(row) if row else None

    def bakes(self, tenant: str, limit: int = 100, status: str | None = None) -> list[BakeRow]:
        query, args = "SELECT * FROM bakes WHERE tenant = ?", [tenant]
        if status is not None:
            query += " AND status = ?"
            args.append(status)
        query += " ORDER BY created DESC, id LIMIT ?"
        return [_bake(r) for r in self._db().execute(query, (*args, limit))]

    def unfinished_bakes(self) -> list[BakeRow]:
        rows = self._db().execute(
            f"SELECT * FROM bakes WHERE status IN ({','.join('?' * len(ACTIVE))}) ORDER BY created",
            ACTIVE)
        return [_bake(r) for r in rows]

    def set_status(self, bake_id: str, status: BakeStatus, error: str | None = None,
                   volume_sha256: str | None = None, event: dict[str, Any] | None = None) -> BakeRow | None:
        """Move a bake to `status` and log a `state` event (a `done` event when terminal).

        Returns the updated bake, or None when the move is refused: terminal states never change.
        """
        with self._tx() as db:
            row = db.execute("SELECT * FROM bakes WHERE id = ?", (bake_id,)).fetchone()
            current = BakeStatus(row["status"])
            if current.terminal or current is status:
                return None
            if status is BakeStatus.RUNNING and current is BakeStatus.CANCELLING:
                return None
            now = time.time()
            started = row["started"] if row["started"] is not None else (
                now if status is BakeStatus.RUNNING else None)
            finished = now if status.terminal else None
            db.execute("UPDATE bakes SET status = ?, started = ?, finished = ?, error = ?, volume_sha256 = ? "
                       "WHERE id = ?", (status.value, started, finished, error, volume_sha256, bake_id))
            bake = _bake(db.execute("SELECT * FROM bakes WHERE id = ?", (bake_id,)).fetchone())
            data = {"status": status.value, **(event or {})}
            if error is not None:
                data["error"] = error
            self._append(db, bake_id, row["tenant"], "done" if status.terminal else "state", data)
            return bake

    def record_progress(self, bake_id: str, stage: str, done: int, total: int,
                        message: str | None = None) -> None:
        """Update a stage's counters and log a `progress` event (not once the bake is terminal)."""
        with self._tx() as db:
            row = db.execute("SELECT tenant, status, stages FROM bakes WHERE id = ?", (bake_id,)).fetchone()
            if BakeStatus(row["status"]).terminal:
                return
            stages = json.loads(row["stages"])
            for s in stages:
                if s["name"] == stage:
                    s["done"], s["total"] = int(done), int(total)
            db.execute("UPDATE bakes SET stages = ? WHERE id = ?", (json.dumps(stages), bake_id))
            data: dict[str, Any] = {"stage": stage, "done": int(done), "total": int(total)}
            if message:
                data["message"] = message
            self._append(db, bake_id, row["tenant"], "progress", data)

    # ---- events ------------------------------------------------------------------------------------

    def _append(self, db: sqlite3.Connection, bake_id: str, tenant: str, kind: str,
                data: dict[str, Any]) -> int:
        seq = db.execute("SELECT COALESCE(MAX(seq), 0) + 1 FROM events WHERE bake = ?", (bake_id,)).fetchone()[0]
        text = json.dumps({"bake_id": bake_id, "seq": seq, **data, "time": time.time()})
        cursor = db.execute("INSERT INTO events (bake, tenant, seq, kind, data) VALUES (?, ?, ?, ?, ?)",
                            (bake_id, tenant, seq, kind, text))
        self._pending.append(EventRow(cursor.lastrowid, bake_id, tenant, seq, kind, text))
        return seq

    def _tail_after(self, pos: int) -> list[EventRow] | None:
        """Events after `pos` from memory, or None when memory does not reach back to `pos`."""
        recent = self._recent  # only ever appended to, or replaced whole
        if not recent or pos < recent[0].pos - 1:
            return None
        if pos >= recent[-1].pos:
            return []
        return recent[bisect.bisect_right(recent, pos, key=lambda e: e.pos):]

    def events_after(self, bake_id: str, seq: int, limit: int = 1000, pos: int | None = None) -> list[EventRow]:
        """The bake's events with a sequence above `seq`; `pos`, when given, is the cursor of that event
        (it lets the read come from memory)."""
        if pos is not None:
            tail = self._tail_after(pos)
            if tail is not None:
                return [e for e in tail if e.bake == bake_id][:limit]
        rows = self._db().execute(
            "SELECT pos, bake, tenant, seq, kind, data FROM events WHERE bake = ? AND seq > ? ORDER BY seq LIMIT ?",
            (bake_id, seq, limit))
        return [_event(r) for r in rows]

    def tenant_events_after(self, tenant: str, pos: int, limit: int = 1000) -> list[EventRow]:
        tail = self._tail_after(pos)
        if tail is not None:
            return [e for e in tail if e.tenant == tenant][:limit]
        rows = self._db().execute(
            "SELECT pos, bake, tenant, seq, kind, data FROM events WHERE tenant = ? AND pos > ? "
            "ORDER BY pos LIMIT ?", (tenant, pos, limit))
        return [_event(r) for r in rows]

    def last_pos(self) -> int:
        return self._db().execute("SELECT COALESCE(MAX(pos), 0) FROM events").fetchone()[0]

    def close(self) -> None:
        db = getattr(self._local, "db", None)
        if db is not None:
            db.close()
            self._local.db = None


def _bake(row: sqlite3.Row) -> BakeRow:
    return BakeRow(id=row["id"], tenant=row["tenant"], scene=row["scene"], layout=row["layout"],
                   quality=json.loads(row["quality"]), status=BakeStatus(row["status"]),
                   stages=json.loads(row["stages"]), created=row["created"], started=row["started"],
                   finished=row["finished"], error=row["error"], idempotency_key=row["idempotency_key"],
                   request_hash=row["request_hash"], volume_sha256=row["volume_sha256"])


def _event(row: sqlite3.Row) -> EventRow:
    return EventRow(pos=row["pos"], bake=row["bake"], tenant=row["tenant"], seq=row["seq"], kind=row["kind"],
                    text=row["data"])
