"""The PostgreSQL stores when the server goes away: a bounded StoreUnavailable instead of a
hang or a raw psycopg error, and the next call after it is back reconnects by itself."""

from __future__ import annotations

import os
import re
import signal
import threading
import time
from collections.abc import Iterator

import psycopg
import pytest

from cloud.catalog_pg import PgCatalog
from cloud.decoded_pg import DAY_NS, PostgresStore
from cloud.decoded_store import Decoded, Progress, StoreUnavailable
from cloud.pg_migrations import PING_AFTER_S
from tests.pg_server import PgServer, new_database, pg_server

T0 = 20_443 * DAY_NS
SEG = "s1/seg-000001.mcap"
BOUND_S = 5.0  # a call against a stopped server answers within this


@pytest.fixture(scope="module")
def server() -> Iterator[PgServer]:
    pytest.importorskip("psycopg", reason="psycopg is not installed (a runtime dependency)")
    with pg_server() as srv:  # its own: these tests stop it
        yield srv


@pytest.fixture
def db_url(server: PgServer, request: pytest.FixtureRequest) -> str:
    return new_database(server.url, "r_" + re.sub(r"[^a-z0-9]", "_",
                                                  request.node.name.lower())[:50])


def timed(call, *args, **kw) -> float:
    """Seconds ``call`` took to raise StoreUnavailable."""
    t0 = time.monotonic()
    with pytest.raises(StoreUnavailable, match="unavailable"):
        call(*args, **kw)
    return time.monotonic() - t0


def until_back(call, limit_s: float = 30.0):
    """``call()`` once it stops raising StoreUnavailable (the retry gate may hold it)."""
    end = time.monotonic() + limit_s
    while True:
        try:
            return call()
        except StoreUnavailable:
            if time.monotonic() > end:
                raise
            time.sleep(0.1)


def bus(t: int) -> Decoded:
    return Decoded("/power/bus", t, {"power_w": float(t - T0)})


def test_a_stopped_server_then_back(server, db_url):
    store = PostgresStore(db_url, retry_s=0.5)
    catalog = PgCatalog(db_url, retry_s=0.5)
    try:
        store.commit("car1", SEG, Progress(100, 10), [bus(T0 + i) for i in range(10)])
        catalog.vehicle_seen("car1", online=True, receiver="rx-a")
        catalog.segment_update("car1", SEG, 100)
        cmd = catalog.queue_command("c-1-a", "car1", "ping", {})
        server.stop("fast")
        try:
            assert timed(store.progress, "car1", SEG) < BOUND_S
            assert timed(store.commit, "car1", SEG, Progress(200, 11), [bus(T0 + 10)]) < BOUND_S
            assert timed(store.series, "car1", "/power/bus", "power_w") < BOUND_S
            assert timed(catalog.vehicles) < BOUND_S
            assert timed(catalog.segment_update, "car1", SEG, 200) < BOUND_S
            assert timed(catalog.pending_commands, "car1") < 0.5  # the retry gate: at once
            with pytest.raises(StoreUnavailable) as err:
                store.latest("car1")
            assert isinstance(err.value, ConnectionError)
            assert "postgresql://127.0.0.1:" in str(err.value)
        finally:
            server.start()
        # nothing committed before was lost, and the calls go on where they stopped
        assert until_back(lambda: store.progress("car1", SEG)) == Progress(100, 10)
        store.commit("car1", SEG, Progress(200, 11), [bus(T0 + 10)])
        assert store.series("car1", "/power/bus", "power_w").t_ns == [T0 + i for i in range(11)]
        assert until_back(lambda: catalog.pending_commands("car1")) == [cmd]
        [v] = catalog.vehicles()
        assert (v["online"], v["receiver"], v["bytes"]) == (True, "rx-a", 100)
        catalog.segment_update("car1", SEG, 200)
        assert catalog.segments("car1")[0]["length"] == 200
    finally:
        store.close()
        catalog.close()


def test_a_restart_between_two_calls_is_not_seen(server, db_url):
    store, catalog = PostgresStore(db_url), PgCatalog(db_url)
    store.commit("car1", SEG, Progress(10, 1), [bus(T0)])
    catalog.vehicle_seen("car1", online=True)
    server.stop("fast")
    server.start()
    time.sleep(PING_AFTER_S + 0.1)  # idle long enough to be checked before use
    assert store.progress("car1", SEG) == Progress(10, 1)  # no StoreUnavailable: reconnected
    assert catalog.vehicle_known("car1")
    store.close()
    catalog.close()


def test_opening_while_the_server_is_down_fails_fast(server, db_url):
    server.stop("fast")
    try:
        t0 = time.monotonic()
        with pytest.raises(StoreUnavailable, match="the decoded store at postgresql://"):
            PostgresStore(db_url)
        with pytest.raises(ConnectionError):
            PgCatalog(db_url)
        assert time.monotonic() - t0 < 2 * BOUND_S
    finally:
        server.start()
    PostgresStore(db_url).close()


def test_a_server_that_never_answers_a_connect_is_given_up(server, db_url):
    pid = server.postmaster_pid()
    os.kill(pid, signal.SIGSTOP)  # the kernel still accepts; nobody answers
    try:
        t0 = time.monotonic()
        with pytest.raises(StoreUnavailable, match="timeout"):
            PgCatalog(db_url, timeout_s=2.0)
        assert time.monotonic() - t0 < 6.0
    finally:
        os.kill(pid, signal.SIGCONT)
    PgCatalog(db_url, timeout_s=2.0).close()


def test_a_statement_that_waits_too_long_is_cut(server, db_url):
    store = PostgresStore(db_url, timeout_s=1.0)
    store.commit("car1", SEG, Progress(10, 1), [bus(T0)])
    with psycopg.connect(db_url) as blocker:  # holds the table: a stuck server, as seen
        blocker.execute("LOCK TABLE progress IN ACCESS EXCLUSIVE MODE")
        t0 = time.monotonic()
        with pytest.raises(StoreUnavailable, match="statement timeout"):
            store.progress("car1", SEG)
        assert time.monotonic() - t0 < 3.0
    assert store.progress("car1", SEG) == Progress(10, 1)  # the same connection goes on
    store.close()


def test_threads_see_the_outage_and_the_return(server, db_url):
    store = PostgresStore(db_url, retry_s=0.2)
    stop = threading.Event()
    seen: dict[str, int] = {"ok": 0, "unavailable": 0, "other": 0}
    lock = threading.Lock()

    def poll() -> None:
        while not stop.is_set():
            try:
                store.all_progress()
                key = "ok"
            except StoreUnavailable:
                key = "unavailable"
            except BaseException:  # anything else is a failure of the test
                key = "other"
            with lock:
                seen[key] += 1
            time.sleep(0.01)

    threads = [threading.Thread(target=poll) for _ in range(3)]
    for t in threads:
        t.start()
    try:
        time.sleep(0.3)
        server.stop("fast")
        time.sleep(0.5)
        server.start()
        until_back(store.all_progress)
        with lock:
            before = seen["ok"]
        time.sleep(0.3)
    finally:
        stop.set()
        for t in threads:
            t.join()
        store.close()
    assert seen["other"] == 0 and seen["unavailable"] > 0 and seen["ok"] > before
