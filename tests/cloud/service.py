"""Helpers for the cloud service tests: a drive written by the gateway's own sink, placed
in a receiver's data directory as if shipped, and the API over it via aiohttp's test client."""

from __future__ import annotations

import asyncio
import hashlib
import math
import shutil
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, TypeVar

from aiohttp.test_utils import TestClient, TestServer

from cloud.api import Api, ApiSettings
from cloud.auth import RateLimit
from cloud.catalog import Catalog
from cloud.receiver import Receiver, ReceiverConfig
from gateway.core.record import Record
from gateway.mcaplog.sink import McapSink
from tests.fake_time import UTC0, FakeTime

VEHICLE = "car1"
SESSION = "20261213T201500Z-ab12"
T = TypeVar("T")


@dataclass
class Drive:
    """A synthetic drive: its records and where its sealed segments are."""

    records: list[Record]
    segments: list[Path]

    def values(self, topic: str, field: str) -> list[tuple[int, float]]:
        """(t_ns, value) of one numeric field, as the MCAP holds it."""
        return [(r.t_ns, float(r.data[field])) for r in self.records
                if r.topic == topic and field in r.data]


LAP_S = 12.0  # the synthetic car circles a 21 m radius at 11 m/s: a lap every 12 s
CENTRE = (22.5, 114.0)


def circle_fix(seconds: float) -> tuple[float, float]:
    """Where the synthetic car is: on a circle north of CENTRE, starting at its south."""
    r_deg = 21.0 / 111_195.0
    a = 2 * math.pi * seconds / LAP_S
    return (CENTRE[0] + r_deg * (1 - math.cos(a)),
            CENTRE[1] + r_deg * math.sin(a) / math.cos(math.radians(CENTRE[0])))


def drive_records(seconds: float, rate_hz: float = 10.0, t0_ns: int = UTC0) -> list[Record]:
    """Records of a drive: /power/bus at ``rate_hz`` whose power rises over 1500 W and falls
    back (for alerts), /twin/state at 1 Hz, /gateway/health at 1 Hz, a /gps/fix, raw bytes."""
    out: list[Record] = []
    n = int(seconds * rate_hz)
    for i in range(n):
        t = t0_ns + int(i * 1e9 / rate_hz)
        phase = i / max(1, n - 1)
        power = 1000.0 + 1000.0 * math.sin(math.pi * phase)  # 1000 → 2000 → 1000 W
        out.append(Record("/power/bus", t, {"voltage_v": 100.0 + i % 7, "current_a":
                                            power / 100.0, "power_w": power}, t))
        if i % int(rate_hz) == 0:
            s = i // int(rate_hz)
            out.append(Record("/twin/state", t + 1, {"speed_m_s": 11.0, "soc": 0.9 - 0.001 * s,
                                                     "battery_voltage_v": 100.0}, t + 1))
            out.append(Record("/gateway/health", t + 2, {
                "devices": {"daq": {"frames": 10 * s, "errors": 0}},
                "uplink": {"backlog_bytes": 1000 + s}}, t + 2))
            lat, lon = circle_fix(s)
            out.append(Record("/gps/fix", t + 3, {"latitude": lat, "longitude": lon,
                                                  "altitude": 10.0}, t + 3))
            out.append(Record("/raw/daq", t + 4, {"bytes_b64": "AAEC"}, t + 4))
    return out


def write_drive(directory: Path, records: list[Record], *, vehicle: str = VEHICLE,
                session: str = SESSION, segment_max_s: float = 600.0) -> list[Path]:
    """The records as the car's logger writes them (1 s chunks); its segment files."""
    ft = FakeTime(utc0_ns=records[0].t_ns if records else UTC0)
    clock = ft.clock()
    sink = McapSink(directory, vehicle, session, clock=clock, fsync=False,
                    flush_interval_s=1.0, segment_max_s=segment_max_s)
    sink.start()
    for r in records:
        while ft.time_ns() < r.t_ns:
            ft.advance(0.05)
            sink.tick()
        sink.handle(r)
    sink.stop()
    return [s.path for s in sink.segment_states()]


def ship(cloud_dir: Path, car_segments: list[Path], vehicle: str = VEHICLE) -> None:
    """Place sealed segments in the cloud's directory and catalog as a shipped car would."""
    catalog = Catalog(cloud_dir)
    try:
        catalog.vehicle_seen(vehicle, online=False, peer="127.0.0.1:1", software="test")
        for seg in car_segments:
            key = f"{seg.parent.name}/{seg.name}"
            dest = cloud_dir / vehicle / key
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(seg, dest)
            data = dest.read_bytes()
            catalog.segment_complete(vehicle, key, len(data), hashlib.sha256(data).hexdigest())
    finally:
        catalog.close()


def shipped_drive(tmp: Path, seconds: float = 60.0, **kw: Any) -> Drive:
    """A drive written on the 'car' and shipped to ``tmp/cloud``."""
    records = drive_records(seconds, **kw)
    segments = write_drive(tmp / "car", records)
    ship(tmp / "cloud", segments)
    return Drive(records, segments)


async def decoded(rx: Receiver, timeout_s: float = 30.0) -> None:
    """Wait until the receiver's decoder has caught up with every durable byte."""
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    await asyncio.sleep(0.05)
    while not rx.indexer.idle:
        if loop.time() > end:
            raise TimeoutError(f"decoding did not catch up: {rx.health()['decode']}")
        await asyncio.sleep(0.05)


def with_api(cloud_dir: Path, fn: Callable[[TestClient[Any, Any], Receiver], Awaitable[T]],
             settings: ApiSettings | None = None, **cfg: Any) -> T:
    """Start a receiver on ``cloud_dir`` (it decodes what is there), then run ``fn`` with
    an aiohttp test client on its API; everything is stopped after."""
    async def main() -> T:
        rx = Receiver(ReceiverConfig(cloud_dir, **cfg))
        await rx.start()
        try:
            await decoded(rx)
            s = settings or ApiSettings(rate=RateLimit(1e6, 1e6))
            async with TestClient(TestServer(Api(rx, s).app())) as client:
                return await fn(client, rx)
        finally:
            await rx.stop()

    return asyncio.run(main())


def settings_with(tokens: Any, **kw: Any) -> ApiSettings:
    """API settings with tokens and a limit that does not get in the way."""
    return replace(ApiSettings(rate=RateLimit(1e6, 1e6)), tokens=tokens, **kw)
