"""MCAP logger: throughput, CPU at the reference car's full load, and the crash-loss window.

Prints figures; not a pass/fail test.
- write/read: 100 000 reference-car records through McapSink (zstd, fsync per flush).
- full load: a synthetic mix at the reference car's rates (WTGAHRS1 10 cycles/s, NMEA
  5 epochs/s, DAQ 16 ch × 200 scans/s as 10 blocks/s plus engineering topics, WS22 CAN
  ~120 frames/s raw + decoded, health) written for 60 s of data: CPU s per data s.
- crash loss: `sungate run --mock` SIGKILLed at random moments, restarted (which seals
  the torn segment), and the time between the kill and the last logged record measured.
"""

from __future__ import annotations

import platform
import random
import resource
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from drivers import wtgahrs1 as wit
from firmware_mocks.trajectory import TrackTrajectory
from firmware_mocks.wtgahrs1 import Wtgahrs1Device
from gateway.core.clock import Clock
from gateway.core.record import Record
from gateway.mcaplog.reader import iter_messages
from gateway.mcaplog.sink import McapSink

T0 = 1_800_000_000_000_000_000


def wit_records(n_cycles: int) -> list[Record]:
    """Reference-car IMU/GPS records, 10 per cycle, stamped 0.1 s apart."""
    plant, dev = TrackTrajectory(), Wtgahrs1Device()
    out: list[Record] = []
    for k in range(n_cycles):
        recs, _ = wit.decode_capture(dev.cycle_bytes(plant.kinematics(k / 10)))
        t = T0 + k * 100_000_000
        out += [Record(r.topic, t, r.data, t) for r in recs]
    return out


def full_load(seconds: int) -> list[Record]:
    """One data-second of every reference-car device, ``seconds`` times, in time order."""
    imu = wit_records(10)
    out: list[Record] = []
    for s in range(seconds):
        base = T0 + s * 1_000_000_000
        for i, r in enumerate(imu):
            out.append(Record(r.topic, base + i * 10_000_000, r.data))
        for k in range(5 * 4):  # NMEA: fix, velocity, status, time at 5 Hz
            out.append(Record("/gps/velocity", base + k * 50_000_000,
                              {"speed_m_s": 11.1, "course_deg": 93.2}))
        for b in range(10):  # DAQ: 20-scan blocks of 16 channels
            volts = [[round(0.1 * c + 0.001 * j, 6) for c in range(16)] for j in range(20)]
            t = base + b * 100_000_000
            out.append(Record("/daq/volts", t, {"first_index": (s * 10 + b) * 20,
                                                "rate_hz": 200.0, "channels": list(range(16)),
                                                "volts": volts}))
            out.append(Record("/power/bus", t, {"voltage_v": 95.4, "current_a": 18.6,
                                                "power_w": 1774.4}))
            out.append(Record("/power/pv", t, {"current_a": 6.8, "power_w": 650.0}))
            out.append(Record("/env/light", t, {"lux": 96000.0, "irradiance_w_m2": 800.0}))
        for f in range(120):  # WS22 broadcasts, raw and decoded
            t = base + f * 8_000_000
            out.append(Record("/can/raw", t, {"id": 0x403, "extended": False, "dlc": 8,
                                              "data_hex": "00009644cdcc7441", "channel": "can0"}))
            out.append(Record("/motor/VelocityMeasurement", t,
                              {"MotorVelocity": 1200.0, "VehicleVelocity": 15.3}))
        out.append(Record("/gateway/health", base, {"devices": {}, "bus": {}, "logger": {}}))
    return out


def write(records: list[Record], tmp: Path, name: str) -> tuple[float, float, int]:
    """(wall s, CPU s, bytes) to log ``records`` through a fresh sink."""
    sink = McapSink(tmp, "bench", name, clock=Clock(), flush_interval_s=1.0)
    sink.start()
    c0, t0 = time.process_time(), time.perf_counter()
    for i, r in enumerate(records):
        sink.handle(r)
        if i % 200 == 0:
            sink.tick()
    sink.stop()
    size = sum(p.stat().st_size for p in sink.segments)
    return time.perf_counter() - t0, time.process_time() - c0, size


def crash_loss(trials: int, seed: int = 5) -> list[float]:
    """Seconds of data lost per SIGKILL of a real gateway process."""
    rng = random.Random(seed)
    losses = []
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp)
        cmd = [sys.executable, "-m", "gateway.cli", "run", "--mock", "--data", str(data),
               "--vehicle", "bench"]
        for _ in range(trials):
            before = set(data.glob("*/*/seg-*.mcap"))
            p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            while not set(data.glob("*/*/seg-*.mcap")) - before:
                time.sleep(0.05)
            time.sleep(rng.uniform(1.5, 4.0))
            seg = next(iter(set(data.glob("*/*/seg-*.mcap")) - before))
            kill_ns = time.time_ns()
            p.send_signal(signal.SIGKILL)
            p.wait()
            subprocess.run([*cmd[:3], "log", "recover", str(seg)], capture_output=True,
                           check=True)
            last = max(m.log_time_ns for m in iter_messages(seg))
            losses.append((kill_ns - last) / 1e9)
    return losses


def main() -> None:
    print(f"machine: {platform.machine()} python {platform.python_version()}")
    with tempfile.TemporaryDirectory() as tmp:
        recs = wit_records(10_000)
        wall, cpu, size = write(recs, Path(tmp), "wit")
        print(f"write:  {len(recs) / wall / 1e3:7.1f} k records/s, "
              f"{size / wall / 1e6:.2f} MB/s on disk ({size / len(recs):.0f} B/record, zstd, "
              f"fsync each 1 s flush); CPU {cpu:.2f} s for {len(recs)} records")
        t0 = time.perf_counter()
        n = sum(1 for p in Path(tmp).glob("bench/wit/*.mcap") for _ in iter_messages(p))
        print(f"read:   {n / (time.perf_counter() - t0) / 1e3:7.1f} k records/s")
        load = full_load(60)
        wall, cpu, size = write(load, Path(tmp), "full")
        print(f"full reference load: {len(load) / 60:.0f} records/s of data; 60 s of it "
              f"logged in {wall:.2f} s wall, {cpu:.2f} s CPU → {cpu / 60 * 100:.2f} % of one "
              f"core; {size / 60 / 1e3:.1f} kB/s on disk")
    losses = crash_loss(5)
    print(f"crash loss (5 SIGKILLs of `sungate run --mock`, flush interval 1 s): "
          f"max {max(losses):.2f} s, mean {sum(losses) / len(losses):.2f} s")
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak RSS of this process: {rss:.0f} MiB (holds the record lists)")


if __name__ == "__main__":
    main()
