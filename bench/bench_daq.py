"""The DAQ path: stream codec → volts → sensor chain → timing → records.

Prints figures; not a pass/fail test.
- offline: pre-encoded 16-channel blocks (the emulated board's own bytes) replayed in
  4 KiB reads through the real DaqDriver (its codec, volts scaling, ChannelMap, timeline
  and RecordBuilder): CPU seconds per second of data, and the same with the records'
  JSON encoding (what the logger adds), at 1 kHz and up the rate ladder;
- memory: peak traced allocation while processing 10 s of 16 ch × 1 kHz, and peak RSS;
- live: the emulated board on a pty and the gateway's driver on the stream backend in
  one process, a few seconds per rate, up the ladder until scans are lost.
"""

from __future__ import annotations

import platform
import resource
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

from drivers.daq.api import (
    BackendOptions,
    Block,
    DaqBackend,
    DeviceInfo,
    ScanConfig,
    ScanStart,
    ScanStatus,
    limits_arrays,
    volts_from_counts,
)
from drivers.daq.config import DaqConfig
from drivers.daq.driver import DaqDriver
from drivers.daq.sensors import reference_channels
from drivers.daq.stream_protocol import DataBlock, StreamDecoder
from firmware_mocks.faults import FaultSchedule
from firmware_mocks.pty_link import PtyPort
from firmware_mocks.trajectory import TrackTrajectory
from firmware_mocks.usb2000 import BoardSettings, PlantSource, Usb2000Board, Usb2000Emulator
from gateway.core.clock import Clock
from gateway.core.record import dumps_data

READ = 4096


def board_bytes(rate_hz: float, seconds: float) -> bytes:
    """``seconds`` of the emulated board's data frames at ``rate_hz`` (reference map)."""
    cmap = reference_channels()
    board = Usb2000Board(BoardSettings(), PlantSource(TrackTrajectory(), cmap), seed=1)
    for line in ("AISCAN:STOP", f"AISCAN:RATE={rate_hz}", "AISCAN:START"):
        board.handle(line, 0.0)
    board.take_output()
    out = []
    t = 0.0
    while t < seconds:
        t += 0.01  # the emulator's own loop is faster still; 10 ms keeps its FIFO small
        board.acquire(t)
        out += board.take_output()
    return b"".join(out)


class ReplayBackend(DaqBackend):
    """Replays captured bytes through the stream codec, one 4 KiB read per call."""

    name = "replay"

    def __init__(self, data: bytes, rate_hz: float) -> None:
        self.data = data
        self.rate_hz = rate_hz
        self.pos = 0
        self.decoder = StreamDecoder()
        self.low = self.lsb = np.zeros(0)

    @classmethod
    def from_options(cls, options: BackendOptions) -> ReplayBackend:
        raise NotImplementedError

    def open(self) -> DeviceInfo:
        return DeviceInfo(self.name, "replay", "0")

    def start(self, scan: ScanConfig) -> ScanStart:
        self.low, self.lsb = limits_arrays(scan.channels)
        return ScanStart(self.rate_hz, scan.rate_hz, 1, scan.scans_per_block(self.rate_hz))

    def read(self, timeout_s: float) -> list[Block]:
        chunk = self.data[self.pos:self.pos + READ]
        self.pos += READ
        return [Block(f.first_scan, volts_from_counts(f.counts, self.low, self.lsb), f.counts,
                      f.run) for f in self.decoder.feed(chunk) if isinstance(f, DataBlock)]

    def stop(self) -> None:
        pass

    def status(self) -> ScanStatus:
        return ScanStatus(True, True)

    def close(self) -> None:
        pass


def offline(rate_hz: float, seconds: float, *, encode_json: bool) -> tuple[float, int]:
    """(CPU s per data s, records) for ``seconds`` of data at ``rate_hz``."""
    data = board_bytes(rate_hz, seconds)
    clock = Clock()
    n = [0]

    def publish(rec) -> None:
        n[0] += 1
        if encode_json:
            dumps_data(rec.data)

    drv = DaqDriver(DaqConfig(rate_hz=rate_hz, stall_s=1e9), reference_channels(), publish,
                    clock, backend=ReplayBackend(data, rate_hz))
    drv.connect()
    c0 = time.process_time()
    reads = len(data) // READ + 1
    for _ in range(reads):
        drv.poll_once()
    cpu = time.process_time() - c0
    assert drv.health()["drops"] == 0 and drv.health()["errors"] == 0
    return cpu / seconds, n[0]


def peak_memory(rate_hz: float, seconds: float) -> float:
    """Peak traced MiB while processing (the driver holds no history: it should be flat)."""
    data = board_bytes(rate_hz, seconds)
    drv = DaqDriver(DaqConfig(rate_hz=rate_hz, stall_s=1e9), reference_channels(),
                    lambda r: None, Clock(), backend=ReplayBackend(data, rate_hz))
    drv.connect()
    tracemalloc.start()
    for _ in range(len(data) // READ + 1):
        drv.poll_once()
    _cur, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak / 2**20


def live(rate_hz: float, seconds: float) -> dict:
    """The emulator on a pty and the real driver on the stream backend, in one process."""
    with tempfile.TemporaryDirectory() as tmp:
        clock = Clock()
        emu = Usb2000Emulator(TrackTrajectory(), clock, PtyPort(Path(tmp) / "daq"),
                              settings=BoardSettings(fifo_scans=max(4096, int(rate_hz))),
                              faults=FaultSchedule(), seed=2)
        emu.start()
        scans = [0]

        def publish(rec) -> None:
            if rec.topic == "/daq/volts":
                scans[0] += len(rec.data["volts"])

        drv = DaqDriver(DaqConfig(port=str(Path(tmp) / "daq"), rate_hz=rate_hz),
                        reference_channels(), publish, clock)
        c0 = time.process_time()
        drv.start()
        time.sleep(seconds)
        drv.stop()
        cpu = time.process_time() - c0
        emu.stop()
        h = drv.health()
        return {"scans": scans[0], "expected": rate_hz * seconds, "drops": h["drops"],
                "errors": h["errors_by_kind"], "overruns": emu.overruns,
                "cpu_per_s": cpu / seconds}


def main() -> None:
    print(f"machine: {platform.machine()} {platform.processor() or ''} "
          f"python {platform.python_version()} numpy {np.__version__}")
    cpu, n = offline(1000.0, 30.0, encode_json=False)
    print(f"16 ch x 1 kHz, codec -> volts -> sensors -> records: {cpu * 100:.2f} % of one "
          f"core ({cpu:.4f} CPU s per data s; {n / 30:.0f} records/s)")
    cpu_j, _ = offline(1000.0, 30.0, encode_json=True)
    print(f"  with JSON encoding of every record (the logger's share): {cpu_j * 100:.2f} %")
    print(f"peak traced memory, 10 s of 16 ch x 1 kHz: {peak_memory(1000.0, 10.0):.2f} MiB")
    print("offline ladder (CPU s per data s; < 1 keeps up on one core):")
    best = 0.0
    for rate in (1000, 2000, 5000, 10_000, 20_000, 40_000, 62_500):
        cpu, _ = offline(float(rate), 5.0, encode_json=False)
        cpu_j, _ = offline(float(rate), 5.0, encode_json=True)
        print(f"  16 ch x {rate / 1000:5.1f} kHz: {cpu:.3f} (with JSON {cpu_j:.3f})")
        if cpu_j < 1.0:
            best = rate
    print(f"  highest ladder rate sustained offline with JSON: 16 ch x {best / 1000:g} kHz")
    print("live (emulator + driver in one process on a pty, 4 s each):")
    sustained = 0.0
    for rate in (1000, 5000, 10_000, 20_000, 40_000, 62_500):
        r = live(float(rate), 4.0)
        ok = r["drops"] == 0 and not r["errors"] and r["overruns"] == 0 and \
            r["scans"] >= 0.9 * r["expected"]
        print(f"  16 ch x {rate / 1000:5.1f} kHz: {r['scans']} of ~{r['expected']:.0f} scans, "
              f"drops {r['drops']}, errors {r['errors']}, overruns {r['overruns']}, process "
              f"CPU {r['cpu_per_s'] * 100:.0f} % -> {'ok' if ok else 'LOST DATA'}")
        if not ok:
            break
        sustained = rate
    print(f"  highest live rate without drops: 16 ch x {sustained / 1000:g} kHz"
          + (" (the emulated board's 1 MS/s limit)" if sustained == 62_500 else ""))
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak RSS of this process: {rss:.0f} MiB (holds the pre-encoded streams)")


if __name__ == "__main__":
    main()
