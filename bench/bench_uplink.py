"""Uplink on loopback: catch-up throughput after an outage, and durable-to-acked latency.

Prints figures; not a pass/fail test. The receiver (``cloud.receiver``, fsync before
every ACK) and the client (``gateway.uplink.client``) run in this process on 127.0.0.1,
each on its own event-loop thread. Catch-up: a backlog of sealed segments already on
the car's disk is shipped until the cloud confirms all of it. Latency: a segment grows
by a small durable piece every 50 ms; each piece's time from "durable on the car" to
"acked by the cloud" is recorded. Sensor-to-cloud latency adds the logger's flush
interval (1 s by default) to this figure. Cars per core: 200 simulated reference cars
(a child process, raw protocol) each APPEND 9.5 kB once a second; the receiver's CPU
time over wall time gives its share of a core. ``SUNGATE_BENCH_CARS=0`` skips that part.

Live car (``SUNGATE_BENCH_LIVE_S``, default 60 s of wall time; 0 skips it): ``sungate run
--mock`` (the reference car on every emulated device, 1 s flush, the default uplink:
zstd stream + MCAP chunks recoded) ships to a receiver in this process. Bytes: what the
receiver read off the socket (every frame, all directions' headers from the car: HELLO,
APPEND, SEAL, PING...) against ``sungate log export`` of the same segments (the decoded
records as CSV), and against the segment bytes themselves (what an uncompressed uplink
ships). Sensor-to-cloud latency: for every message in the cloud's copy, the wall time
at which the receiver had fsynced the APPEND that completed its chunk minus the
message's measurement time (MCAP ``publish_time``, same clock: one machine).

``SUNGATE_BENCH_DECODE=0`` runs every receiver here with ``ReceiverConfig(decode=False)``
(no decode worker); the default ``1`` is the service as shipped (every durable APPEND is
handed to the decode worker process, whose CPU is not in the receiver's figures).
"""

from __future__ import annotations

import hashlib
import os
import statistics
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import zstandard

from cloud import storage
from cloud.receiver import ReceiverConfig, ReceiverThread
from gateway.mcaplog.sink import SegmentState
from gateway.uplink.client import UplinkClient, UplinkSettings

VEHICLE = "bench-car"
DECODE = {"0": False, "1": True}[os.environ.get("SUNGATE_BENCH_DECODE", "1")]
SESSION = "20261213T200000Z-beef"


def catch_up(root: Path, total_mb: int = 256, seg_mb: int = 32) -> float:
    """MB/s for shipping ``total_mb`` of backlog until everything is confirmed."""
    session = root / "car" / VEHICLE / SESSION
    session.mkdir(parents=True)
    states: list[SegmentState] = []
    block = os.urandom(1 << 20)
    for i in range(total_mb // seg_mb):
        path = session / f"seg-{i + 1:06d}.mcap"
        with open(path, "wb") as f:
            for _ in range(seg_mb):
                f.write(block)
        states.append(SegmentState(path, i + 1, path.stat().st_size, True,
                                   hashlib.sha256(path.read_bytes()).hexdigest()))
    rt = ReceiverThread(ReceiverConfig(root / "cloud", decode=DECODE)).start()
    client = UplinkClient(UplinkSettings("127.0.0.1", rt.port, window_bytes=16 << 20),
                          root / "car", VEHICLE, live_states=lambda: states,
                          live_session=SESSION)
    t0 = time.perf_counter()
    client.start()
    ok = client.drain(300)
    dt = time.perf_counter() - t0
    client.stop()
    rt.stop()
    assert ok, client.status()
    return total_mb / dt


def catch_up_mcap(root: Path, segment: Path, total_mb: int = 64) -> tuple[float, float]:
    """(MB/s of segment bytes, wire/segment ratio) for a backlog of real MCAP segments
    (copies of ``segment``): the compressed, recoded path, both ends' CPU included."""
    session = root / "car-mcap" / VEHICLE / SESSION
    session.mkdir(parents=True)
    blob = segment.read_bytes()
    digest = hashlib.sha256(blob).hexdigest()
    states = []
    for i in range(max(1, (total_mb << 20) // len(blob))):
        path = session / f"seg-{i + 1:06d}.mcap"
        path.write_bytes(blob)
        states.append(SegmentState(path, i + 1, len(blob), True, digest))
    rt = ReceiverThread(ReceiverConfig(root / "cloud-mcap", decode=DECODE)).start()
    client = UplinkClient(UplinkSettings("127.0.0.1", rt.port, window_bytes=16 << 20),
                          root / "car-mcap", VEHICLE, live_states=lambda: states,
                          live_session=SESSION)
    t0 = time.perf_counter()
    client.start()
    ok = client.drain(600)
    dt = time.perf_counter() - t0
    st = client.status()
    client.stop()
    rt.stop()
    assert ok, st
    total = len(blob) * len(states)
    return total / 1e6 / dt, st["wire_bytes"] / max(1, st["data_bytes"])


def latency(root: Path, pieces: int = 200, piece_bytes: int = 2000) -> list[float]:
    """Seconds from durable on the car to acked by the cloud, per piece."""
    path = root / "lat" / VEHICLE / SESSION / "seg-000001.mcap"
    path.parent.mkdir(parents=True)
    path.write_bytes(b"")
    lock = threading.Lock()
    state = [SegmentState(path, 1, 0, False)]
    rt = ReceiverThread(ReceiverConfig(root / "lat-cloud", decode=DECODE)).start()
    client = UplinkClient(UplinkSettings("127.0.0.1", rt.port), root / "lat", VEHICLE,
                          live_states=lambda: list(state), live_session=SESSION)
    client.start()
    out: list[float] = []
    try:
        while not client.status()["connected"]:
            time.sleep(0.01)
        for _ in range(pieces):
            with open(path, "ab") as f:
                f.write(os.urandom(piece_bytes))
                f.flush()
                os.fsync(f.fileno())
            size = path.stat().st_size
            with lock:
                state[0] = SegmentState(path, 1, size, False)
            t0 = time.perf_counter()
            client.notify()
            while client.status()["acked_bytes"] < size:
                time.sleep(0.0005)
            out.append(time.perf_counter() - t0)
            time.sleep(0.05)
    finally:
        client.stop()
        rt.stop()
    return out


def _chunk_messages(path: Path) -> list[tuple[int, list[int]]]:
    """(end offset of each chunk record, publish times of its messages) of an MCAP file."""
    data = path.read_bytes()
    out: list[tuple[int, list[int]]] = []
    pos = 8
    while pos + 9 <= len(data):
        op, length = struct.unpack_from("<BQ", data, pos)
        body, end = pos + 9, pos + 9 + length
        if op == 0x06:  # chunk: times, size, crc, compression, records
            q = body + 28
            (clen,) = struct.unpack_from("<I", data, q)
            comp = data[q + 4 : q + 4 + clen]
            q += 4 + clen + 8
            raw = zstandard.ZstdDecompressor().decompress(data[q:end]) if comp == b"zstd" \
                else data[q:end]
            times, r = [], 0
            while r + 9 <= len(raw):
                rop, rlen = struct.unpack_from("<BQ", raw, r)
                if rop == 0x05:  # message: channel u16, sequence u32, log_time, publish_time
                    times.append(struct.unpack_from("<Q", raw, r + 9 + 14)[0])
                r += 9 + rlen
            out.append((end, times))
        pos = end
    return out


def live_car(root: Path, seconds: float) -> dict[str, object]:
    """Run ``sungate run --mock`` shipping to a local receiver; bytes and latencies."""
    stored: list[tuple[str, int, int]] = []  # (segment, durable, wall ns after fsync)
    real_append = storage.VehicleStore.append

    def append(self: storage.VehicleStore, key: str, offset: int, data: bytes
               ) -> tuple[int, int]:
        durable, written = real_append(self, key, offset, data)
        stored.append((key, durable, time.time_ns()))
        return durable, written

    storage.VehicleStore.append = append  # type: ignore[method-assign]
    rt = ReceiverThread(ReceiverConfig(root / "live-cloud", decode=DECODE)).start()
    try:
        car = root / "live-car"
        proc = subprocess.run(
            [sys.executable, "-m", "gateway.cli", "run", "--mock", "--duration",
             str(seconds), "--data", str(car), "--cloud", f"127.0.0.1:{rt.port}",
             "--drain-timeout", "60"], capture_output=True, text=True, timeout=seconds + 120)
        assert proc.returncode == 0, proc.stderr[-2000:]
        wire = rt.receiver.wire_bytes_in if rt.receiver else 0
    finally:
        rt.stop()
        storage.VehicleStore.append = real_append  # type: ignore[method-assign]
    segs = sorted(car.glob("*/*/seg-*.mcap"))
    seg_bytes = sum(x.stat().st_size for x in segs)
    csv_dir = root / "live-csv"
    subprocess.run([sys.executable, "-m", "gateway.cli", "log", "export", "-o", str(csv_dir),
                    str(car)], check=True, capture_output=True)
    csv_bytes = sum(x.stat().st_size for x in csv_dir.glob("*.csv"))
    lat: list[float] = []
    for seg in segs:
        key = f"{seg.parent.name}/{seg.name}"
        acks = sorted((d, t) for k, d, t in stored if k == key)
        cloud = root / "live-cloud" / seg.parent.parent.name / key
        for end, times in _chunk_messages(cloud):
            t_ack = next((t for d, t in acks if d >= end), None)
            if t_ack is not None:
                lat += [(t_ack - t) / 1e9 for t in times]
    identical = all(storage._sha256(x) == storage._sha256(
        root / "live-cloud" / x.parent.parent.name / x.parent.name / x.name) for x in segs)
    big = max(segs, key=lambda x: x.stat().st_size)
    key = f"{big.parent.name}/{big.name}"
    acks = sorted((t, d) for k, d, t in stored if k == key)
    boundaries = [((t - acks[0][0]) / 1e9, d) for t, d in acks]
    return {"seconds": seconds, "wire": wire, "segments": seg_bytes, "csv": csv_bytes,
            "latency": sorted(lat), "identical": identical, "segment": big,
            "boundaries": boundaries}


def main() -> None:
    with tempfile.TemporaryDirectory(prefix="sungate-bench-uplink-") as tmp:
        root = Path(tmp)
        print(f"receiver decoding: {'on' if DECODE else 'off'} (SUNGATE_BENCH_DECODE="
              f"{int(DECODE)})")
        mbps = catch_up(root)
        print(f"catch-up after an outage (256 MB backlog, fsync per ACK): {mbps:.0f} MB/s")
        lat = sorted(latency(root))
        p50 = statistics.median(lat) * 1e3
        p99 = lat[int(0.99 * (len(lat) - 1))] * 1e3
        print(f"durable-to-acked latency (2 kB pieces every 50 ms): p50 {p50:.1f} ms, "
              f"p99 {p99:.1f} ms (sensor-to-cloud adds the 1 s flush interval)")
        live_s = float(os.environ.get("SUNGATE_BENCH_LIVE_S", "60"))
        if live_s > 0:
            r = live_car(root, live_s)
            per_h = 3600 / live_s
            wire, segs, csv = (int(r[k]) for k in ("wire", "segments", "csv"))  # type: ignore
            print(f"live reference car, {live_s:g} s (sungate run --mock, 1 s flush): "
                  f"wire {wire / 1e3:.0f} kB ({wire * per_h / 1e6:.1f} MB/h), segments "
                  f"{segs / 1e3:.0f} kB ({segs * per_h / 1e6:.1f} MB/h), CSV export "
                  f"{csv / 1e3:.0f} kB ({csv * per_h / 1e6:.1f} MB/h): wire = "
                  f"{wire / csv * 100:.1f} % of the CSV (uncompressed uplink: "
                  f"{segs / csv * 100:.1f} %); cloud copy identical: {r['identical']}")
            lat = r["latency"]
            assert isinstance(lat, list) and lat
            print(f"sensor-to-cloud latency ({len(lat)} messages, measurement time to "
                  f"fsynced in the cloud): p50 {statistics.median(lat):.3f} s, p99 "
                  f"{lat[int(0.99 * (len(lat) - 1))]:.3f} s, max {lat[-1]:.3f} s")
        if live_s > 0:
            mbps, ratio = catch_up_mcap(root, r["segment"])  # type: ignore[arg-type]
            print(f"catch-up of real MCAP (64 MB backlog of the live car's segment, zstd "
                  f"bulk stream + recoded chunks): {mbps:.0f} MB/s of segment bytes, wire "
                  f"{ratio * 100:.0f} % of them")
        if os.environ.get("SUNGATE_BENCH_CARS", "1") == "0":
            return
        if live_s > 0:  # protocol 2: the live car's own bytes and flush cadence, coded
            frames = coded_frames(r["segment"], r["boundaries"], 10.0,  # type: ignore
                                  10.0)
            steady = [(n, len(f)) for t, n, f in frames if t > 0]
            share, per_core = cars_per_core(root / "cars", seconds=10.0, frames=frames)
            print(f"200 simulated reference cars (protocol 2: the live car's own APPEND "
                  f"ranges after its first 10 s, {len(steady) / 10:.1f} APPEND/s, "
                  f"{sum(n for n, _ in steady) / 10 / 1e3:.1f} kB/s of segment bytes as "
                  f"{sum(w for _, w in steady) / 10 / 1e3:.1f} kB/s compressed "
                  f"APPEND_CODED frames; fsync per ACK): receiver {share * 100:.0f} % of "
                  f"a core -> ~{per_core:.0f} cars per core")
        share, per_core = cars_per_core(root / "cars-plain")
        print(f"200 simulated cars, protocol 1 (9.5 kB/s of random bytes each, one APPEND "
              f"+ fsync per second): receiver {share * 100:.0f} % of a core -> "
              f"~{per_core:.0f} cars per core")


def coded_frames(segment: Path, boundaries: list[tuple[float, int]], skip_s: float,
                 seconds: float) -> list[tuple[float, int, bytes]]:
    """(send time s, data bytes, frame) of a real segment as the client shipped it live.

    ``boundaries`` are (s since start, durable length) of the live run's ACKs: each
    range between two is coded as the client does (MCAP chunks as content, the live
    zstd stream). Ranges of the first ``skip_s`` (start-up: many small flushes) are
    sent at once, the next ``seconds`` on their own schedule. One connection's frames:
    every simulated car sends the same sequence (each has its own zstd stream).
    """
    from gateway.uplink import protocol as p
    from gateway.uplink.coding import McapCoder

    data = segment.read_bytes()
    key = f"{SESSION}/seg-000001.mcap"
    coder, enc = McapCoder(), p.FrameEncoder(p.DEFAULT_LEVEL)
    budget = p.compressed_budget(p.DEFAULT_MAX_FRAME)
    out: list[tuple[float, int, bytes]] = []
    off = 0
    for t, end in boundaries:
        if t > skip_s + seconds:
            break
        while off < end:
            n = min(end - off, McapCoder.literal_capacity(key, budget))
            pieces, n = coder.pieces(key, off, data[off : off + n],
                                     lambda o, k: data[o : o + k], budget)
            out.append((max(0.0, t - skip_s), n,
                        enc.encode(p.AppendCoded(key, off, pieces), compress=True)))
            off += n
    return out


def _cars(port: int, n: int, seconds: float, rate_bytes_s: int, ready: object,
          frames: list[tuple[float, int, bytes]] | None = None, prefix: str = "car") -> None:
    """Child process: ``n`` simulated cars (``<prefix><i>``). With ``frames`` (protocol 2)
    each sends that frame sequence on its schedule; else one APPEND of a second's random
    data per second."""
    import asyncio
    import random

    from gateway.uplink import protocol as p

    async def car(i: int) -> None:
        for _ in range(200):  # the receiver starts after this process (forked first)
            try:
                reader, writer = await asyncio.open_connection("127.0.0.1", port)
                break
            except OSError:
                await asyncio.sleep(0.05)
        else:
            raise RuntimeError(f"car{i}: no receiver on port {port}")
        key = f"{SESSION}/seg-000001.mcap"
        offer = (p.SegmentOffer(key, 0),)
        hello = p.Hello(f"{prefix}{i}", None, segments=offer, compression=("zstd",),
                        recode=p.RECODE_RECIPE) if frames else p.Hello(f"{prefix}{i}", None,
                                                                        segments=offer)
        writer.write(p.encode(hello))
        await writer.drain()
        dec = p.FrameDecoder()
        (welcome,) = dec.feed(await reader.read(65536))
        assert not frames or (isinstance(welcome, p.Welcome) and welcome.recode), welcome
        await asyncio.sleep(random.random())
        start = time.monotonic()
        if frames:
            steady: float | None = None  # the steady schedule starts after the burst
            for t, _n, frame in frames:
                if t > 0:  # the start-up burst (t == 0) goes at once, as a backlog does
                    if steady is None:
                        steady = time.monotonic() + random.random()
                    await asyncio.sleep(max(0.0, steady + t - time.monotonic()))
                writer.write(frame)
                await writer.drain()
                await reader.read(65536)  # the ACK (and maybe a PING)
        else:
            offset = 0
            blob = os.urandom(rate_bytes_s)
            while time.monotonic() < start + seconds:
                writer.write(p.encode(p.Append(key, offset, blob)))
                offset += len(blob)
                await writer.drain()
                await reader.read(65536)
                await asyncio.sleep(1.0)
        writer.close()

    async def main() -> None:
        await asyncio.gather(*(car(i) for i in range(n)))

    ready.wait(30)  # type: ignore[attr-defined]
    asyncio.run(main())


def cars_per_core(root: Path, n: int = 200, seconds: float = 10.0,
                  rate_bytes_s: int = 9500,
                  frames: list[tuple[float, int, bytes]] | None = None
                  ) -> tuple[float, float]:
    """Receiver CPU share with ``n`` simulated cars; cars per core."""
    import multiprocessing as mp
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ctx = mp.get_context("fork")  # forked before this receiver's threads start
    ready = ctx.Event()
    proc = ctx.Process(target=_cars, args=(port, n, seconds, rate_bytes_s, ready, frames))
    proc.start()
    rt = ReceiverThread(ReceiverConfig(root / "many", port=port, decode=DECODE)).start()
    ready.set()
    time.sleep(1.5)  # connections up
    if frames:  # measure the steady state only: after every car's start-up burst
        burst = n * sum(b for t, b, _ in frames if t == 0)
        end = time.monotonic() + 60
        while rt.receiver and rt.receiver.data_bytes_in < burst and time.monotonic() < end:
            time.sleep(0.05)
        time.sleep(1.5)
        c0, t0 = time.process_time(), time.perf_counter()
        time.sleep(seconds - 3)
        cpu, wall = time.process_time() - c0, time.perf_counter() - t0
        proc.join(seconds + 60)
    else:
        c0, t0 = time.process_time(), time.perf_counter()
        proc.join(seconds + 60)
        cpu, wall = time.process_time() - c0, time.perf_counter() - t0
    rt.stop()
    assert proc.exitcode == 0, f"simulated cars failed (exit {proc.exitcode})"
    stored = len(list((root / "many").glob("car*/*/seg-*.mcap")))
    assert stored == n, f"only {stored} of {n} cars stored data"
    share = cpu / wall
    return share, n / share if share else float("inf")


if __name__ == "__main__":
    main()
