"""The catalog's contract (:class:`cloud.catalog.CatalogStore`), run on every backend in
``BACKENDS``: the SQLite file of one receiver and a fleet's PostgreSQL."""

from __future__ import annotations

import re
import sqlite3
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from cloud import commands
from cloud.catalog import CATALOG_NAME, Catalog, CatalogStore
from gateway.core.errors import ConfigError
from tests.pg_server import new_database, shared_postgres

SEG1, SEG2 = "s1/seg-000001.mcap", "s1/seg-000002.mcap"


def _sqlite(request: pytest.FixtureRequest, tmp_path: Path) -> CatalogStore:
    return Catalog(tmp_path)


def _postgres(request: pytest.FixtureRequest, tmp_path: Path) -> CatalogStore:
    from cloud.catalog_pg import PgCatalog

    name = "c_" + re.sub(r"[^a-z0-9]", "_", request.node.name.lower())[:50]
    return PgCatalog(new_database(shared_postgres(request), name))


BACKENDS: dict[str, Callable[[pytest.FixtureRequest, Path], CatalogStore]] = {
    "sqlite": _sqlite, "postgres": _postgres}


@pytest.fixture(params=sorted(BACKENDS))
def catalog(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[CatalogStore]:
    c = BACKENDS[request.param](request, tmp_path)
    yield c
    c.close()


def test_a_vehicle_seen_online_then_offline(catalog):
    assert not catalog.vehicle_known("car1") and catalog.vehicles() == []
    catalog.vehicle_seen("car1", online=True, peer="10.0.0.5:4000", software="sungate 1",
                         boot_id="b1")
    [v] = catalog.vehicles()
    assert v["id"] == "car1" and v["online"] is True and catalog.vehicle_known("car1")
    assert (v["peer"], v["software"], v["boot_id"], v["receiver"]) == (
        "10.0.0.5:4000", "sungate 1", "b1", "")
    assert v["first_seen_ns"] == v["last_seen_ns"] > 0
    assert (v["segments"], v["bytes"], v["complete_segments"]) == (0, 0, 0)
    catalog.vehicle_seen("car1", online=False)  # an end names no peer: the old ones stay
    [w] = catalog.vehicles()
    assert w["online"] is False and (w["peer"], w["software"], w["boot_id"]) == (
        "10.0.0.5:4000", "sungate 1", "b1")
    assert w["first_seen_ns"] == v["first_seen_ns"] and w["last_seen_ns"] >= v["last_seen_ns"]
    catalog.vehicle_touched("car1")
    assert catalog.vehicles()[0]["last_seen_ns"] >= w["last_seen_ns"]


def test_vehicles_are_ordered_by_id_bytewise(catalog):
    for v in ("car_b", "Car-a", "car-a", "car2"):
        catalog.vehicle_seen(v, online=True)
    assert [v["id"] for v in catalog.vehicles()] == sorted(["car_b", "Car-a", "car-a", "car2"])


def test_all_offline_everyone_or_one_receivers_cars(catalog):
    catalog.vehicle_seen("car1", online=True, receiver="rx-a")
    catalog.vehicle_seen("car2", online=True, receiver="rx-b")
    catalog.vehicle_seen("car3", online=True)
    assert {v["id"]: v["receiver"] for v in catalog.vehicles()} == {
        "car1": "rx-a", "car2": "rx-b", "car3": ""}
    catalog.all_offline("rx-a")  # rx-a restarts: the cars of rx-b stay online
    assert {v["id"]: v["online"] for v in catalog.vehicles()} == {
        "car1": False, "car2": True, "car3": True}
    catalog.all_offline()
    assert not any(v["online"] for v in catalog.vehicles())


def test_an_end_noted_by_a_receiver_that_lost_the_car_changes_nothing(catalog):
    catalog.vehicle_seen("car1", online=True, receiver="rx-a")
    catalog.vehicle_seen("car1", online=True, receiver="rx-b")  # the car moved on
    catalog.vehicle_seen("car1", online=False, receiver="rx-a")  # rx-a's late goodbye
    [v] = catalog.vehicles()
    assert v["online"] is True and v["receiver"] == "rx-b"
    catalog.vehicle_seen("car1", online=False, receiver="rx-b")
    [v] = catalog.vehicles()
    assert v["online"] is False and v["receiver"] == "rx-b"  # the last holder stays named
    catalog.all_offline("rx-a")
    catalog.vehicle_seen("car1", online=True, receiver="rx-a")
    catalog.vehicle_seen("car1", online=False)  # one receiver, no names: always counts
    assert catalog.vehicles()[0]["online"] is False


def test_segments_shipping_caught_up_complete(catalog):
    catalog.vehicle_seen("car1", online=True)
    catalog.segment_update("car1", SEG1, 100, offered=300)
    catalog.segment_update("car1", SEG2, 50)
    by = {s["segment"]: s for s in catalog.segments("car1")}
    assert by[SEG1]["state"] == "shipping" and by[SEG2]["state"] == "shipping"
    assert (by[SEG1]["session"], by[SEG1]["length"], by[SEG1]["offered"]) == ("s1", 100, 300)
    catalog.segment_update("car1", SEG1, 300, offered=200)  # offered never goes back
    by = {s["segment"]: s for s in catalog.segments("car1")}
    assert (by[SEG1]["offered"], by[SEG1]["state"]) == (300, "caught_up")
    catalog.segment_complete("car1", SEG1, 300, "ab" * 32)
    [s1, s2] = catalog.segments("car1")
    assert (s1["segment"], s2["segment"]) == (SEG1, SEG2)
    assert s1["complete"] is True and s1["state"] == "complete" and s1["sha256"] == "ab" * 32
    assert s2["complete"] is False and s2["sha256"] is None and s2["last_seen_ns"] > 0
    assert catalog.complete_segments("car1") == {SEG1}
    assert catalog.complete_lengths("car1") == {SEG1: 300}
    [v] = catalog.vehicles()
    assert (v["segments"], v["bytes"], v["complete_segments"]) == (2, 350, 1)
    catalog.segment_update("car1", SEG1, 300)  # the same length: still complete
    assert catalog.complete_segments("car1") == {SEG1}
    catalog.segment_update("car1", SEG1, 120)  # the copy lost bytes: complete no more
    assert catalog.complete_segments("car1") == set() and catalog.complete_lengths("car1") == {}
    assert catalog.segments("ghost") == [] and catalog.complete_segments("ghost") == set()


def test_commands_queue_deliver_answer(catalog):
    a = catalog.queue_command("c-1-a", "car1", "ping", {"n": 1})
    b = catalog.queue_command("c-2-b", "car1", "show_prompt", {"text": "box"}, expires_ns=0)
    catalog.queue_command("c-3-c", "car2", "ping", {})
    assert (a.vehicle, a.kind, a.args, a.sent_count, a.answered_ns, a.ok) == (
        "car1", "ping", {"n": 1}, 0, None, None)
    assert [c.id for c in catalog.pending_commands("car1")] == ["c-1-a", "c-2-b"]
    catalog.command_sent("c-1-a")
    catalog.command_sent("c-1-a")
    assert catalog.command("c-1-a").sent_count == 2
    assert catalog.command_answered("car2", "c-1-a", True, {}) is False  # not its vehicle
    assert catalog.command_answered("car1", "c-1-a", True, {"pong": 1}) is True
    assert catalog.command_answered("car1", "c-1-a", False, {"late": 1}) is False  # first only
    got = catalog.command("c-1-a")
    assert (got.ok, got.result) == (True, {"pong": 1}) and got.answered_ns >= got.created_ns
    assert catalog.command_answered("car1", "c-none", True, {}) is False
    assert catalog.command("c-none") is None
    assert [c.id for c in catalog.pending_commands("car1")] == ["c-2-b"]
    assert [c.id for c in catalog.commands("car1")] == ["c-1-a", "c-2-b"]
    assert catalog.commands("car1")[1] == b
    assert got.to_obj()["result"] == {"pong": 1}


def test_expired_commands_are_not_pending(catalog):
    catalog.queue_command("c-1-a", "car1", "ping", {}, expires_ns=1_000)
    catalog.queue_command("c-2-b", "car1", "ping", {}, expires_ns=0)
    assert [c.id for c in catalog.pending_commands("car1", now_ns=999)] == ["c-1-a", "c-2-b"]
    assert [c.id for c in catalog.pending_commands("car1", now_ns=1_000)] == ["c-2-b"]
    assert len(catalog.commands("car1")) == 2


def test_queue_in_validates_then_queues(catalog):
    cmd = commands.queue_in(catalog, "car1", "set_config", {"key": "twin.x", "value": 2},
                            expires_in_s=60)
    assert abs(cmd.expires_ns - cmd.created_ns - 60 * 10**9) < 10**9
    assert catalog.pending_commands("car1") == [cmd]
    with pytest.raises(ConfigError, match="unknown command kind"):
        commands.queue_in(catalog, "car1", "reboot", {})
    with pytest.raises(ConfigError, match="vehicle id"):
        commands.queue_in(catalog, "../etc", "ping", {})
    assert catalog.commands("car1") == [cmd]


def test_threads_share_one_catalog(catalog):
    errors: list[BaseException] = []

    def work(i: int) -> None:
        try:
            for k in range(20):
                catalog.segment_update(f"car{i}", f"s1/seg-{k:06d}.mcap", k, offered=k)
                catalog.vehicle_seen(f"car{i}", online=k % 2 == 0, receiver=f"rx{i}")
                catalog.queue_command(f"c-{i}-{k}", f"car{i}", "ping", {})
                catalog.vehicles()
        except BaseException as exc:  # reported below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert [(v["id"], v["segments"]) for v in catalog.vehicles()] == [
        (f"car{i}", 20) for i in range(4)]
    assert all(len(catalog.commands(f"car{i}")) == 20 for i in range(4))


def test_an_old_sqlite_catalog_gets_the_receiver_column(tmp_path: Path):
    old = sqlite3.connect(tmp_path / CATALOG_NAME)
    old.executescript("""
        CREATE TABLE vehicles (id TEXT PRIMARY KEY, first_seen_ns INTEGER,
            last_seen_ns INTEGER, online INTEGER NOT NULL DEFAULT 0, peer TEXT,
            software TEXT, boot_id TEXT);
        INSERT INTO vehicles VALUES ('car1', 1, 2, 1, 'p', 's', 'b');""")
    old.close()
    catalog = Catalog(tmp_path)
    try:
        [v] = catalog.vehicles()
        assert (v["id"], v["online"], v["receiver"], v["peer"]) == ("car1", True, "", "p")
        catalog.vehicle_seen("car1", online=True, receiver="rx-a")
        assert catalog.vehicles()[0]["receiver"] == "rx-a"
    finally:
        catalog.close()
    again = Catalog(tmp_path)  # opening it again is a no-op
    assert again.vehicles()[0]["receiver"] == "rx-a"
    again.close()


def test_queue_into_the_data_directory_validates_before_it_opens(tmp_path: Path):
    with pytest.raises(ConfigError):
        commands.queue(tmp_path / "d", "car1", "ping", [1])
    assert not (tmp_path / "d").exists()
    cmd = commands.queue(tmp_path / "d", "car1", "ping", {})
    catalog = Catalog(tmp_path / "d")
    assert catalog.pending_commands("car1") == [cmd]
    catalog.close()
