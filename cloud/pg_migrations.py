"""Versioned schema migrations for the fleet's PostgreSQL stores, and the connection that
opens migrated and reopens itself after the server went away.

Each store (``component``: "decoded", "catalog") is a numbered list of steps. The table
``schema_migrations(component, version, applied_ns, name)`` records the steps a database
has; at connect the missing ones are applied in order, each in its own transaction under
one advisory lock, so receivers starting at once apply every step exactly once (the others
wait, then find it done). A database made before versioning (its tables but no
``schema_migrations`` row) is adopted: step 1 is the unversioned schema, written with
``IF NOT EXISTS``, so running it there changes nothing. A database at a version newer
than the code is refused (:class:`SchemaTooNew`): an old receiver must not write into a
layout it does not know.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import psycopg
from psycopg.conninfo import conninfo_to_dict

from cloud.decoded_store import StoreUnavailable
from gateway.core.errors import SungateError

log = logging.getLogger(__name__)

# The key the unversioned decoded store took to create its schema: a receiver of that
# version starting during a migration waits for it.
MIGRATION_LOCK = 7400211
DEFAULT_TIMEOUT_S = 10.0  # connect, every statement, a TCP peer that went silent
PING_AFTER_S = 1.0  # a connection idle this long is checked before use

_TABLE = """CREATE TABLE IF NOT EXISTS schema_migrations (
    component TEXT NOT NULL, version INTEGER NOT NULL, applied_ns BIGINT NOT NULL,
    name TEXT NOT NULL, PRIMARY KEY (component, version))"""

Apply = str | Callable[[psycopg.Connection[Any]], None]


class SchemaTooNew(SungateError):
    """The database's schema is newer than this sungate knows."""


@dataclass(frozen=True, slots=True)
class Migration:
    """Step ``version`` of a component's schema: SQL, or a function of the connection
    (run inside the step's transaction)."""

    version: int
    name: str
    apply: Apply


def applied(db: psycopg.Connection[Any], component: str) -> list[tuple[int, str]]:
    """The (version, name) steps recorded for ``component``, in order."""
    if db.execute("SELECT to_regclass('schema_migrations')").fetchone() == (None,):
        return []
    return [(int(r[0]), r[1]) for r in db.execute(
        "SELECT version, name FROM schema_migrations WHERE component = %s ORDER BY version",
        (component,))]


def migrate(db: psycopg.Connection[Any], component: str, steps: Sequence[Migration], *,
            adopt_if: str | None = None) -> int:
    """Apply the steps of ``component`` the database lacks, in order; the version reached.

    ``adopt_if``: a table whose presence without any recorded step means an unversioned
    database of this component (logged as adopted). ``db`` must be in autocommit mode.
    """
    if [s.version for s in steps] != list(range(1, len(steps) + 1)):
        raise ValueError(f"{component}: migration versions must be 1..{len(steps)} in order")
    while True:
        with db.transaction():
            db.execute("SET LOCAL statement_timeout = 0")  # wait for a long step of another
            db.execute("SELECT pg_advisory_xact_lock(%s)", (MIGRATION_LOCK,))
            db.execute(_TABLE)
            row = db.execute("SELECT version, name FROM schema_migrations WHERE component "
                             "= %s ORDER BY version DESC LIMIT 1", (component,)).fetchone()
            current, current_name = (int(row[0]), row[1]) if row else (0, "")
            if current > len(steps):
                raise SchemaTooNew(
                    f"{_where(db)}: the {component} schema is at version {current} "
                    f"({current_name!r}); this sungate knows versions up to {len(steps)}: "
                    "upgrade sungate here (or point it at another database)")
            if current == len(steps):
                return current
            step = steps[current]
            name = step.name
            if current == 0 and adopt_if is not None and db.execute(
                    "SELECT to_regclass(%s)", (adopt_if,)).fetchone() != (None,):
                name += " (adopted an unversioned database)"
            if isinstance(step.apply, str):
                db.execute(step.apply)
            else:
                step.apply(db)
            db.execute("INSERT INTO schema_migrations VALUES (%s, %s, %s, %s)",
                       (component, step.version, time.time_ns(), name))
            log.info("%s: %s schema version %d: %s", _where(db), component, step.version,
                     name)


def _where(db: psycopg.Connection[Any]) -> str:
    info = db.info
    return f"postgresql://{info.host}:{info.port}/{info.dbname}"


def describe(url: str) -> str:
    """``url`` without user or password, for messages."""
    try:
        d = conninfo_to_dict(url)
    except psycopg.ProgrammingError:
        return "PostgreSQL (unparsable URL)"
    return f"postgresql://{d.get('host', 'localhost')}:{d.get('port', 5432)}/{d.get('dbname', '')}"


class PgLink:
    """One PostgreSQL connection behind a lock: opened and migrated on first use, every
    operation bounded in time, and after the server went away the next call reconnects.

    Connection-level failures (refused, reset, server shut down, statement timeout) raise
    :class:`StoreUnavailable`; other database errors pass through as psycopg raised them.
    While the server is down, calls within ``retry_s`` of a failed connect fail at once.
    A connection idle for a second is pinged first, so a restart between two calls is
    not seen by the second.
    """

    def __init__(self, url: str, what: str, component: str, steps: Sequence[Migration], *,
                 adopt_if: str | None = None,
                 on_connect: Callable[[psycopg.Connection[Any]], None] | None = None,
                 timeout_s: float = DEFAULT_TIMEOUT_S, retry_s: float = 1.0) -> None:
        self.url, self.what, self.component = url, what, component
        self._steps, self._adopt_if, self._on_connect = tuple(steps), adopt_if, on_connect
        self.timeout_s, self.retry_s = timeout_s, retry_s
        self._lock = threading.Lock()
        self._db: psycopg.Connection[Any] | None = None
        self._retry_at = 0.0
        self._used_at = 0.0
        self._last_error = ""
        self._closed = False
        self.connects = 0  # successful (re)connections, for metrics and tests

    def open(self) -> None:
        """Connect now (StoreUnavailable when the server cannot be reached)."""
        with self._lock:
            self._connected()

    def close(self) -> None:
        """Close the connection; later calls fail."""
        with self._lock:
            self._closed = True
            if self._db is not None:
                with contextlib.suppress(psycopg.Error):
                    self._db.close()
                self._db = None

    @contextlib.contextmanager
    def session(self) -> Iterator[psycopg.Connection[Any]]:
        """The connection (autocommit), held alone for the ``with`` block."""
        with self._lock:
            db = self._connected()
            try:
                yield db
            except (psycopg.OperationalError, psycopg.InterfaceError) as exc:
                if db.broken or db.closed:
                    self._drop()
                raise self._unavailable(exc) from exc
            finally:
                self._used_at = time.monotonic()

    def _unavailable(self, exc: BaseException) -> StoreUnavailable:
        detail = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        self._last_error = detail
        return StoreUnavailable(f"{self.what} at {describe(self.url)} is unavailable: {detail}")

    def _drop(self) -> None:
        if self._db is not None:
            with contextlib.suppress(psycopg.Error):
                self._db.close()
            self._db = None

    def _connected(self) -> psycopg.Connection[Any]:
        if self._closed:
            raise psycopg.InterfaceError(f"{self.what} is closed")
        live = self._db
        if live is not None and not live.closed and not live.broken:
            if time.monotonic() - self._used_at < PING_AFTER_S:
                return live
            try:  # idle a while: the server may have restarted meanwhile, unseen
                live.execute("SELECT 1")
                return live
            except (psycopg.OperationalError, psycopg.InterfaceError):
                log.info("%s at %s: the connection was lost while idle", self.what,
                         describe(self.url))
        self._drop()
        if time.monotonic() < self._retry_at:
            raise StoreUnavailable(f"{self.what} at {describe(self.url)} is unavailable: "
                                   f"{self._last_error} (retrying)")
        ms = max(1, int(self.timeout_s * 1000))
        db: psycopg.Connection[Any] | None = None
        try:
            db = psycopg.connect(
                self.url, autocommit=True, connect_timeout=max(2, round(self.timeout_s)),
                keepalives=1, keepalives_idle=max(1, int(self.timeout_s / 2)),
                keepalives_interval=1, keepalives_count=3, tcp_user_timeout=ms,
                application_name="sungate")
            db.execute("SELECT set_config('statement_timeout', %s, false)", (str(ms),))
            migrate(db, self.component, self._steps, adopt_if=self._adopt_if)
            if self._on_connect is not None:
                self._on_connect(db)
        except (psycopg.OperationalError, psycopg.InterfaceError) as exc:
            if db is not None:
                with contextlib.suppress(psycopg.Error):
                    db.close()
            self._retry_at = time.monotonic() + self.retry_s
            raise self._unavailable(exc) from exc
        except BaseException:
            if db is not None:
                db.close()
            raise
        self._db = db
        self._used_at = time.monotonic()
        self.connects += 1
        if self.connects > 1:
            log.info("%s at %s: reconnected", self.what, describe(self.url))
        return db
