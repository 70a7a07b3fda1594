"""Decoding exactly once: at any cut of a growing segment, across restarts of the decoder,
a killed worker process, and a rebuild from the MCAP copies (``cloud reindex``)."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cloud.decode_worker import Decoder, Job, JobResult, take_lock
from cloud.decoded_sqlite import SqliteStore
from cloud.indexer import Indexer
from cloud.reindex import reindex
from gateway.core.errors import ConfigError
from gateway.mcaplog.reader import iter_messages
from tests.cloud.service import SESSION, VEHICLE, drive_records, write_drive

KEY = f"{SESSION}/seg-000001.mcap"


@pytest.fixture(scope="module")
def segment(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    """A sealed segment of a 30 s drive (30 one-second chunks), as bytes."""
    (path,) = write_drive(tmp_path_factory.mktemp("car"), drive_records(30.0))
    return path.read_bytes()


def place(data_dir: Path, data: bytes) -> Path:
    path = data_dir / VEHICLE / KEY
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return path


def stored_power(store: SqliteStore) -> list[tuple[int, float]]:
    s = store.series(VEHICLE, "/power/bus", "power_w", max_points=100_000)
    return list(zip(s.t_ns, s.values, strict=True))


def mcap_power(path: Path) -> list[tuple[int, float]]:
    return [(m.publish_time_ns, m.data["power_w"]) for m in iter_messages(path)
            if m.topic == "/power/bus"]


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(cuts=st.lists(st.tuples(st.floats(0, 1), st.booleans()), max_size=12))
def test_any_cuts_and_restarts_store_every_record_once(tmp_path_factory, segment, cuts):
    data_dir = tmp_path_factory.mktemp("cloud")
    path = place(data_dir, segment)
    decoder = Decoder(data_dir, None)
    try:
        for frac, restart in sorted(cuts):
            if restart:  # a new process: only the store's progress carries over
                decoder.close()
                decoder = Decoder(data_dir, None)
            decoder.run(Job(VEHICLE, KEY, int(frac * len(segment))))
        result = decoder.run(Job(VEHICLE, KEY, len(segment)))
        assert result.done
        assert stored_power(decoder.store) == mcap_power(path)
        total = sum(1 for _ in iter_messages(path))
        assert decoder.store.progress(VEHICLE, KEY).records == total
        assert decoder.run(Job(VEHICLE, KEY, len(segment))).records == 0  # done stays done
    finally:
        decoder.close()


def test_a_killed_worker_is_replaced_and_resumes(tmp_path, segment):
    path = place(tmp_path, segment)
    results: list[JobResult] = []

    async def main() -> None:
        ix = Indexer(tmp_path, None, results.append)
        try:
            step = len(segment) // 10
            ix.notify(VEHICLE, KEY, step)
            while not results:
                await asyncio.sleep(0.02)
            os.kill(results[0].worker_pid, signal.SIGKILL)
            for n in range(2, 11):
                ix.notify(VEHICLE, KEY, min(len(segment), n * step + (n == 10) * len(segment)))
                await asyncio.sleep(0.05)
            for _ in range(400):
                if ix.idle and results[-1].done:
                    break
                await asyncio.sleep(0.05)
        finally:
            await ix.stop()
        assert ix.restarts >= 1 and results[-1].done
        assert len({r.worker_pid for r in results}) == 2

    asyncio.run(main())
    store = SqliteStore(tmp_path)
    try:
        assert stored_power(store) == mcap_power(path)
        assert sum(r.records for r in results) == sum(1 for _ in iter_messages(path))
    finally:
        store.close()


def test_reindex_rebuilds_the_same_store(tmp_path, segment):
    path = place(tmp_path, segment)
    decoder = Decoder(tmp_path, None)
    decoder.run(Job(VEHICLE, KEY, len(segment)))
    before = stored_power(decoder.store)
    latest = decoder.store.latest(VEHICLE)
    decoder.close()
    report = reindex(tmp_path, None)
    assert report.segments == 1 and report.records == sum(1 for _ in iter_messages(path))
    store = SqliteStore(tmp_path)
    try:
        assert stored_power(store) == before and store.latest(VEHICLE) == latest
    finally:
        store.close()


def test_reindex_refuses_while_a_decoder_holds_the_directory(tmp_path, segment):
    place(tmp_path, segment)
    lock = take_lock(tmp_path)
    try:
        with pytest.raises(ConfigError, match="a receiver is decoding"):
            reindex(tmp_path, None)
    finally:
        lock.close()
    with pytest.raises(ConfigError, match="no such directory"):
        reindex(tmp_path / "nope", None)


def test_cloud_reindex_command(tmp_path, segment):
    place(tmp_path, segment)
    res = subprocess.run([sys.executable, "-m", "gateway.cli", "cloud", "reindex", "--data",
                          str(tmp_path)], capture_output=True, text=True, timeout=60,
                         check=False)
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["segments"] == 1
    res = subprocess.run([sys.executable, "-m", "gateway.cli", "cloud", "reindex", "--data",
                          str(tmp_path / "nope")], capture_output=True, text=True,
                         timeout=60, check=False)
    assert res.returncode == 2 and "no such directory" in res.stderr


def test_a_garbled_segment_stops_its_decoding_not_the_others(tmp_path, segment):
    place(tmp_path, b"not an mcap file at all" * 10)
    other = f"{SESSION}/seg-000002.mcap"
    (tmp_path / VEHICLE / other).write_bytes(segment)
    decoder = Decoder(tmp_path, None)
    try:
        bad = decoder.run(Job(VEHICLE, KEY, 230))
        assert bad.error and bad.records == 0
        assert decoder.store.progress(VEHICLE, KEY).error == bad.error
        good = decoder.run(Job(VEHICLE, other, len(segment)))
        assert good.done and good.records > 0
    finally:
        decoder.close()


def test_several_workers_share_the_vehicles_and_the_store(tmp_path, segment):
    vehicles = [f"car{i}" for i in range(5)]
    for v in vehicles:
        path = tmp_path / v / KEY
        path.parent.mkdir(parents=True)
        path.write_bytes(segment)
    results: list[JobResult] = []

    async def main() -> None:
        ix = Indexer(tmp_path, None, results.append, workers=3)
        try:
            for step in range(1, 5):
                for v in vehicles:
                    ix.notify(v, KEY, len(segment) * step // 4)
                await asyncio.sleep(0.05)
            for _ in range(600):
                if ix.idle:
                    break
                await asyncio.sleep(0.05)
            assert ix.idle
        finally:
            await ix.stop()

    asyncio.run(main())
    by_vehicle: dict[str, set[int]] = {}
    for r in results:
        by_vehicle.setdefault(r.vehicle, set()).add(r.worker_pid)
    assert all(len(pids) == 1 for pids in by_vehicle.values())  # a vehicle stays in one
    assert len({p for pids in by_vehicle.values() for p in pids}) > 1  # spread over several
    store = SqliteStore(tmp_path)
    try:
        want = mcap_power(tmp_path / "car0" / KEY)
        for v in vehicles:
            s = store.series(v, "/power/bus", "power_w", max_points=100_000)
            assert list(zip(s.t_ns, s.values, strict=True)) == want
    finally:
        store.close()


def test_a_second_receiver_on_the_same_directory_is_refused(tmp_path, monkeypatch):
    import cloud.receiver as receiver_module
    from cloud.receiver import Receiver, ReceiverConfig

    monkeypatch.setattr(receiver_module, "LOCK_WAIT_S", 0.2)

    async def main() -> None:
        first = Receiver(ReceiverConfig(tmp_path))
        await first.start()
        try:
            second = Receiver(ReceiverConfig(tmp_path))
            with pytest.raises(ConfigError, match="another receiver decodes"):
                await second.start()
            await second.stop()
        finally:
            await first.stop()
        again = Receiver(ReceiverConfig(tmp_path))  # the lock went with the first
        await again.start()
        await again.stop()

    asyncio.run(main())
