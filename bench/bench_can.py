"""CAN throughput: decode (frames → records) and decode + log (→ MCAP) on one core, and
the CPU cost of the live driver at 2000 frames/s (the stress car's CAN load).

Prints figures; not a pass/fail test. Frames are the WaveSculptor22 emulator's own
broadcasts of the built-in trajectory, so the benchmark runs without shared/ data.
The live figures run the real driver (its receive and supervisor threads, the gateway
Bus and the MCAP sink thread, as ``sungate run`` wires them) at 2000 frames/s:

* ``virtual``: a sender thread in this process paces the frames onto a python-can
  ``virtual`` bus; its own CPU time (``time.thread_time``) is subtracted from the
  process's (``getrusage``). The sender still competes for the GIL, which inflates it.
* ``slcan``: a child process writes the LAWICEL lines an slcan USB adapter would send
  into a pty, which :class:`drivers.slcan_bus.SlcanBus` reads; the figure is the whole
  gateway process's CPU time over wall time, nothing subtracted. The adapter stamps its
  lines (``Z1``, as SlcanBus asks) unless the mode says it has no timestamps.

Each live figure also gives the gateway threads' CPU alone (the sum over this process's
threads from ``/proc/self/task``, the sender's excluded) and lists it per thread.
"""

from __future__ import annotations

import gc
import os
import platform
import pty
import resource
import subprocess
import sys
import tempfile
import threading
import time
import tty
from collections.abc import Callable
from pathlib import Path

import can

from drivers import lawicel
from drivers.can_config import CanConfig
from drivers.can_dbc import IdMap, MotorDecoder, SignalMap
from drivers.can_frame import CanFrame, to_message
from drivers.motor_can import MotorCanDriver
from firmware_mocks.trajectory import TrackTrajectory
from firmware_mocks.wavesculptor22 import Ws22Device
from gateway.core.bus import Bus
from gateway.core.clock import Clock
from gateway.core.record import Record
from gateway.mcaplog.sink import McapSink

sys.path.insert(0, str(Path(__file__).resolve().parent))  # bench/'s own helpers
from thread_cpu import thread_cpu_s

TARGET_FPS = 2000
BURST_S = 0.002  # frames go out in ~4-frame bursts, as from a USB adapter


def ws22_frames(n: int) -> list[CanFrame]:
    """``n`` broadcast frames of the emulated WS22 (47 frames per simulated second)."""
    dev = Ws22Device(require_drive=False)
    plant = TrackTrajectory()
    out: list[CanFrame] = []
    t = 0.0
    while len(out) < n:
        out += dev.due(t, plant)
        t += 0.2
    return out[:n]


def decoder() -> MotorDecoder:
    dev = Ws22Device()
    return MotorDecoder(dev.db, id_map=IdMap(((0x400, 0x400), (0x500, 0x500))),
                        signal_map=SignalMap.build("wavesculptor22", dev.db, {}), channel="can0")


def bench_decode(frames: list[CanFrame]) -> tuple[float, int]:
    """Best-of-3 frames/s of MotorDecoder alone; records per run."""
    best, n_rec = float("inf"), 0
    for _ in range(3):
        dec = decoder()
        t0 = time.process_time()
        n_rec = sum(len(dec.decode(f, 1, 1)) for f in frames)
        best = min(best, time.process_time() - t0)
    return len(frames) / best, n_rec


def bench_decode_log(frames: list[CanFrame], tmp: Path, *, batch_frames: int = 0
                     ) -> tuple[float, float, int]:
    """frames/s through decode + McapSink in one thread; CPU s; bytes written.

    ``batch_frames`` 0: ``handle`` per record; N: ``handle_many`` per N frames' records,
    as the Bus hands them to the sink thread.
    """
    dec = decoder()
    sink = McapSink(tmp, "bench", f"can-{batch_frames}-{time.monotonic_ns()}", clock=Clock(),
                    flush_interval_s=1.0)
    sink.start()
    c0, w0 = time.process_time(), time.perf_counter()
    t_ns = time.time_ns()
    pending: list[Record] = []
    for i, f in enumerate(frames):
        records = dec.decode(f, t_ns + i * 500_000, t_ns + i * 500_000)
        if batch_frames:
            pending += records
            if i % batch_frames == batch_frames - 1:
                sink.handle_many(pending)
                pending = []
        else:
            for rec in records:
                sink.handle(rec)
        if i % 200 == 0:
            sink.tick()
    sink.handle_many(pending)
    sink.stop()
    cpu = time.process_time() - c0
    wall = time.perf_counter() - w0
    size = sum(p.stat().st_size for p in sink.segments)
    return len(frames) / wall, cpu, size


def _cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def _thread_share(before: dict[str, float], after: dict[str, float], wall: float
                  ) -> dict[str, float]:
    """% of one core per thread between two :func:`thread_cpu_s` snapshots."""
    shares = {name: 100.0 * (cpu - before.get(name, 0.0)) / wall for name, cpu in after.items()}
    return {_short(n): v for n, v in sorted(shares.items(), key=lambda kv: -kv[1]) if v > 0}


def _gateway_share(threads: dict[str, float]) -> float:
    """% of one core of the gateway's threads: all but the bench's own (main, sender)."""
    return sum(v for n, v in threads.items() if n not in ("MainThread (bench)", "sender"))


def _short(name: str) -> str:
    return "MainThread (bench)" if name == "MainThread" else name


def bench_live(frames: list[CanFrame], seconds: float, tmp: Path, *,
               rx_linger_s: float | None = None) -> dict[str, object]:
    """The real driver at TARGET_FPS on a virtual bus: CPU share of one core
    (``rx_linger_s``: the driver's setting; None: its default)."""
    channel = f"bench-can-{os.getpid()}"
    clock = Clock()
    bus = Bus()
    sink = McapSink(tmp, "bench", "live", clock=clock, flush_interval_s=1.0)
    bus.add_sink(sink)
    bus.start()
    driver = MotorCanDriver(CanConfig(interface="virtual", channel=channel,
                                        rx_linger_s=rx_linger_s), bus.publish, clock)
    driver.start()
    sender = can.Bus(interface="virtual", channel=channel)
    msgs = [to_message(f) for f in frames]
    sender_cpu = [0.0]
    sent = [0]

    def send() -> None:
        c0 = time.thread_time()
        period = 1.0 / TARGET_FPS
        start = time.perf_counter()
        end = start + seconds
        k = 0
        while True:
            now = time.perf_counter()
            if now >= end:
                break
            due = int((now - start) / period)
            while k < due:
                sender.send(msgs[k % len(msgs)])
                k += 1
            time.sleep(BURST_S)
        sent[0] = k
        sender_cpu[0] = time.thread_time() - c0

    time.sleep(0.5)  # let the driver connect
    threads0 = thread_cpu_s()
    cpu0, wall0 = _cpu_s(), time.perf_counter()
    t = threading.Thread(target=send, name="sender")
    t.start()
    t.join()
    time.sleep(0.3)  # drain
    wall = time.perf_counter() - wall0
    cpu = _cpu_s() - cpu0 - sender_cpu[0]
    threads = _thread_share(threads0, thread_cpu_s(), wall)
    threads.pop("sender", None)
    frames_seen = driver.health()["frames"]
    driver.stop()
    bus.stop()
    sender.shutdown()
    return {"sent": sent[0], "received": frames_seen, "wall_s": wall,
            "cpu_s": cpu, "sender_cpu_s": sender_cpu[0], "threads": threads,
            "core_pct": 100.0 * cpu / wall, "gateway_pct": _gateway_share(threads),
            "records": sink.status().get("messages", 0)}


# The emulated adapter: waits for the host's "O" (open), then for "go" on stdin, then
# writes the lines at the given rate in bursts and reads (discards) what the host sends.
_ADAPTER = r"""
import os, select, sys, time
fd, fps, seconds, burst_s = int(sys.argv[1]), *map(float, sys.argv[2:5])
with open(sys.argv[5], "rb") as f:
    lines = f.read().split(b"\r")[:-1]
seen = b""
while b"O\r" not in seen:
    if select.select([fd], [], [], 10)[0]:
        seen += os.read(fd, 4096)
    else:
        sys.exit("the host never opened the adapter")
sys.stdin.readline()
while select.select([fd], [], [], 0)[0]:
    seen += os.read(fd, 4096)
stamps = seen.rfind(b"Z1\r") > seen.rfind(b"Z0\r")  # Z1 after open? (docs/devices/can.md)
start = time.perf_counter()
k = 0
while (now := time.perf_counter()) < start + seconds:
    due = int((now - start) * fps)
    if due > k:
        tail = b"%04X\r" % (int(time.monotonic() * 1000) % 60000) if stamps else b"\r"
        os.write(fd, b"".join(lines[i % len(lines)] + tail for i in range(k, due)))
        k = due
    while select.select([fd], [], [], 0)[0]:
        os.read(fd, 4096)
    time.sleep(burst_s)
print(k, flush=True)
"""


def bench_live_slcan(frames: list[CanFrame], seconds: float, tmp: Path, *,
                     rx_batch_s: float | None = None, adapter_timestamps: bool = True
                     ) -> dict[str, object]:
    """The real driver at TARGET_FPS behind an slcan adapter emulated by a child process:
    the whole gateway process's CPU share of one core (keywords: SlcanBus's options)."""
    master, slave = pty.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    lines = tmp / "slcan-lines.bin"
    lines.write_bytes(b"".join(lawicel.encode_frame(f) for f in frames[:20_000]))
    child = subprocess.Popen(
        [sys.executable, "-c", _ADAPTER, str(master), str(TARGET_FPS), str(seconds),
         str(BURST_S), str(lines)],
        pass_fds=(master,), stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    clock = Clock()
    bus = Bus()
    sink = McapSink(tmp, "bench", "live-slcan", clock=clock, flush_interval_s=1.0)
    bus.add_sink(sink)
    bus.start()
    settings = CanConfig(interface="slcan", channel=os.ttyname(slave), bitrate=500_000,
                         sleep_after_open_s=0.0, tty_baudrate=115200,
                         adapter_timestamps=adapter_timestamps, rx_batch_s=rx_batch_s)
    driver = MotorCanDriver(settings, bus.publish, clock)
    driver.start()
    try:
        time.sleep(0.5)  # let the driver connect
        threads0 = thread_cpu_s()
        cpu0, wall0 = _cpu_s(), time.perf_counter()
        assert child.stdin is not None and child.stdout is not None
        child.stdin.write("go\n")
        child.stdin.flush()
        sent = int(child.stdout.readline() or 0)
        time.sleep(0.3)  # drain
        wall = time.perf_counter() - wall0
        cpu = _cpu_s() - cpu0
        threads = _thread_share(threads0, thread_cpu_s(), wall)
        frames_seen = driver.health()["frames"]
    finally:
        driver.stop()
        bus.stop()
        child.kill()
        child.wait()
        os.close(master)
        os.close(slave)
    return {"sent": sent, "received": frames_seen, "wall_s": wall, "cpu_s": cpu,
            "threads": threads, "core_pct": 100.0 * cpu / wall,
            "gateway_pct": _gateway_share(threads),
            "records": sink.status().get("messages", 0)}


def _threads_text(threads: object) -> str:
    assert isinstance(threads, dict)
    return ", ".join(f"{name} {pct:.1f}" for name, pct in threads.items())


def _range(values: list[float], fmt: str = ",.0f") -> str:
    lo, hi = min(values), max(values)
    return f"{lo:{fmt}}" if f"{lo:{fmt}}" == f"{hi:{fmt}}" else f"{lo:{fmt}}–{hi:{fmt}}"


def main() -> None:
    runs = int(os.environ.get("SUNGATE_BENCH_RUNS", "3"))
    print(f"machine: {platform.machine()} {platform.processor() or ''} "
          f"python {platform.python_version()} cpus {os.cpu_count()}; {runs} runs each, "
          f"min–max")
    frames = ws22_frames(100_000)
    decoded = [bench_decode(frames) for _ in range(runs)]
    print(f"decode only:            {_range([d[0] for d in decoded])} frames/s  ({len(frames)} "
          f"frames -> {decoded[0][1]} records: /can/raw + /motor/<msg> + /motor/state)")
    with tempfile.TemporaryDirectory() as tmp:
        for label, batch in (("records one by one", 0), ("in Bus batches", 100)):
            logged = [bench_decode_log(frames, Path(tmp), batch_frames=batch)
                      for _ in range(runs)]
            work = [100 * cpu / len(frames) * TARGET_FPS for _, cpu, _ in logged]
            print(f"decode + log, {label + ':':19} {_range([r[0] for r in logged])} frames/s "
                  f"(McapSink zstd, {logged[0][2] / len(frames):.1f} B/frame on disk); that "
                  f"work at {TARGET_FPS} frames/s: {_range(work, '.1f')} % of one core")
        modes: list[tuple[str, Callable[..., dict[str, object]], dict[str, object]]] = [
            ("virtual", bench_live, {}), ("slcan", bench_live_slcan, {}),
            ("slcan, adapter without timestamps", bench_live_slcan,
             {"adapter_timestamps": False}),
            ("slcan, no timestamps, rx_batch_s 0.02", bench_live_slcan,
             {"adapter_timestamps": False, "rx_batch_s": 0.02})]
        live_frames = frames[:20_000]  # sent in a loop; 10 s at 2000 frames/s
        del frames, decoded
        gc.collect()
        gc.freeze()  # the bench's own objects are no gateway's: keep them out of the GC's way
        for name, bench, kwargs in modes:
            lives = [bench(live_frames, 10.0, Path(tmp), **kwargs)
                     for _ in range(max(1, runs - 1))]
            pct = [float(live["core_pct"]) for live in lives]  # type: ignore[arg-type]
            gw = [float(live["gateway_pct"]) for live in lives]  # type: ignore[arg-type]
            last = lives[-1]
            how = ("sender's own CPU subtracted" if name == "virtual" else
                   "whole process; SlcanBus on a pty fed by a child process")
            print(f"live at {TARGET_FPS} frames/s, {name + ':':8} {_range(pct, '.1f')} % of one "
                  f"core ({how}), gateway threads alone {_range(gw, '.1f')} % "
                  f"({last['received']}/{last['sent']} frames received, "
                  f"{last['records']} records logged over {float(last['wall_s']):.1f} s)")
            print(f"  per thread (last run), % of one core: {_threads_text(last['threads'])}")


if __name__ == "__main__":
    main()
