"""Side by side: each sungate path against what a user would otherwise write, same inputs.

Prints figures; not a pass/fail test. For every pair it prints both rates, the ratio
ours/theirs (> 1: we are faster) and the record or value counts of both sides, so the
outputs can be checked to be of the same size. Inputs are built by the project's own
encoders and emulators (the helpers of bench_decode, bench_can and bench_logger).

1. NMEA bytes → records: ``drivers.nmea.decode_capture`` vs splitting the bytes into lines,
   ``pynmea2.parse`` per line and the same four dicts per epoch (fix, velocity, status,
   time) read from GGA, RMC and GSA.
2. WIT (WTGAHRS1) bytes → values: ``WitDecoder.feed`` + ``WitFrame.values`` (and the whole
   records path, ``wtgahrs1.decode_capture``) vs a per-byte Python parser written here,
   and the ``witmotion`` PyPI package's receive loop if it is installed.
3. CAN: ``MotorDecoder.decode`` (WS22 DBC) vs ``cantools`` ``db.decode_message``.
4. Logging: ``McapSink.handle_many`` (as the Bus calls it) vs ``mcap.writer.Writer`` +
   ``json.dumps`` per message, same chunk size (1 MiB) and compression (zstd).
5. Reading: ``gateway.mcaplog.reader.iter_messages`` vs ``mcap.reader.make_reader`` +
   ``json.loads`` on the same file.

Each figure is the best of 3 wall-clock runs. ``SUNGATE_BENCH_SCALE`` (default 1) scales
every input size (0.1 for a quick check).
"""

from __future__ import annotations

import datetime as dt
import gc
import io
import json
import logging
import os
import platform
import struct
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cantools
import mcap
import orjson
import pynmea2
from mcap.reader import make_reader
from mcap.well_known import MessageEncoding
from mcap.writer import CompressionType, Writer

sys.path.insert(0, str(Path(__file__).resolve().parent))  # bench/'s own helpers
from bench_can import decoder as ws22_decoder
from bench_can import ws22_frames
from bench_decode import nmea_stream, wit_stream
from bench_logger import wit_records

from drivers import nmea
from drivers import wtgahrs1 as wit
from drivers.can_dbc import MotorDecoder, builtin_dbc_path
from firmware_mocks.wavesculptor22 import Ws22Device
from gateway.core.clock import Clock
from gateway.core.record import Record, dumps_data
from gateway.mcaplog.reader import iter_messages
from gateway.mcaplog.sink import CHUNK_SIZE, McapSink

SCALE = float(os.environ.get("SUNGATE_BENCH_SCALE", "1"))
REPEAT = 3
ROWS: list[tuple[str, str, float, str, float, str]] = []


def _n(base: int) -> int:
    return max(1, int(base * SCALE))


def best_of(fn: Callable[[], Any], repeat: int = REPEAT) -> tuple[float, Any]:
    """(best wall seconds, result of the last run)."""
    best, result = float("inf"), None
    for _ in range(repeat):
        result = None
        gc.collect()
        t0 = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - t0)
    return best, result


def row(what: str, unit: str, ours: float, ours_n: str, theirs: float, theirs_n: str,
        label: str = "") -> None:
    ROWS.append((what + label, unit, ours, ours_n, theirs, theirs_n))
    print(f"  {what}{label}: ours {ours / 1e3:9.1f} k {unit}/s ({ours_n})  theirs "
          f"{theirs / 1e3:9.1f} k {unit}/s ({theirs_n})  ratio ours/theirs "
          f"x{ours / theirs:.2f}", flush=True)


# -- 1. NMEA -----------------------------------------------------------------------------

KNOT_M_S = 1852 / 3600
KMH_M_S = 1 / 3.6


def _f(x: object) -> float | None:
    return None if x is None or x == "" else float(x)  # type: ignore[arg-type]


def pynmea2_loop(text: bytes) -> list[dict[str, Any]]:
    """The obvious pynmea2 loop: lines → ``pynmea2.parse`` → one dict per fact."""
    out: list[dict[str, Any]] = []
    gga = None
    for line in text.decode("ascii", errors="replace").splitlines():
        if not line:
            continue
        try:
            msg = pynmea2.parse(line)
        except pynmea2.ParseError:
            continue
        kind = msg.sentence_type
        if kind == "GGA":
            gga = msg
            out.append({"topic": "fix", "latitude": msg.latitude, "longitude": msg.longitude,
                        "altitude": _f(msg.altitude), "hdop": _f(msg.horizontal_dil),
                        "timestamp": msg.timestamp})
        elif kind == "RMC":
            knots = _f(msg.spd_over_grnd)
            out.append({"topic": "velocity",
                        "speed_m_s": None if knots is None else knots * KNOT_M_S,
                        "course_deg": _f(msg.true_course)})
            out.append({"topic": "time", "utc": msg.datetime.replace(
                tzinfo=dt.UTC).isoformat()})
        elif kind == "GSA":
            out.append({"topic": "status", "satellites": int(gga.num_sats) if gga else None,
                        "pdop": _f(msg.pdop), "hdop": _f(msg.hdop), "vdop": _f(msg.vdop),
                        "fix_quality": int(gga.gps_qual) if gga else None})
    return out


def bench_nmea() -> None:
    text = nmea_stream(_n(12_000))
    lines = text.count(b"\n")
    print(f"NMEA: {_n(12_000)} epochs of RMC VTG GGA GSA GSV×3 GLL ZDA, {lines} lines, "
          f"{len(text)} B", flush=True)
    t_ours, (recs, stats) = best_of(lambda: nmea.decode_capture(text))
    t_theirs, dicts = best_of(lambda: pynmea2_loop(text))
    row("NMEA bytes → records", "lines", lines / t_ours,
        f"{stats['frames']} sentences, {len(recs)} records",
        lines / t_theirs, f"{lines} parsed, {len(dicts)} dicts")


# -- 2. WIT ------------------------------------------------------------------------------

_A, _W, _R, _Q = 16.0 / 32768, 2000.0 / 32768, 180.0 / 32768, 1.0 / 32768
# type byte: (struct format of the 8 payload bytes, names, scales); 0x57 is dddmm.mmmmm
NAIVE_TYPES: dict[int, tuple[str, tuple[str, ...], tuple[float, ...]]] = {
    0x51: ("<hhhh", ("ax", "ay", "az", "temp"), (_A, _A, _A, 0.01)),
    0x52: ("<hhhh", ("wx", "wy", "wz", "temp"), (_W, _W, _W, 0.01)),
    0x53: ("<hhhh", ("roll", "pitch", "yaw", "version"), (_R, _R, _R, 1)),
    0x54: ("<hhhh", ("hx", "hy", "hz", "temp"), (1, 1, 1, 0.01)),
    0x56: ("<ii", ("pressure", "height"), (1, 0.01)),
    0x57: ("<ii", ("lon", "lat"), (1, 1)),
    0x58: ("<hHi", ("gps_height", "gps_yaw", "ground_speed"), (0.1, 0.01, 0.001)),
    0x59: ("<hhhh", ("q0", "q1", "q2", "q3"), (_Q, _Q, _Q, _Q)),
    0x5A: ("<HHHH", ("satellites", "pdop", "hdop", "vdop"), (1, 0.01, 0.01, 0.01)),
}


def _ddmm(raw: int) -> float:
    mag = abs(raw)
    v = mag // 10_000_000 + (mag % 10_000_000) / 100_000 / 60
    return -v if raw < 0 else v


def naive_wit(data: bytes) -> list[tuple[int, dict[str, float]]]:
    """The obvious per-byte parser: find 0x55, check type and checksum, unpack, scale."""
    out: list[tuple[int, dict[str, float]]] = []
    i, n = 0, len(data)
    while i + 11 <= n:
        if data[i] != 0x55:
            i += 1
            continue
        t = data[i + 1]
        spec = NAIVE_TYPES.get(t)
        if spec is None or sum(data[i:i + 10]) & 0xFF != data[i + 10]:
            i += 1
            continue
        fmt, names, scales = spec
        raw = struct.unpack(fmt, data[i + 2:i + 10])
        if t == 0x57:
            values = {"lon": _ddmm(raw[0]), "lat": _ddmm(raw[1])}
        else:
            values = {k: r * s for k, r, s in zip(names, raw, scales, strict=True)}
        out.append((t, values))
        i += 11
    return out


def our_wit_values(data: bytes) -> list[tuple[int, dict[str, float | int]]]:
    """Our framer, then each packet's engineering values (the same output as naive_wit)."""
    return [(f.type_byte, f.values()) for f in wit.WitDecoder().feed(data)]


class _BufferSerial:
    """Stands in for pyserial under witmotion's receive loop: reads from a buffer and
    stops the loop at its end."""

    def __init__(self, data: bytes, imu: Any) -> None:
        self._f = io.BytesIO(data)
        self._imu = imu

    def read(self, size: int = 1) -> bytes:
        b = self._f.read(size)
        if not b:
            self._imu.should_exit = True
        return b


def witmotion_parse(data: bytes) -> list[Any]:
    """witmotion's own receive loop (``IMU._rxloop``) over a buffer: its messages."""
    import witmotion

    imu = witmotion.IMU.__new__(witmotion.IMU)  # __init__ opens a serial port
    imu.should_exit = False
    imu.subscribers = defaultdict(list)
    imu.ser = _BufferSerial(data, imu)
    out: list[Any] = []
    imu.subscribe(out.append)
    imu._rxloop()
    return out


def bench_wit() -> None:
    cycles = _n(40_000)
    data = wit_stream(cycles)
    packets = len(data) // wit.PACKET_LEN
    print(f"WIT: {cycles} reference-car cycles (types 51 52 53 54 56 57 58 59 5A), "
          f"{packets} packets, {len(data)} B", flush=True)
    t_naive, naive = best_of(lambda: naive_wit(data))
    t_vals, ours = best_of(lambda: our_wit_values(data))
    n_vals = sum(len(v) for _, v in ours)
    n_naive = sum(len(v) for _, v in naive)
    worst = max((abs(a - b) for (_, va), (_, vb) in zip(ours, naive, strict=True)
                 for a, b in zip(va.values(), vb.values(), strict=True)), default=0.0)
    row("WIT bytes → scaled values", "packets", packets / t_vals,
        f"{len(ours)} packets, {n_vals} values", packets / t_naive,
        f"{len(naive)} packets, {n_naive} values; max |diff| {worst:.1e}")
    t_rec, (recs, _) = best_of(lambda: wit.decode_capture(data))
    row("WIT bytes → records", "packets", packets / t_rec, f"{len(recs)} records",
        packets / t_naive, f"{len(naive)} value dicts", label=" (ours: whole records path)")
    from importlib.metadata import version
    try:
        import witmotion  # noqa: F401
    except ImportError:
        print("  witmotion: not installed (.venv/bin/pip install witmotion); skipped")
        return
    logging.getLogger("witmotion").setLevel(logging.ERROR)  # it warns per bad checksum
    part = data[: (len(data) // 3) // 99 * 99]  # whole cycles: a third of the stream
    part_packets = len(part) // wit.PACKET_LEN
    t_wm, msgs = best_of(lambda: witmotion_parse(part))
    known = {0x50, 0x51, 0x52, 0x53, 0x54, 0x59}  # witmotion.protocol.receive_messages
    ours_known = sum(1 for t, _ in ours[:part_packets] if t in known)
    t_ours_part, _ = best_of(lambda: our_wit_values(part))
    row("WIT bytes → values vs witmotion", "packets", part_packets / t_ours_part,
        f"{part_packets} packets, {ours_known} of witmotion's types",
        part_packets / t_wm, f"witmotion {version('witmotion')}: {len(msgs)} messages",
        label=f" (first {len(part)} B)")


# -- 3. CAN ------------------------------------------------------------------------------


def bench_can() -> None:
    frames = ws22_frames(_n(400_000))
    db = cantools.database.load_file(str(builtin_dbc_path("wavesculptor22")))
    print(f"CAN: {len(frames)} WS22 broadcast frames, DBC "
          f"{builtin_dbc_path('wavesculptor22').name} loaded by cantools "
          f"{cantools.__version__}", flush=True)

    def ours() -> tuple[int, int]:
        dec = ws22_decoder()
        n = sum(len(dec.decode(f, 1, 1)) for f in frames)
        return n, dec.counters.decoded

    def theirs() -> list[dict[str, Any]]:
        decode = db.decode_message
        return [decode(f.arbitration_id, f.data) for f in frames]

    def ours_bare() -> list[Record]:
        dec = MotorDecoder(Ws22Device().db, publish_raw=False)  # no /can/raw, no state
        return [r for f in frames for r in dec.decode(f, 1, 1)]

    t_theirs, decoded = best_of(theirs)
    n_sig = sum(len(d) for d in decoded)
    t_ours, (n_rec, n_dec) = best_of(ours)
    row("CAN frames → decoded signals", "frames", len(frames) / t_ours,
        f"{n_dec} decoded, {n_rec} records incl. /can/raw and /motor/state",
        len(frames) / t_theirs, f"{len(decoded)} decoded, {n_sig} signals",
        label=" (ours as the driver runs it)")
    t_bare, bare = best_of(ours_bare)
    worst = max(abs(float(r.data[k]) - float(d[k])) for r, d in zip(bare, decoded, strict=True)
                for k in d)
    row("CAN frames → decoded signals", "frames", len(frames) / t_bare,
        f"{len(bare)} decoded, {sum(len(r.data) for r in bare)} signals",
        len(frames) / t_theirs, f"max |diff| {worst:.1e}",
        label=" (ours: decoded message records only)")


# -- 4. and 5. logging and reading -------------------------------------------------------


def sink_write(records: list[Record], tmp: Path, name: str, *, fsync: bool) -> Path:
    """Records through McapSink in Bus-sized batches (100); the segment written."""
    sink = McapSink(tmp, "bench", name, clock=Clock(), flush_interval_s=1.0, fsync=fsync)
    sink.start()
    for i in range(0, len(records), 100):
        sink.handle_many(records[i:i + 100])
        if i % 200 == 0:
            sink.tick()
    sink.stop()
    (seg,) = sink.segments
    return seg


def mcap_writer_write(records: list[Record], path: Path) -> Path:
    """The obvious mcap code: Writer, one channel per topic, json.dumps per message."""
    with open(path, "wb") as f:
        writer = Writer(f, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        writer.start()
        channels: dict[str, int] = {}
        for r in records:
            cid = channels.get(r.topic)
            if cid is None:
                cid = channels[r.topic] = writer.register_channel(
                    r.topic, MessageEncoding.JSON, 0)
            writer.add_message(cid, r.recv_ns, json.dumps(r.data).encode(), r.t_ns)
        writer.finish()
    return path


def bench_log_and_read() -> None:
    records = wit_records(_n(40_000))
    n = len(records)
    print(f"Logging: {n} reference-car WTGAHRS1 records (10 topics), chunk {CHUNK_SIZE} B, "
          f"zstd; mcap {mcap.__version__}", flush=True)
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        k = [0]

        def ours(fsync: bool) -> Path:
            k[0] += 1
            return sink_write(records, tmp, f"s{k[0]}", fsync=fsync)

        t_theirs, their_path = best_of(lambda: mcap_writer_write(records, tmp / "w.mcap"))
        with open(their_path, "rb") as f:
            their_n = sum(1 for _ in make_reader(f).iter_messages())
        for fsync in (True, False):
            t_ours, seg = best_of(lambda fsync=fsync: ours(fsync))
            our_n = sum(1 for _ in iter_messages(seg))
            row("records → MCAP", "records", n / t_ours,
                f"{our_n} messages, {seg.stat().st_size / n:.1f} B/record",
                n / t_theirs,
                f"{their_n} messages, {their_path.stat().st_size / n:.1f} B/record",
                label=" (McapSink, fsync every 1 s flush)" if fsync else
                " (McapSink, fsync off)")

        # results are dropped as the writers drop them (keeping 400 000 fresh bytes
        # objects costs more page faults than the encoding itself)
        def each(fn: Callable[[Any], Any], items: list[Any]) -> None:
            for item in items:
                fn(item)

        datas = [r.data for r in records]
        blobs = [json.dumps(d).encode() for d in datas]
        t_enc_ours, _ = best_of(lambda: each(dumps_data, datas))
        t_enc_theirs, _ = best_of(lambda: each(lambda d: json.dumps(d).encode(), datas))
        print(f"  of which JSON encoding alone: ours (dumps_data, orjson) "
              f"{n / t_enc_ours / 1e3:.0f} k/s, theirs (json.dumps) {n / t_enc_theirs / 1e3:.0f}"
              f" k/s = {100 * t_enc_theirs / (n / (ROWS[-1][4])):.0f} % of their write time")
        t_dec_ours, _ = best_of(lambda: each(orjson.loads, blobs))
        t_dec_theirs, _ = best_of(lambda: each(json.loads, blobs))
        print(f"  JSON decoding alone: orjson.loads {n / t_dec_ours / 1e3:.0f} k/s, json.loads "
              f"{n / t_dec_theirs / 1e3:.0f} k/s", flush=True)

        def read_ours() -> int:
            return sum(1 for _ in iter_messages(seg))

        def read_theirs(log_time_order: bool) -> int:
            with open(seg, "rb") as f:
                return sum(1 for _ in (json.loads(m.data) for _, _, m in
                                       make_reader(f).iter_messages(
                                           log_time_order=log_time_order)))

        t_ours, our_n = best_of(read_ours)
        for order in (True, False):
            t_theirs, their_n = best_of(lambda order=order: read_theirs(order))
            row("MCAP → records", "records", n / t_ours, f"{our_n} messages", n / t_theirs,
                f"{their_n} messages", label=" (theirs: make_reader default, log-time order)"
                if order else " (theirs: log_time_order=False)")


def main() -> None:
    print(f"machine: {platform.machine()} {platform.processor() or ''} python "
          f"{platform.python_version()} cpus {os.cpu_count()}; best of {REPEAT}, wall "
          f"clock; scale {SCALE}; pynmea2 {pynmea2.__version__}", flush=True)
    t0 = time.perf_counter()
    bench_nmea()
    bench_wit()
    bench_can()
    bench_log_and_read()
    print(f"summary (ratio = our rate / theirs), {time.perf_counter() - t0:.0f} s:")
    for what, unit, ours, _, theirs, _ in ROWS:
        print(f"  {what:70} {ours / 1e3:9.1f} vs {theirs / 1e3:9.1f} k {unit}/s  "
              f"x{ours / theirs:.2f}")


if __name__ == "__main__":
    main()
