"""Fixtures for the uplink tests: a receiver on loopback, a fake growing log, clients."""

from __future__ import annotations

import hashlib
import os
import random
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from cloud.receiver import ReceiverConfig, ReceiverThread
from gateway.mcaplog.sink import SegmentState
from gateway.runtime.commands import CommandHandler
from gateway.uplink.client import UplinkClient, UplinkSettings

VEHICLE = "car1"
TOKEN = "s3cret"
SESSION = "20261213T201500Z-ab12"


class FakeLog:
    """Stands in for McapSink: segments that grow (durable bytes) and get sealed."""

    def __init__(self, data_dir: Path, session: str = SESSION, seed: int = 1) -> None:
        self.dir = data_dir / VEHICLE / session
        self.dir.mkdir(parents=True, exist_ok=True)
        self.session = session
        self.rng = random.Random(seed)
        self._states: dict[Path, SegmentState] = {}
        self._lock = threading.Lock()
        self.index = 0
        self.client: UplinkClient | None = None

    def new_segment(self) -> Path:
        self.index += 1
        path = self.dir / f"seg-{self.index:06d}.mcap"
        path.write_bytes(b"")
        self._set(SegmentState(path, self.index, 0, False))
        return path

    def grow(self, path: Path, n: int) -> None:
        with open(path, "ab") as f:
            f.write(self.rng.randbytes(n))
            f.flush()
            os.fsync(f.fileno())
        self._set(SegmentState(path, self._states[path].index, path.stat().st_size, False))

    def seal(self, path: Path) -> None:
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
        self._set(SegmentState(path, self._states[path].index, path.stat().st_size, True,
                               digest))

    def states(self) -> list[SegmentState]:
        with self._lock:
            return list(self._states.values())

    def _set(self, st: SegmentState) -> None:
        with self._lock:
            self._states[st.path] = st
        if self.client is not None:
            self.client.notify(st)


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def assert_identical(car: Path, cloud: Path) -> int:
    """Every segment under car/VEHICLE is byte-identical under cloud/VEHICLE; count."""
    n = 0
    for seg in sorted((car / VEHICLE).glob("*/seg-*.mcap")):
        other = cloud / VEHICLE / seg.parent.name / seg.name
        assert other.exists(), f"{other} missing in the cloud"
        assert sha(other) == sha(seg), f"{seg.name} differs"
        n += 1
    return n


@pytest.fixture
def cloud_dir(tmp_path: Path) -> Path:
    return tmp_path / "cloud"


@pytest.fixture
def car_dir(tmp_path: Path) -> Path:
    return tmp_path / "car"


def receiver_config(cloud_dir: Path, **kw) -> ReceiverConfig:
    base = dict(tokens={VEHICLE: TOKEN, "car2": "other"}, heartbeat_s=1.0,
                handshake_timeout_s=1.0, command_poll_s=0.05, command_resend_s=0.5)
    base.update(kw)
    return ReceiverConfig(cloud_dir, **base)


@pytest.fixture
def receiver(cloud_dir: Path) -> Iterator[ReceiverThread]:
    rt = ReceiverThread(receiver_config(cloud_dir)).start()
    try:
        yield rt
    finally:
        rt.stop()


def settings(port: int, **kw) -> UplinkSettings:
    base = dict(token=TOKEN, heartbeat_s=1.0, backoff_initial_s=0.05, backoff_cap_s=0.3,
                connect_timeout_s=2.0)
    base.update(kw)
    return UplinkSettings("127.0.0.1", port, **base)


class Clients:
    """Clients started by a test, stopped at teardown."""

    def __init__(self) -> None:
        self.all: list[UplinkClient] = []

    def start(self, port: int, car_dir: Path, log: FakeLog | None = None,
              **kw) -> UplinkClient:
        extra = {k: kw.pop(k) for k in list(kw) if k in ("publish", "live_session")}
        c = UplinkClient(settings(port, **kw), car_dir, VEHICLE,
                         live_states=log.states if log else list,
                         live_session=extra.get("live_session",
                                                log.session if log else None))
        c.on_command = CommandHandler(car_dir / VEHICLE, uplink=c,
                                      publish=extra.get("publish"))
        if log is not None:
            log.client = c
        c.start()
        self.all.append(c)
        return c

    def stop_all(self) -> None:
        for c in self.all:
            c.stop()


@pytest.fixture
def clients() -> Iterator[Clients]:
    cs = Clients()
    try:
        yield cs
    finally:
        cs.stop_all()
