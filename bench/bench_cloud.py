"""Cloud service: decode cost, decoding on the ingest path, series queries, live latency.

Prints figures; not a pass/fail test. Four parts:

1. Decode cost: ``sungate run --mock --duration S`` (the reference car on every emulated
   device, 1 s flush) records a segment in a temp dir; ``cloud.decode_worker.Decoder`` (the
   built-in alert rules, as ``cloud serve`` runs it) decodes it in this process, one job
   per flush (the durable lengths the receiver hands the worker live) and once as one job
   (catch-up). CPU time per record is this process's CPU time over the jobs (the SQLite
   commits included); the store's size per hour is the SQLite file after decoding (less an
   empty store's) scaled to an hour, against the segment's bytes.
2. 200 simulated reference cars, protocol 2, decoding on and off: the frames of
   ``bench_uplink.coded_frames`` cut from the recorded segment at its flushes (each chunk
   and its message indexes, at the time of the chunk's last message), sent by
   ``bench_uplink._cars`` in a forked child to a ``ReceiverThread`` here. The receiver's
   share is this process's CPU over the steady window; the decode worker's (a process of
   the receiver's forkserver) is read from /proc/<pid>/stat of this process's
   descendants over the same window; then the worker drains its backlog and its records
   per CPU second are given.
3. Series query: an hour of the reference car's topics (at their recorded rates and
   data) committed through ``SqliteStore.commit`` in 1 s batches (as the worker does per
   APPEND), then one hour of a 10 Hz field (``/power/bus`` ``power_w``, 36 000 points)
   bucketed to 1000 points: ``SqliteStore.series`` here, and the full HTTP GET through
   ``sungate cloud serve --http`` (a separate process) over a keep-alive connection.
4. Live latency: ``sungate cloud serve --http`` and ``sungate run --mock --cloud`` as
   processes, N WebSocket clients (aiohttp, tasks in this process) on
   ``/api/v1/live?vehicle=sun-shuttle-3``; for every message ``time.time_ns() - t_ns`` on
   receipt, and, with the car's own MCAP, the latency from the measurement time
   (``publish_time``) of the same record.

Environment: ``SUNGATE_BENCH_RECORD_S`` (recorded car, default 60 s), ``SUNGATE_BENCH_RUNS``
(repeats of the part-1 and part-3 measurements, default 2), ``SUNGATE_BENCH_CARS`` (part 2,
default 200; 0 skips it), ``SUNGATE_BENCH_HOUR_S`` (synthesized store, default 3600 s),
``SUNGATE_BENCH_LIVE_S`` (part 4's car, default 60 s; 0 skips it),
``SUNGATE_BENCH_CLIENTS`` (default 50). Every process and temp dir is cleaned up on
failure too (SIGTERM included).
"""

from __future__ import annotations

import asyncio
import contextlib
import http.client
import json
import math
import multiprocessing as mp
import os
import resource
import selectors
import shutil
import signal
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from array import array
from collections import defaultdict
from collections.abc import Collection, Sequence
from pathlib import Path
from typing import Any

import aiohttp
import orjson

from cloud.alerts import default_alerts
from cloud.catalog import Catalog
from cloud.decode_worker import Decoder, Job
from cloud.decoded_sqlite import STORE_NAME, SqliteStore
from cloud.decoded_store import Decoded, Progress
from cloud.receiver import ReceiverConfig, ReceiverThread
from gateway.mcaplog.reader import SegmentFollower

sys.path.insert(0, str(Path(__file__).resolve().parent))  # bench/'s own helpers
import bench_uplink

VEHICLE = "sun-shuttle-3"
TOPIC, FIELD = "/power/bus", "power_w"  # a 10 Hz field of the reference car
TICK = os.sysconf("SC_CLK_TCK")
CLI = [sys.executable, "-m", "gateway.cli"]


def _env(name: str, default: float) -> float:
    return float(os.environ.get(name, str(default)))


def pct(values: Sequence[float], q: float) -> float:
    """The q-quantile of sorted ``values`` (the index rule bench_uplink uses)."""
    return values[int(q * (len(values) - 1))]


def span(xs: list[float], fmt: str = "{:.0f}") -> str:
    """'a' or 'a–b' over repeated runs."""
    lo, hi = fmt.format(min(xs)), fmt.format(max(xs))
    return lo if lo == hi else f"{lo}–{hi}"


# -- processes ------------------------------------------------------------------------------

class Processes:
    """Everything this bench starts, ended in :meth:`close` whatever happened."""

    def __init__(self) -> None:
        self.popen: list[subprocess.Popen[Any]] = []
        self.forked: list[Any] = []

    def start(self, args: list[str], **kw: Any) -> subprocess.Popen[Any]:
        """A subprocess in its own process group (its children end with it)."""
        p = subprocess.Popen(args, start_new_session=True, **kw)
        self.popen.append(p)
        return p

    @staticmethod
    def end(p: subprocess.Popen[Any], grace_s: float = 15.0) -> None:
        """SIGTERM to the process's group, SIGKILL after ``grace_s``."""
        for sig, wait in ((signal.SIGTERM, grace_s), (signal.SIGKILL, 5.0)):
            if p.poll() is not None:
                break
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, sig)
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(wait)
        with contextlib.suppress(ProcessLookupError):  # what is left of its group
            os.killpg(p.pid, signal.SIGKILL)

    def close(self) -> None:
        for f in self.forked:
            if f.is_alive():
                f.terminate()
                f.join(5)
            if f.is_alive():
                f.kill()
                f.join(5)
        for p in reversed(self.popen):
            self.end(p)
            for stream in (p.stdout, p.stderr):
                if stream is not None:
                    stream.close()


def _read_line(p: subprocess.Popen[Any], timeout_s: float) -> str:
    """The first line on the process's stdout (a pipe), or an error."""
    assert p.stdout is not None
    sel = selectors.DefaultSelector()
    sel.register(p.stdout, selectors.EVENT_READ)
    buf = b""
    end = time.monotonic() + timeout_s
    fd = p.stdout.fileno()
    while b"\n" not in buf:
        left = end - time.monotonic()
        if left <= 0 or p.poll() is not None:
            raise RuntimeError(f"{p.args!r}: no line on stdout (exit {p.poll()})")
        if sel.select(left):
            chunk = os.read(fd, 4096)
            if not chunk:
                raise RuntimeError(f"{p.args!r}: stdout closed (exit {p.wait(5)})")
            buf += chunk
    sel.close()
    return buf.split(b"\n", 1)[0].decode()


def serve(procs: Processes, data: Path, log: Path, *extra: str) -> tuple[subprocess.Popen[Any],
                                                                          int, int]:
    """``sungate cloud serve --http``: (process, uplink port, HTTP port)."""
    p = procs.start([*CLI, "cloud", "serve", "--listen", "127.0.0.1:0", "--data", str(data),
                     "--http", "127.0.0.1:0", *extra], stdout=subprocess.PIPE,
                    stderr=log.open("wb"))
    info = json.loads(_read_line(p, 30))
    return p, int(info["listen"].rsplit(":", 1)[1]), int(info["http"])


# -- CPU of processes -----------------------------------------------------------------------

def _proc_table() -> dict[int, tuple[int, float]]:
    """pid -> (parent pid, CPU s) of every process."""
    out: dict[int, tuple[int, float]] = {}
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        out[int(name)] = (int(fields[1]), (int(fields[11]) + int(fields[12])) / TICK)
    return out


def descendants_cpu(root: int, exclude: Collection[int] = (), min_depth: int = 1
                    ) -> dict[int, float]:
    """CPU s of every live descendant of ``root`` at least ``min_depth`` below it (the
    subtrees of ``exclude`` left out)."""
    table = _proc_table()
    kids: dict[int, list[int]] = defaultdict(list)
    for pid, (ppid, _) in table.items():
        kids[ppid].append(pid)
    out: dict[int, float] = {}
    todo = [(k, 1) for k in kids[root]]
    while todo:
        pid, depth = todo.pop()
        if pid in exclude:
            continue
        if depth >= min_depth:
            out[pid] = table[pid][1]
        todo += [(k, depth + 1) for k in kids[pid]]
    return out


def _own_cpu(pid: int) -> float:
    """CPU s of one live process."""
    return _proc_table().get(pid, (0, 0.0))[1]


def _children_cpu() -> float:
    """CPU s of this process's reaped children (and theirs)."""
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def cpu_delta(before: dict[int, float], after: dict[int, float]) -> float:
    """CPU s spent between two readings by the processes alive at the second."""
    return sum(c - before.get(pid, 0.0) for pid, c in after.items())


# -- the recorded reference car -------------------------------------------------------------

def record_car(procs: Processes, root: Path, seconds: float) -> Path:
    """``sungate run --mock --duration S``: its (first) segment."""
    car = root / "car"
    p = procs.start([*CLI, "run", "--mock", "--duration", str(seconds), "--data", str(car)],
                    stdout=subprocess.DEVNULL, stderr=(root / "car.log").open("wb"))
    rc = p.wait(seconds + 120)
    assert rc == 0, (root / "car.log").read_text()[-2000:]
    segs = sorted(car.glob("*/*/seg-*.mcap"))
    assert segs, "the car wrote no segment"
    return segs[0]


def flushes(segment: Path) -> list[tuple[int, int]]:
    """(log time ns of the chunk's last message, durable length after that flush): each
    chunk with the message indexes after it; the last one runs to the file's end."""
    data = segment.read_bytes()
    chunks: list[tuple[int, int]] = []  # (offset, message_end_time)
    pos = 8
    while pos + 9 <= len(data):
        op, length = struct.unpack_from("<BQ", data, pos)
        if op == 0x06:
            chunks.append((pos, struct.unpack_from("<Q", data, pos + 9 + 8)[0]))
        pos += 9 + length
    return [(t, chunks[i + 1][0] if i + 1 < len(chunks) else len(data))
            for i, (_, t) in enumerate(chunks)]


def place(segment: Path, data_dir: Path) -> str:
    """Copy the segment into a receiver's layout; its key (SESSION/seg-N.mcap)."""
    key = f"{segment.parent.name}/{segment.name}"
    dst = data_dir / VEHICLE / key
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(segment, dst)
    return key


def store_bytes(data_dir: Path) -> int:
    """The decoded store's files (closed: the WAL is checkpointed into the database)."""
    return sum(f.stat().st_size for f in data_dir.glob(STORE_NAME + "*"))


# -- part 1: decode cost --------------------------------------------------------------------

def decode_once(root: Path, segment: Path, lengths: list[int], live: bool
                ) -> dict[str, float]:
    """One Decoder over ``lengths`` (one job each); CPU, records, store size."""
    d = Path(tempfile.mkdtemp(prefix="dec-", dir=root))
    key = place(segment, d)
    dec = Decoder(d, default_alerts())
    commit_cpu = 0.0
    real_commit = dec.store.commit

    def commit(*a: Any, **kw: Any) -> None:
        nonlocal commit_cpu
        c = time.process_time()
        real_commit(*a, **kw)
        commit_cpu += time.process_time() - c

    dec.store.commit = commit  # type: ignore[method-assign]
    records = 0
    c0, w0 = time.process_time(), time.perf_counter()
    for n in lengths:
        r = dec.run(Job(VEHICLE, key, n, live))
        assert r.error is None, r.error
        records += r.records
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    assert r.done, "the segment was not decoded to its footer"
    dec.close()
    out = {"records": records, "cpu": cpu, "wall": wall, "commit": commit_cpu,
           "store": store_bytes(d)}
    shutil.rmtree(d)
    return out


def empty_store_bytes(root: Path) -> int:
    d = Path(tempfile.mkdtemp(prefix="empty-", dir=root))
    SqliteStore(d).close()
    n = store_bytes(d)
    shutil.rmtree(d)
    return n


def part_decode(root: Path, segment: Path, seconds: float, runs: int) -> None:
    marks = flushes(segment)
    lengths = [n for _, n in marks]
    seg_bytes = segment.stat().st_size
    empty = empty_store_bytes(root)
    print(f"1. recorded reference car: {seconds:g} s, {seg_bytes / 1e3:.0f} kB of MCAP in "
          f"{len(marks)} flushes (empty store {empty / 1e3:.0f} kB)")
    for label, jobs, live in (("one job per flush, no live client", lengths, False),
                              ("one job per flush, a live client (JSON per record)",
                               lengths, True),
                              ("one job for the whole segment (catch-up)", lengths[-1:],
                               False)):
        rs = [decode_once(root, segment, jobs, live) for _ in range(runs)]
        n = rs[0]["records"]
        rate = [r["records"] / r["cpu"] for r in rs]
        us = [r["cpu"] / r["records"] * 1e6 for r in rs]
        share = [r["commit"] / r["cpu"] * 100 for r in rs]
        print(f"   decode worker, {label}: {n:.0f} records, {span(rate)} records/s per core "
              f"({span(us, '{:.1f}')} µs CPU per record; SQLite commit "
              f"{span(share)} % of it; wall {span([r['wall'] for r in rs], '{:.2f}')} s); "
              f"reference car {n / seconds:.0f} records/s = "
              f"{span([r['cpu'] / seconds * 100 for r in rs], '{:.2f}')} % of a core")
        if live is False and len(jobs) > 1:
            per_h = 3600 / seconds
            size = [(r["store"] - empty) * per_h / 1e6 for r in rs]
            print(f"   store per hour of the reference car: {span(size, '{:.1f}')} MB of "
                  f"SQLite vs {seg_bytes * per_h / 1e6:.1f} MB of MCAP "
                  f"({span([s / (seg_bytes * per_h / 1e6) * 100 for s in size])} %)")


# -- part 2: 200 cars, decoding on and off ----------------------------------------------------

def cars_run(root: Path, procs: Processes, frames: list[tuple[float, int, bytes]], n: int,
             decode: bool, seconds: float = 10.0) -> dict[str, float]:
    """bench_uplink.cars_per_core's protocol-2 run, plus the decode worker's CPU."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ctx = mp.get_context("fork")  # forked before this receiver's threads start
    ready = ctx.Event()
    cars = ctx.Process(target=bench_uplink._cars,
                       args=(port, n, seconds, 0, ready, frames))
    procs.forked.append(cars)
    cars.start()
    data = root / f"many-{'on' if decode else 'off'}"
    rt = ReceiverThread(ReceiverConfig(data, port=port, decode=decode)).start()
    me = os.getpid()
    try:
        ready.set()
        time.sleep(1.5)
        burst = n * sum(b for t, b, _ in frames if t == 0)
        end = time.monotonic() + 60
        while rt.receiver and rt.receiver.data_bytes_in < burst and time.monotonic() < end:
            time.sleep(0.05)
        time.sleep(1.5)
        ix = rt.receiver.indexer if rt.receiver else None
        assert ix is not None
        r0 = rt.call(lambda: ix.records)
        w0 = descendants_cpu(me, {cars.pid or 0})
        c0, t0 = time.process_time(), time.perf_counter()
        time.sleep(seconds - 3)
        cpu, wall = time.process_time() - c0, time.perf_counter() - t0
        w1 = descendants_cpu(me, {cars.pid or 0})
        r1 = rt.call(lambda: ix.records)
        cars.join(seconds + 60)
        assert cars.exitcode == 0, f"simulated cars failed (exit {cars.exitcode})"
        out = {"share": cpu / wall, "worker_share": cpu_delta(w0, w1) / wall,
               "window_records_s": (r1 - r0) / wall}
        if decode:
            out["backlog"] = rt.call(lambda: ix.backlog_bytes)
            t_end = time.perf_counter()
            limit = time.monotonic() + 600
            while not rt.call(lambda: ix.idle and not ix.backlog_bytes):
                assert time.monotonic() < limit, "the decode worker did not drain"
                time.sleep(0.2)
            out["drain_s"] = time.perf_counter() - t_end
            worker = descendants_cpu(me, {cars.pid or 0})
            out["records"] = rt.call(lambda: ix.records)
            out["worker_cpu"] = sum(worker.values())
            out["failures"] = rt.call(lambda: ix.failures)
    finally:
        rt.stop()
    stored = len(list(data.glob("car*/*/seg-*.mcap")))
    assert stored == n, f"only {stored} of {n} cars stored data"
    shutil.rmtree(data, ignore_errors=True)
    return out


def part_cars(root: Path, procs: Processes, segment: Path, n: int) -> None:
    marks = flushes(segment)
    t_first = marks[0][0]
    boundaries = [((t - t_first) / 1e9, end) for t, end in marks]
    frames = bench_uplink.coded_frames(segment, boundaries, 10.0, 10.0)
    steady = [(b, len(f)) for t, b, f in frames if t > 0]
    per_car = steady_records(segment, frames) / 10.0
    print(f"2. {n} simulated reference cars, protocol 2 (the recorded segment's flushes "
          f"after its first 10 s: {len(steady) / 10:.1f} APPEND/s, "
          f"{sum(b for b, _ in steady) / 10 / 1e3:.1f} kB/s of MCAP as "
          f"{sum(w for _, w in steady) / 10 / 1e3:.1f} kB/s APPEND_CODED; "
          f"{per_car:.0f} records/s per car to decode)")
    for decode in (False, True):
        r = cars_run(root, procs, frames, n, decode)
        line = (f"   decoding {'on ' if decode else 'off'}: receiver "
                f"{r['share'] * 100:.0f} % of a core -> ~{n / r['share']:.0f} cars per "
                f"core")
        if decode:
            need = n * per_car
            line += (f"; decode worker {r['worker_share'] * 100:.0f} % of a core in the "
                     f"window, {r['window_records_s']:.0f} records/s decoded of "
                     f"{need:.0f}/s arriving; backlog {r['backlog'] / 1e6:.1f} MB when the "
                     f"cars stopped, drained {r['drain_s']:.0f} s later; the worker over the "
                     f"run: {r['records']:.0f} records in {r['worker_cpu']:.1f} CPU s = "
                     f"{r['records'] / r['worker_cpu']:.0f} records/s per core -> "
                     f"~{r['records'] / r['worker_cpu'] / per_car:.0f} reference cars per "
                     f"worker core; failures {r['failures']:.0f}")
        print(line, flush=True)


def steady_records(segment: Path, frames: list[tuple[float, int, bytes]]) -> int:
    """Records in the steady part of ``frames`` (the bytes after the start-up burst)."""
    burst = sum(b for t, b, _ in frames if t == 0)
    f = SegmentFollower(segment)
    f.read(burst)
    return len(f.read(sum(b for _, b, _ in frames)))


# -- part 3: series query -------------------------------------------------------------------

def templates(segment: Path) -> tuple[dict[str, list[dict[str, Any]]], dict[str, float]]:
    """Per topic: the recorded data, and the rate (Hz, to 0.05 Hz)."""
    msgs = SegmentFollower(segment).read(segment.stat().st_size)
    data: dict[str, list[dict[str, Any]]] = defaultdict(list)
    times: dict[str, list[int]] = defaultdict(list)
    for m in msgs:
        data[m.topic].append(m.data)
        times[m.topic].append(m.log_time_ns)
    span_s = (msgs[-1].log_time_ns - msgs[0].log_time_ns) / 1e9
    rates = {}
    for topic, ts in times.items():
        rate = len(ts) / span_s
        own = (ts[-1] - ts[0]) / 1e9  # a periodic topic: (n - 1) intervals over its span
        if len(ts) > 2 and own > 0 and abs((len(ts) - 1) / own - rate) < 0.1 * rate:
            rate = (len(ts) - 1) / own
        rates[topic] = max(0.05, round(rate * 20) / 20)
    return dict(data), rates


def synthesize(d: Path, segment: Path, hour_s: int) -> dict[str, float]:
    """``hour_s`` seconds of the reference car's records, committed per second."""
    data, rates = templates(segment)
    assert rates[TOPIC] == 10.0, rates[TOPIC]
    store = SqliteStore(d)
    t0 = (time.time_ns() // 10**9 - hour_s) * 10**9
    idx = dict.fromkeys(data, 0)
    total = 0
    key = "20261218T000000Z-beef/seg-000001.mcap"
    cpu = 0.0
    for s in range(hour_s):
        batch = []
        for j, (topic, rate) in enumerate(rates.items()):
            k = math.floor((s + 1) * rate + 1e-9) - math.floor(s * rate + 1e-9)
            rows = data[topic]
            for i in range(k):
                t = t0 + s * 10**9 + i * 10**9 // k + j * 1000
                batch.append(Decoded(topic, t, rows[idx[topic] % len(rows)]))
                idx[topic] += 1
        batch.sort(key=lambda r: r.t_ns)
        total += len(batch)
        c = time.process_time()
        store.commit(VEHICLE, key, Progress(s, total), batch)
        cpu += time.process_time() - c
    store.close()
    return {"records": total, "cpu": cpu, "bytes": store_bytes(d)}


def part_series(root: Path, procs: Processes, segment: Path, hour_s: int, runs: int) -> None:
    d = root / "hour"
    d.mkdir()
    s = synthesize(d, segment, hour_s)
    db = SqliteStore(d)
    (points,) = db._rows("SELECT COUNT(*) FROM points")[0]
    print(f"3. store of {hour_s} s of the reference car: {s['records']:.0f} records, "
          f"{points} points, {s['bytes'] / 1e6:.1f} MB (per hour "
          f"{s['bytes'] * 3600 / hour_s / 1e6:.1f} MB); committed in 1 s batches at "
          f"{s['records'] / s['cpu']:.0f} records/s per core")
    direct: list[list[float]] = []
    for _ in range(runs):
        for _ in range(3):
            db.series(VEHICLE, TOPIC, FIELD, max_points=1000)
        ts = []
        for _ in range(50):
            t = time.perf_counter()
            ser = db.series(VEHICLE, TOPIC, FIELD, max_points=1000)
            ts.append(time.perf_counter() - t)
        direct.append(sorted(ts))
    n = sum(ser.count) if ser.count is not None else len(ser.values)
    assert n == 10 * hour_s, (ser.bucketed, n)
    db.close()
    print(f"   SqliteStore.series({TOPIC} {FIELD}: {n} points -> {len(ser.t_ns)} "
          f"{'buckets' if ser.bucketed else 'exact values'}), "
          f"50 calls: median {span([statistics.median(x) * 1e3 for x in direct], '{:.1f}')}"
          f" ms, p99 {span([pct(x, 0.99) * 1e3 for x in direct], '{:.1f}')} ms, max "
          f"{span([x[-1] * 1e3 for x in direct], '{:.1f}')} ms")
    cat = Catalog(d)
    cat.vehicle_seen(VEHICLE, online=False)
    cat.close()
    p, _, http_port = serve(procs, d, root / "serve-hour.log", "--http-rate", "1000")
    path = (f"/api/v1/vehicles/{VEHICLE}/series?topic={TOPIC}&field={FIELD}"
            "&max_points=1000")
    over_http: list[list[float]] = []
    size = 0
    try:
        for _ in range(runs):
            conn = http.client.HTTPConnection("127.0.0.1", http_port, timeout=30)
            ts = []
            for i in range(53):
                t = time.perf_counter()
                conn.request("GET", path)
                r = conn.getresponse()
                body = r.read()
                dt = time.perf_counter() - t
                assert r.status == 200, (r.status, body[:300])
                if i >= 3:
                    ts.append(dt)
            conn.close()
            size = len(body)
            got = orjson.loads(body)
            assert (sum(got["count"]) if got["bucketed"] else len(got["values"])) == n
            over_http.append(sorted(ts))
    finally:
        Processes.end(p)
    print(f"   GET {path} ({size / 1e3:.0f} kB of JSON), keep-alive, 50 calls: median "
          f"{span([statistics.median(x) * 1e3 for x in over_http], '{:.1f}')} ms, p99 "
          f"{span([pct(x, 0.99) * 1e3 for x in over_http], '{:.1f}')} ms, max "
          f"{span([x[-1] * 1e3 for x in over_http], '{:.1f}')} ms (target <= 100 ms)")
    shutil.rmtree(d, ignore_errors=True)


# -- part 4: live latency -------------------------------------------------------------------

class LiveClient:
    """One WebSocket subscriber's receipts: latency ns, t_ns, topic id."""

    def __init__(self) -> None:
        self.lat = array("q")
        self.t = array("q")
        self.topic = array("H")
        self.close_code: int | None = None
        self.last_ns = 0


async def _live(http_port: int, n: int, car: subprocess.Popen[Any], topics: dict[str, int]
                ) -> tuple[list[LiveClient], dict[str, Any], float]:
    base = f"http://127.0.0.1:{http_port}/api/v1"
    clients = [LiveClient() for _ in range(n)]
    async with aiohttp.ClientSession(connector=aiohttp.TCPConnector(limit=0)) as http:
        while True:  # the live route needs a vehicle the catalog knows
            assert car.poll() is None, "the car ended before it connected"
            async with http.get(f"{base}/vehicles") as r:
                if any(v["id"] == VEHICLE for v in await r.json()):
                    break
            await asyncio.sleep(0.1)
        url = f"{base}/live?vehicle={VEHICLE}"
        sockets = await asyncio.gather(*(http.ws_connect(url, autoping=True)
                                         for _ in range(n)))
        connected = time.time_ns()

        async def pump(ws: aiohttp.ClientWebSocketResponse, c: LiveClient) -> None:
            loads, now = orjson.loads, time.time_ns
            async for msg in ws:
                if msg.type != aiohttp.WSMsgType.TEXT:
                    break
                t = now()
                m = loads(msg.data)
                tid = topics.setdefault(m["topic"], len(topics))
                c.lat.append(t - m["t_ns"])
                c.t.append(m["t_ns"])
                c.topic.append(tid)
                c.last_ns = t
            c.close_code = ws.close_code

        tasks = [asyncio.create_task(pump(ws, c)) for ws, c in zip(sockets, clients,
                                                                  strict=True)]
        while car.poll() is None:
            await asyncio.sleep(0.2)
        end = time.monotonic() + 60  # the last chunks, shipped while the car drains
        while time.monotonic() < end:
            last = max(c.last_ns for c in clients)
            if time.time_ns() - last > 3e9:
                break
            await asyncio.sleep(0.2)
        async with http.get(f"{base}/health") as r:
            health = await r.json()
        for ws in sockets:
            await ws.close()
        await asyncio.gather(*tasks, return_exceptions=True)
    return clients, health, connected / 1e9


def publish_times(car_dir: Path) -> dict[tuple[str, int], int]:
    """(topic, log_time) -> publish_time of every message the car logged."""
    out: dict[tuple[str, int], int] = {}
    for seg in sorted(car_dir.glob("*/*/seg-*.mcap")):
        for m in SegmentFollower(seg).read(seg.stat().st_size):
            out[(m.topic, m.log_time_ns)] = m.publish_time_ns
    return out


def part_live(root: Path, procs: Processes, seconds: float, n: int) -> None:
    cloud, car_dir = root / "live-cloud", root / "live-car"
    server, port, http_port = serve(procs, cloud, root / "serve-live.log")
    car_start = time.time_ns()
    car = procs.start([*CLI, "run", "--mock", "--cloud", f"127.0.0.1:{port}", "--duration",
                       str(seconds), "--data", str(car_dir), "--drain-timeout", "60"],
                      stdout=subprocess.DEVNULL, stderr=(root / "car-live.log").open("wb"))
    k0 = _children_cpu()  # the car's CPU: counted here once it is reaped
    s0, d0 = _own_cpu(server.pid), sum(descendants_cpu(server.pid).values())
    b0, w0 = time.process_time(), time.perf_counter()
    topics: dict[str, int] = {}
    try:
        clients, health, connected_s = asyncio.run(_live(http_port, n, car, topics))
        s1, d1 = _own_cpu(server.pid), sum(descendants_cpu(server.pid).values())
        b1, w1 = time.process_time(), time.perf_counter()
        k1 = _children_cpu()
    finally:
        Processes.end(car, grace_s=5.0)  # gone already, unless this part failed
        Processes.end(server)
    assert car.returncode == 0, (root / "car-live.log").read_text()[-2000:]
    names = {i: t for t, i in topics.items()}
    alerts = topics.get("/alerts", -1)
    cut = car_start + int(10e9)
    pub = publish_times(car_dir)
    lat: list[int] = []
    lat_pub: list[int] = []
    counts = []
    missing = 0
    for c in clients:
        k = 0
        for lt, t, tid in zip(c.lat, c.t, c.topic, strict=True):
            if t < cut:
                continue
            k += 1
            if tid == alerts:
                continue
            lat.append(lt)
            p = pub.get((names[tid], t))
            if p is None:
                missing += 1
            else:
                lat_pub.append(lt + (t - p))
        counts.append(k)
    lat.sort()
    lat_pub.sort()
    wall = w1 - w0
    print(f"4. live: {n} WebSocket clients on /api/v1/live?vehicle={VEHICLE}, sungate run "
          f"--mock --duration {seconds:g} shipping to sungate cloud serve --http (clients "
          f"connected {connected_s - car_start / 1e9:.1f} s after the car started)")
    print(f"   t_ns -> client, {len(lat)} messages after the first 10 s: p50 "
          f"{pct(lat, 0.5) / 1e9:.3f} s, p99 {pct(lat, 0.99) / 1e9:.3f} s, max "
          f"{lat[-1] / 1e9:.3f} s (target p99 <= 1.5 s)")
    if lat_pub:
        print(f"   measurement time (the car's MCAP publish_time) -> client: p50 "
              f"{pct(lat_pub, 0.5) / 1e9:.3f} s, p99 {pct(lat_pub, 0.99) / 1e9:.3f} s, max "
              f"{lat_pub[-1] / 1e9:.3f} s ({missing} messages not found in the car's MCAP)")
    same = len(set(counts)) == 1
    print(f"   messages per client after the first 10 s: "
          f"{counts[0] if same else f'{min(counts)}–{max(counts)} (differ!)'}"
          f" ({counts[0] / (seconds - 10):.0f}/s); close codes "
          f"{sorted({c.close_code for c in clients}, key=str)}; server: live dropped "
          f"{health['live']['dropped']}, decode jobs {health['decode']['jobs']}, records "
          f"{health['decode']['records']}, failures {health['decode']['failures']}")
    print(f"   CPU over the run ({wall:.0f} s), % of one core: cloud serve "
          f"{(s1 - s0) / wall * 100:.0f} (receiver, API, live fan-out), its decode worker "
          f"{(d1 - d0) / wall * 100:.0f}, the {n} clients (this process) "
          f"{(b1 - b0) / wall * 100:.0f}, the car (run --mock, emulators included) "
          f"{(k1 - k0) / wall * 100:.0f}")
    top = defaultdict(list)
    for c in clients[:1]:
        for lt, t, tid in zip(c.lat, c.t, c.topic, strict=True):
            if t >= cut and tid != alerts:
                top[names[tid]].append(lt)
    worst = sorted(((statistics.median(v), t) for t, v in top.items()), reverse=True)[:3]
    print("   slowest topics (median, one client): " + ", ".join(
        f"{t} {m / 1e9:.3f} s" for m, t in worst))


def load() -> None:
    """The machine's load (other work beside the bench shows here)."""
    print("   load average (1, 5 min): {:.1f}, {:.1f}".format(*os.getloadavg()[:2]),
          flush=True)


def main() -> None:
    record_s = _env("SUNGATE_BENCH_RECORD_S", 60)
    runs = int(_env("SUNGATE_BENCH_RUNS", 2))
    n_cars = int(_env("SUNGATE_BENCH_CARS", 200))
    hour_s = int(_env("SUNGATE_BENCH_HOUR_S", 3600))
    live_s = _env("SUNGATE_BENCH_LIVE_S", 60)
    n_clients = int(_env("SUNGATE_BENCH_CLIENTS", 50))
    procs = Processes()
    old = signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    try:
        with tempfile.TemporaryDirectory(prefix="sungate-bench-cloud-",
                                         ignore_cleanup_errors=True) as tmp:
            root = Path(tmp)
            try:
                segment = record_car(procs, root, record_s)
                part_decode(root, segment, record_s, runs)
                load()
                if n_cars > 0:
                    part_cars(root, procs, segment, n_cars)
                    load()
                part_series(root, procs, segment, hour_s, runs)
                load()
                if live_s > 0:
                    part_live(root, procs, live_s, n_clients)
                    load()
            finally:
                procs.close()
    finally:
        signal.signal(signal.SIGTERM, old)


if __name__ == "__main__":
    main()
