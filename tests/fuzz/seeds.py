"""Seed inputs per harness, built with the project's own encoders, plus real captures
from /work/shared/data (read in place; skipped when absent)."""

from __future__ import annotations

import io
import os
import zlib
from collections.abc import Callable
from pathlib import Path

SHARED = Path(os.environ.get("SUNGATE_SHARED_DATA", "/work/shared/data"))


def _shared(rel: str, limit: int = 4096) -> list[bytes]:
    path = SHARED / rel
    try:
        return [path.read_bytes()[:limit]]
    except OSError:
        return []


def wit() -> list[bytes]:
    from drivers import wtgahrs1 as w

    cycle = b"".join(w.encode_packet(t, _wit_raw(t)) for t in sorted(w.LAYOUTS))
    out = [cycle, cycle * 2, b"\x00\x55" + cycle[:30] + cycle,
           w.unlock() + w.set_output_rate(10.0) + w.save(), w.read_register(0x34)]
    out += _shared("witmotion/wtgahrs2_heyjdp_readme.bin")
    return out


def _wit_raw(t: int) -> list[int]:
    from drivers import wtgahrs1 as w

    n = len(w.LAYOUTS[t].struct.unpack(bytes(w.LAYOUTS[t].struct.size)))
    return [((i + 1) * 37) % 120 for i in range(n)]


def nmea() -> list[bytes]:
    from drivers import nmea as n

    s = n.encode_sentence
    epoch = (s("GP", "RMC", ["123519.00", "A", "4807.038", "N", "01131.000", "E", "022.4",
                             "084.4", "230394", "003.1", "W", "A"])
             + s("GP", "GGA", ["123519.00", "4807.038", "N", "01131.000", "E", "1", "08",
                               "0.9", "545.4", "M", "46.9", "M", "", ""])
             + s("GP", "GSA", ["A", "3", "04", "05", "", "09", "12", "", "", "24", "", "",
                               "", "", "2.5", "1.3", "2.1"])
             + s("GP", "VTG", ["054.7", "T", "034.4", "M", "005.5", "N", "010.2", "K", "A"])
             + s("GP", "GLL", ["4916.45", "N", "12311.12", "W", "225444", "A", "A"])
             + s("GP", "ZDA", ["201530.00", "04", "07", "2002", "00", "00"]))
    out = [epoch, epoch.replace(b"\r\n", b"\n"), b"# comment\r\n" + epoch + b"$GPXXX,1*00\r\n"]
    for rel in ("nmea/nmea-fuzzy-cases.log", "nmea/neo-m8n.log", "nmea/bu353s4.log",
                "nmea/pynmea2_examples_data.log"):
        out += _shared(rel, 2048)
    return out


def daq() -> list[bytes]:
    import numpy as np

    from drivers.daq import stream_protocol as sp

    counts = (np.arange(24, dtype=np.uint16) * 2731).reshape(6, 4)
    frames = (sp.encode_reply("DEV:MFGSER=01ABCDEF") + sp.encode_block(0, 1, counts)
              + sp.encode_event("AISCAN:STATUS=OVERRUN") + sp.encode_block(6, 1, counts[:2]))
    return [frames, b"\xa5" + frames[:20] + frames,
            b"?DEV:MFGSER\nAISCAN:RATE=200\r\nAI{3}:RANGE=BIP10V\nAISCAN:START\n"]


def daq_frames() -> list[bytes]:
    # (ctl, len, body): reply, data block, event, garbage, bit-flipped reply
    return [b"\x02\x0bDEV:ID=1234" + b"\x41\x09\x02" + bytes(range(8))
            + b"\x03\x06EVENT!" + b"\x80\x03\xa5\x5a\x01" + b"\x22\x04ABCD"]


def lawicel() -> list[bytes]:
    from drivers import lawicel as lw
    from drivers.can_frame import CanFrame

    frames = [CanFrame(0x123, b"\x01\x02\x03"), CanFrame(0x1ABCDEF0, bytes(8), extended=True),
              CanFrame(0x7FF, b"", remote=True, dlc=4),
              CanFrame(0x100, b"", extended=True, remote=True, dlc=0)]
    host = b"".join(lw.encode_frame(f, 1234 * i) for i, f in enumerate(frames))
    host += b"\r\aF00\rV1013\rv0102\rNA123\rz\rZ\r"
    cmds = b"S6\rO\rt1232AABB\rT1ABCDEF01FF\rC\rZ1\rM00000000\rmFFFFFFFF\rs4E0F\r"
    return [host, cmds, host + b"t12" + b"0" * 50 + b"\r" + host]


def _uplink_messages() -> list[object]:
    import zstandard

    from gateway.uplink import protocol as p

    content = b"mcap chunk content " * 8
    z = zstandard.compress(content, p.RECODE_LEVEL)
    key = "s1/seg-000001.mcap"
    return [
        p.Hello("car1", "secret-token-1", "boot1", "0.1", p.DEFAULT_MAX_FRAME,
                (p.SegmentOffer(key, 100, False, None),), ("zstd",), p.RECODE_RECIPE),
        p.Append(key, 0, b"\x89MCAP0\r\n"),
        p.AppendCoded(key, 8, (p.Literal(b"abc"), p.Recompress(content, len(z),
                                                                 zlib.crc32(z)))),
        p.Seal(key, 1234, "0" * 64),
        p.Ping(1),
        p.Pong(1, 2),
        p.Error("protocol", "why", key),
        p.CommandResult("c1", True, {"x": 1}),
    ]


def uplink_frames() -> list[bytes]:
    from gateway.uplink import protocol as p

    frames = []
    for m in _uplink_messages():
        try:
            frames.append(p.encode(m))
        except Exception:  # a constructor signature changed: skip that seed
            continue
    return [b"".join(frames), *frames[:3]]


def uplink_messages() -> list[bytes]:
    from gateway.uplink import protocol as p

    order = sorted(p.MESSAGES)
    out = []
    for m in _uplink_messages():
        out.append(bytes([order.index(m.TYPE)]) + m.payload())  # type: ignore[attr-defined]
    return out


def session() -> list[bytes]:
    from gateway.uplink import protocol as p

    order = sorted(p.MESSAGES)
    out = bytearray(b"\x01")
    for m in _uplink_messages()[1:]:
        payload = m.payload()  # type: ignore[attr-defined]
        if len(payload) < 256:
            out += bytes([order.index(m.TYPE), len(payload)]) + payload  # type: ignore[attr-defined]
    return [bytes(out), b"\x00" + bytes(out[1:])]


def mcap() -> list[bytes]:
    from mcap.writer import CompressionType, Writer

    out = []
    for compression, chunk_size, finish in ((CompressionType.NONE, 200, True),
                                            (CompressionType.ZSTD, 300, True),
                                            (CompressionType.NONE, 150, False)):
        buf = io.BytesIO()
        w = Writer(buf, chunk_size=chunk_size, compression=compression)
        w.start("", "sungate-fuzz")
        sid = w.register_schema("sungate.record", "jsonschema", b"{}")
        chans = [w.register_channel(t, "json", sid) for t in ("/imu/accel", "/gps/fix")]
        for i in range(12):
            w.add_message(chans[i % 2], log_time=1000 + (i * 7) % 5, publish_time=1000 + i,
                          data=b'{"i":%d,"v":[0.25]}' % i, sequence=i)
        w.finish()
        data = buf.getvalue()
        out.append(data if finish else data[: len(data) * 2 // 3])  # torn: cut mid-file
    return out


def cloud_params() -> list[bytes]:
    return [b"from_ns=0&to_ns=9223372036854775807&limit=100",
            b"lat=-33.9&gate_lat=45.5&limit=1e3", b"limit=5&limit=6",
            b"vehicle=car-1&topics=%2Fgps%2Ffix,%2Fimu&limit=-0"]


def alerts() -> list[bytes]:
    from tests.cloud.test_alerts import EXAMPLE

    return [EXAMPLE.encode(),
            b'[[rule]]\nname = "r"\ntopic = "/t"\nfield = "x"\nop = ">"\nthreshold = 1\n']


def api_tokens() -> list[bytes]:
    return [b'[viewers]\npits = "viewer-token-1"\n\n[operators]\nchief = "operator-token-1"\n',
            b'[viewers]\npits = "short"\n']


SEEDS: dict[str, Callable[[], list[bytes]]] = {
    "wit": wit, "nmea": nmea, "daq": daq, "daq_frames": daq_frames, "lawicel": lawicel,
    "uplink_frames": uplink_frames, "uplink_messages": uplink_messages, "session": session,
    "mcap": mcap, "cloud_params": cloud_params, "alerts": alerts, "api_tokens": api_tokens,
}
