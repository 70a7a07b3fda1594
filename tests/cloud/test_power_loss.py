"""Power loss in the cloud: the receiver never acks a byte that a power cut can take away.

A model of the disk records, through ``os.fsync``, what is durable: per file the length
its last fsync covered, per directory the names its last fsync covered. "Cutting power"
freezes that record at a random moment (from then on the old receiver can send nothing:
it is dead), restores the cloud's data folder to it (files truncated to their synced
length, files and directories whose entry was never synced removed, the SQLite catalog
replaced by a copy taken at an earlier moment, as WAL with synchronous=NORMAL may lose
its last commits), and starts a new receiver on the same folder and port. Every ACK,
WELCOME length and SEALED the old receiver sent before the cut must still be backed by
the restored files; after the drive and a drain the cloud is byte-identical to the car.
"""

from __future__ import annotations

import contextlib
import os
import random
import shutil
import sqlite3
import stat
import threading
import time
from pathlib import Path

import pytest

from cloud.catalog import CATALOG_NAME
from cloud.receiver import Receiver, ReceiverThread
from cloud.storage import VehicleStore
from gateway.mcaplog.retention import is_confirmed
from gateway.uplink import protocol as p
from tests.cloud.conftest import VEHICLE, FakeLog, assert_identical, receiver_config, sha


class PowerModel:
    """What survives a power cut under ``root``, learnt from ``os.fsync`` calls."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.lock = threading.Lock()
        self.frozen = False
        self.files: dict[str, int] = {}  # path -> length covered by its last fsync
        self.entries: dict[str, set[str]] = {}  # directory -> names its last fsync covered
        self.acked: dict[str, int] = {}  # segment key -> the most the cloud ever claimed
        self.sealed: set[str] = set()  # keys answered SEALED ok
        self.messages = 0

    def fsync(self, real, fd: int) -> None:
        real(fd)  # a failed fsync makes nothing durable
        try:
            path = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            return
        if not path.startswith(str(self.root)):
            return
        st = os.fstat(fd)
        with self.lock:
            if self.frozen:
                return
            if stat.S_ISDIR(st.st_mode):
                self.entries[path] = set(os.listdir(path))
            else:
                self.files[path] = st.st_size

    def sent(self, msg: p.Message) -> None:
        """Called before the receiver hands ``msg`` to a car; refuses once power is cut."""
        with self.lock:
            if self.frozen:
                raise ConnectionResetError("power is cut: this receiver is dead")
            self.messages += 1
            if isinstance(msg, p.Ack):
                self.acked[msg.segment] = max(self.acked.get(msg.segment, 0), msg.durable)
            elif isinstance(msg, p.Welcome):
                for key, n in msg.segments.items():
                    self.acked[key] = max(self.acked.get(key, 0), n)
            elif isinstance(msg, p.Sealed) and msg.ok:
                self.sealed.add(msg.segment)

    def cut(self) -> None:
        with self.lock:
            self.frozen = True

    def _survives(self, path: Path) -> bool:
        """Its entry, and every directory's entry above it, were synced."""
        while path != self.root:
            if path.name not in self.entries.get(str(path.parent), set()):
                return False
            path = path.parent
        return True

    def restore(self) -> dict[str, int]:
        """Make the disk what the power cut left; the surviving segment lengths."""
        lengths: dict[str, int] = {}
        vehicle_dir = self.root / VEHICLE
        for seg in sorted(vehicle_dir.glob("*/seg-*.mcap")) if vehicle_dir.is_dir() else []:
            if self._survives(seg):
                n = self.files.get(str(seg), 0)
                os.truncate(seg, n)
                lengths[f"{seg.parent.name}/{seg.name}"] = n
            else:
                seg.unlink()
        for d in sorted(vehicle_dir.glob("*"), reverse=True) if vehicle_dir.is_dir() else []:
            if d.is_dir() and not self._survives(d):
                shutil.rmtree(d)
        if vehicle_dir.is_dir() and not self._survives(vehicle_dir):
            shutil.rmtree(vehicle_dir)
        with self.lock:
            self.files = {k: v for k, v in self.files.items() if Path(k).exists()}
            self.frozen = False
        return lengths


class CatalogSnapshots:
    """Copies of the catalog taken now and then (each a state a power cut may leave)."""

    def __init__(self, root: Path, tmp: Path) -> None:
        self.root, self.tmp = root, tmp
        self.copies: list[Path] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> CatalogSnapshots:
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(0.15):
            self.take()

    def take(self) -> None:
        src_path = self.root / CATALOG_NAME
        if not src_path.exists():
            return
        dst_path = self.tmp / f"catalog-{len(self.copies)}.sqlite3"
        with contextlib.closing(sqlite3.connect(src_path, timeout=10)) as src, \
                contextlib.closing(sqlite3.connect(dst_path)) as dst:
            src.backup(dst)
        self.copies.append(dst_path)

    def restore(self, rng: random.Random) -> None:
        for suffix in ("", "-wal", "-shm"):
            with contextlib.suppress(FileNotFoundError):
                (self.root / (CATALOG_NAME + suffix)).unlink()
        if self.copies:  # any earlier committed state: the last commits were lost
            pick = self.copies[rng.randrange(max(0, len(self.copies) - 4), len(self.copies))]
            shutil.copy(pick, self.root / CATALOG_NAME)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)


@pytest.fixture
def power(cloud_dir, monkeypatch):
    cloud_dir.mkdir(parents=True, exist_ok=True)
    model = PowerModel(cloud_dir)
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: model.fsync(real_fsync, fd))
    real_send = Receiver._send

    async def send(self, conn, msg):
        model.sent(msg)
        await real_send(self, conn, msg)

    monkeypatch.setattr(Receiver, "_send", send)
    return model


def _drive(log: FakeLog, rng: random.Random, segments: int, stop: threading.Event) -> None:
    for _ in range(segments):
        seg = log.new_segment()
        for _ in range(rng.randint(2, 5)):
            log.grow(seg, rng.randint(1, 200_000))
            time.sleep(rng.uniform(0.01, 0.08))
            if stop.is_set():
                return
        log.seal(seg)


@pytest.mark.parametrize("seed", [1, 2])
def test_power_cuts_never_lose_an_acked_byte(power, clients, car_dir, cloud_dir, tmp_path,
                                             seed):
    rng = random.Random(seed)
    snaps = CatalogSnapshots(cloud_dir, tmp_path).start()
    rt = ReceiverThread(receiver_config(cloud_dir)).start()
    port = rt.port
    log = FakeLog(car_dir, seed=seed)
    client = clients.start(port, car_dir, log, window_bytes=256 << 10)
    stop = threading.Event()
    driver = threading.Thread(target=_drive, args=(log, random.Random(seed), 8, stop))
    driver.start()
    cuts = 0
    try:
        while cuts < 4:
            time.sleep(rng.uniform(0.1, 0.6))
            power.cut()
            rt.stop()
            snaps.stop()
            lengths = power.restore()
            snaps.restore(rng)
            for key, n in power.acked.items():  # nothing acked is missing
                assert lengths.get(key, 0) >= n, f"{key}: acked {n} B, {lengths.get(key)} " \
                                                 "B survived the power cut"
            for key in power.sealed:
                car = car_dir / VEHICLE / key
                assert lengths.get(key) == car.stat().st_size, f"{key} sealed, then lost"
            cuts += 1
            snaps = CatalogSnapshots(cloud_dir, tmp_path / f"s{cuts}")
            (tmp_path / f"s{cuts}").mkdir()
            snaps.start()
            rt = ReceiverThread(receiver_config(cloud_dir, port=port)).start()
        driver.join(60)
        assert client.drain(40), client.status()
        assert power.messages > 0
        assert assert_identical(car_dir, cloud_dir) == 8
        for st in log.states():
            assert is_confirmed(st.path)
            assert sha(cloud_dir / VEHICLE / st.path.parent.name / st.path.name) == \
                sha(st.path)
    finally:
        stop.set()
        driver.join(10)
        snaps.stop()
        rt.stop()


def test_failed_fsync_is_never_acked_and_the_file_is_cut_back(clients, car_dir, cloud_dir,
                                                              monkeypatch):
    """fsyncgate: the write whose fsync failed is truncated away, the car resends it."""
    real_fsync = os.fsync
    failures = []

    def flaky_fsync(fd: int) -> None:
        path = os.readlink(f"/proc/self/fd/{fd}")
        if path.endswith(".mcap") and str(cloud_dir) in path and not failures and \
                os.fstat(fd).st_size > 100_000:
            failures.append((os.fstat(fd).st_size, list(acks)))
            raise OSError(5, "Input/output error (injected)")
        real_fsync(fd)

    acks: list[int] = []
    cut_back: list[int] = []
    real_undo = VehicleStore._undo

    def undo(self, key, fd, synced, exc):
        real_undo(self, key, fd, synced, exc)
        cut_back.append(os.fstat(fd).st_size)

    monkeypatch.setattr(VehicleStore, "_undo", undo)
    monkeypatch.setattr(os, "fsync", flaky_fsync)
    rt = ReceiverThread(receiver_config(cloud_dir)).start()
    try:
        real_send = Receiver._send

        async def send(self, conn, msg):
            if isinstance(msg, p.Ack):
                acks.append(msg.durable)
            await real_send(self, conn, msg)

        monkeypatch.setattr(Receiver, "_send", send)
        log = FakeLog(car_dir)
        client = clients.start(rt.port, car_dir, log, window_bytes=64 << 10)
        seg = log.new_segment()
        for _ in range(4):
            log.grow(seg, 60_000)
        log.seal(seg)
        assert client.drain(20), client.status()
        assert failures and cut_back, "no fsync failed"
        failed_len, acks_then = failures[0]
        assert max(acks_then) < failed_len  # the failed write was not acked...
        assert cut_back[0] == max(acks_then)  # ...and was cut back to the synced length
        assert any("storage failed" in r for r in rt.receiver.rejections)
        assert assert_identical(car_dir, cloud_dir) == 1
    finally:
        rt.stop()


def test_bytes_a_killed_receiver_left_unsynced_are_synced_before_welcome(power, clients,
                                                                         car_dir, cloud_dir):
    """A receiver killed between write and fsync leaves bytes in the page cache; the next
    one must not report them in WELCOME (an ack, to the car) before they are durable."""
    rt = ReceiverThread(receiver_config(cloud_dir)).start()
    port = rt.port
    log = FakeLog(car_dir)
    client = clients.start(port, car_dir, log)
    seg = log.new_segment()
    log.grow(seg, 100_000)
    key = f"{seg.parent.name}/{seg.name}"
    cloud = cloud_dir / VEHICLE / key
    assert _wait(lambda: power.acked.get(key) == 100_000)
    client.stop()
    rt.stop()
    log.client = None
    log.grow(seg, 50_000)
    with open(cloud, "ab") as f:  # what the killed receiver wrote, never fsynced
        f.write(seg.read_bytes()[100_000:])
    rt = ReceiverThread(receiver_config(cloud_dir, port=port)).start()
    try:
        clients.start(port, car_dir, log)
        assert _wait(lambda: power.acked.get(key) == 150_000)  # WELCOME said 150 000
        power.cut()
        lengths = power.restore()
        assert lengths[key] >= 150_000, "WELCOME acked bytes a power cut took away"
    finally:
        rt.stop()


def _wait(pred, timeout_s: float = 10.0) -> bool:
    from tests.polling import wait_for

    return wait_for(pred, timeout_s)
