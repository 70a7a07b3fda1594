"""The receiver's SQLite catalog: vehicles, sessions, segments, and the command queue.

The segment files are the truth about bytes; the catalog records what is known about
them (length, sha256, complete, last seen) and the commands queued per vehicle. It is
shared with ``sungate cloud send`` (another process), hence WAL mode and short
transactions. The file is ``<data>/.catalog.sqlite3``: no vehicle id can start with a dot.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

CATALOG_NAME = ".catalog.sqlite3"

_SCHEMA = """
CREATE TABLE IF NOT EXISTS vehicles (
    id TEXT PRIMARY KEY, first_seen_ns INTEGER, last_seen_ns INTEGER,
    online INTEGER NOT NULL DEFAULT 0, peer TEXT, software TEXT, boot_id TEXT);
CREATE TABLE IF NOT EXISTS sessions (
    vehicle TEXT NOT NULL, session TEXT NOT NULL, first_seen_ns INTEGER,
    PRIMARY KEY (vehicle, session));
CREATE TABLE IF NOT EXISTS segments (
    vehicle TEXT NOT NULL, segment TEXT NOT NULL, session TEXT NOT NULL,
    length INTEGER NOT NULL DEFAULT 0, offered INTEGER NOT NULL DEFAULT 0,
    sha256 TEXT, complete INTEGER NOT NULL DEFAULT 0, last_seen_ns INTEGER,
    PRIMARY KEY (vehicle, segment));
CREATE TABLE IF NOT EXISTS commands (
    id TEXT PRIMARY KEY, vehicle TEXT NOT NULL, kind TEXT NOT NULL, args TEXT NOT NULL,
    created_ns INTEGER NOT NULL, expires_ns INTEGER NOT NULL DEFAULT 0,
    sent_count INTEGER NOT NULL DEFAULT 0, last_sent_ns INTEGER,
    answered_ns INTEGER, ok INTEGER, result TEXT);
CREATE INDEX IF NOT EXISTS commands_pending ON commands (vehicle, answered_ns);
"""


@dataclass(frozen=True, slots=True)
class QueuedCommand:
    """A command waiting for (or holding) its answer."""

    id: str
    vehicle: str
    kind: str
    args: dict[str, Any]
    created_ns: int
    expires_ns: int
    sent_count: int = 0
    answered_ns: int | None = None
    ok: bool | None = None
    result: dict[str, Any] | None = None

    def to_obj(self) -> dict[str, Any]:
        """JSON form for the HTTP API and ``cloud send``."""
        return {"id": self.id, "vehicle": self.vehicle, "kind": self.kind, "args": self.args,
                "created_ns": self.created_ns, "expires_ns": self.expires_ns,
                "sent_count": self.sent_count, "answered_ns": self.answered_ns,
                "ok": self.ok, "result": self.result}


def _cmd(row: sqlite3.Row) -> QueuedCommand:
    return QueuedCommand(row["id"], row["vehicle"], row["kind"], json.loads(row["args"]),
                         row["created_ns"], row["expires_ns"], row["sent_count"],
                         row["answered_ns"], None if row["ok"] is None else bool(row["ok"]),
                         None if row["result"] is None else json.loads(row["result"]))


class Catalog:
    """Thread-safe access to the catalog file (one connection, one lock)."""

    def __init__(self, data_dir: Path, *, durable_commits: bool = False) -> None:
        self.path = Path(data_dir) / CATALOG_NAME
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.path, check_same_thread=False, timeout=10.0,
                                   isolation_level=None)
        self._db.row_factory = sqlite3.Row
        self._db.execute("PRAGMA journal_mode=WAL")
        # NORMAL: a power loss may undo the last commits; the receiver's are re-derived
        # from the files (lengths) and the car (SEAL again). A queued command is not:
        # ``cloud send`` commits with FULL (the WAL is fsynced before it says "queued").
        self._db.execute(f"PRAGMA synchronous={'FULL' if durable_commits else 'NORMAL'}")
        with self._lock:
            self._db.executescript(_SCHEMA)

    def close(self) -> None:
        """Close the connection."""
        with self._lock:
            self._db.close()

    def _exec(self, sql: str, params: tuple[Any, ...] = ()) -> list[sqlite3.Row]:
        with self._lock:
            return self._db.execute(sql, params).fetchall()

    # -- vehicles and segments ---------------------------------------------------------

    def vehicle_seen(self, vehicle: str, *, online: bool, peer: str = "", software: str = "",
                     boot_id: str = "") -> None:
        """Record a connection (or its end) of ``vehicle``."""
        now = time.time_ns()
        self._exec(
            "INSERT INTO vehicles (id, first_seen_ns, last_seen_ns, online, peer, software, "
            "boot_id) VALUES (?, ?, ?, ?, ?, ?, ?) ON CONFLICT(id) DO UPDATE SET "
            "last_seen_ns = excluded.last_seen_ns, online = excluded.online, "
            "peer = COALESCE(NULLIF(excluded.peer, ''), peer), "
            "software = COALESCE(NULLIF(excluded.software, ''), software), "
            "boot_id = COALESCE(NULLIF(excluded.boot_id, ''), boot_id)",
            (vehicle, now, now, int(online), peer, software, boot_id))

    def vehicle_touched(self, vehicle: str) -> None:
        """``vehicle`` sent data now (its last seen time)."""
        self._exec("UPDATE vehicles SET last_seen_ns = ? WHERE id = ?", (time.time_ns(), vehicle))

    def all_offline(self) -> None:
        """At receiver start nobody is connected."""
        self._exec("UPDATE vehicles SET online = 0")

    def segment_update(self, vehicle: str, segment: str, length: int, *,
                       offered: int | None = None) -> None:
        """The cloud's length of ``segment`` (and what the car offered, when known)."""
        now = time.time_ns()
        session = segment.split("/")[0]
        with self._lock:
            self._db.execute("INSERT OR IGNORE INTO sessions VALUES (?, ?, ?)",
                             (vehicle, session, now))
            self._db.execute(
                "INSERT INTO segments (vehicle, segment, session, length, offered, "
                "last_seen_ns) VALUES (?, ?, ?, ?, ?, ?) ON CONFLICT(vehicle, segment) DO "
                "UPDATE SET complete = CASE WHEN excluded.length = length THEN complete "
                "ELSE 0 END, "  # a copy that lost bytes (power loss) is complete no more
                "length = excluded.length, last_seen_ns = excluded.last_seen_ns, "
                "offered = MAX(offered, excluded.offered)",
                (vehicle, segment, session, length, offered or 0, now))

    def segment_complete(self, vehicle: str, segment: str, length: int, sha256: str) -> None:
        """``segment`` is sealed and verified in the cloud."""
        self.segment_update(vehicle, segment, length, offered=length)
        self._exec("UPDATE segments SET complete = 1, sha256 = ? WHERE vehicle = ? AND "
                   "segment = ?", (sha256, vehicle, segment))

    def complete_segments(self, vehicle: str) -> set[str]:
        """Keys of ``vehicle`` sealed and verified in the cloud."""
        return {r["segment"] for r in self._exec(
            "SELECT segment FROM segments WHERE vehicle = ? AND complete = 1", (vehicle,))}

    def complete_lengths(self, vehicle: str) -> dict[str, int]:
        """Sealed-and-verified keys of ``vehicle`` with the length they were verified at."""
        return {r["segment"]: r["length"] for r in self._exec(
            "SELECT segment, length FROM segments WHERE vehicle = ? AND complete = 1",
            (vehicle,))}

    def vehicle_known(self, vehicle: str) -> bool:
        """Has ``vehicle`` ever connected?"""
        return bool(self._exec("SELECT 1 FROM vehicles WHERE id = ?", (vehicle,)))

    def vehicles(self) -> list[dict[str, Any]]:
        """Every vehicle with its online state and totals."""
        rows = self._exec(
            "SELECT v.*, COUNT(s.segment) AS segments, COALESCE(SUM(s.length), 0) AS bytes, "
            "COALESCE(SUM(s.complete), 0) AS complete FROM vehicles v LEFT JOIN segments s "
            "ON s.vehicle = v.id GROUP BY v.id ORDER BY v.id")
        return [{"id": r["id"], "online": bool(r["online"]), "first_seen_ns":
                 r["first_seen_ns"], "last_seen_ns": r["last_seen_ns"], "peer": r["peer"],
                 "software": r["software"], "boot_id": r["boot_id"],
                 "segments": r["segments"], "bytes": r["bytes"],
                 "complete_segments": r["complete"]} for r in rows]

    def segments(self, vehicle: str) -> list[dict[str, Any]]:
        """Every segment of ``vehicle`` and how far it is shipped."""
        rows = self._exec("SELECT * FROM segments WHERE vehicle = ? ORDER BY segment",
                          (vehicle,))
        out = []
        for r in rows:
            state = "complete" if r["complete"] else (
                "shipping" if r["length"] < r["offered"] or not r["offered"] else "caught_up")
            out.append({"segment": r["segment"], "session": r["session"],
                        "length": r["length"], "offered": r["offered"],
                        "sha256": r["sha256"], "complete": bool(r["complete"]),
                        "state": state, "last_seen_ns": r["last_seen_ns"]})
        return out

    # -- commands ----------------------------------------------------------------------

    def queue_command(self, command_id: str, vehicle: str, kind: str, args: dict[str, Any],
                      expires_ns: int = 0) -> QueuedCommand:
        """Add a command for ``vehicle``; it is sent when the vehicle is (next) online."""
        now = time.time_ns()
        self._exec("INSERT INTO commands (id, vehicle, kind, args, created_ns, expires_ns) "
                   "VALUES (?, ?, ?, ?, ?, ?)",
                   (command_id, vehicle, kind, json.dumps(args), now, expires_ns))
        return QueuedCommand(command_id, vehicle, kind, args, now, expires_ns)

    def pending_commands(self, vehicle: str, now_ns: int | None = None) -> list[QueuedCommand]:
        """Unanswered, unexpired commands of ``vehicle``, oldest first."""
        now = time.time_ns() if now_ns is None else now_ns
        rows = self._exec(
            "SELECT * FROM commands WHERE vehicle = ? AND answered_ns IS NULL AND "
            "(expires_ns = 0 OR expires_ns > ?) ORDER BY created_ns, id", (vehicle, now))
        return [_cmd(r) for r in rows]

    def command_sent(self, command_id: str) -> None:
        """Count one delivery attempt."""
        self._exec("UPDATE commands SET sent_count = sent_count + 1, last_sent_ns = ? "
                   "WHERE id = ?", (time.time_ns(), command_id))

    def command_answered(self, vehicle: str, command_id: str, ok: bool,
                         result: dict[str, Any]) -> bool:
        """Store the first answer to ``command_id``; False when unknown or not its vehicle."""
        with self._lock:
            cur = self._db.execute(
                "UPDATE commands SET answered_ns = ?, ok = ?, result = ? WHERE id = ? AND "
                "vehicle = ? AND answered_ns IS NULL",
                (time.time_ns(), int(ok), json.dumps(result), command_id, vehicle))
            return cur.rowcount == 1

    def command(self, command_id: str) -> QueuedCommand | None:
        """One command by id."""
        rows = self._exec("SELECT * FROM commands WHERE id = ?", (command_id,))
        return _cmd(rows[0]) if rows else None

    def commands(self, vehicle: str) -> list[QueuedCommand]:
        """Every command of ``vehicle``, oldest first."""
        return [_cmd(r) for r in self._exec(
            "SELECT * FROM commands WHERE vehicle = ? ORDER BY created_ns, id", (vehicle,))]
