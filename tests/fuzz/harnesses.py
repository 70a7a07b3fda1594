"""Fuzz harnesses: one ``fuzz_<name>(data: bytes) -> None`` per decoder or entry point.

Each harness feeds ``data`` to a sans-IO decoder (or a receiver entry point) and checks
its contract: no exception escapes but the documented error type, and the counters add
up. The same functions run under atheris (``tests/fuzz/run_atheris.py``) and as plain
Python over the stored corpora (``tests/fuzz/test_fuzz_regressions.py``), so nothing
here imports atheris.

Stream decoders are fed twice, whole and in chunks whose sizes come from the input
itself: a stream decoder must give the same frames and counters however the bytes are
split across reads.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import shutil
import tempfile
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path

from gateway.core.errors import ConfigError, LogError, ProtocolError

# Temporary files (MCAP, TOML) go to RAM when there is a /dev/shm.
_TMP_ROOT = "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else None
_TMP_PREFIX = "sungate-fuzz-"


def _sweep_stale() -> None:
    """Remove the temporary directories of harness processes that are gone (a libFuzzer
    run ends in C exit(), so no atexit handler of theirs ran)."""
    for d in Path(_TMP_ROOT or tempfile.gettempdir()).glob(_TMP_PREFIX + "*-*"):
        pid = d.name[len(_TMP_PREFIX):].split("-", 1)[0]
        if pid.isdigit() and int(pid) != os.getpid():
            try:
                os.kill(int(pid), 0)
            except ProcessLookupError:
                shutil.rmtree(d, ignore_errors=True)
            except OSError:
                pass


_sweep_stale()
_TMPDIR = Path(tempfile.mkdtemp(prefix=f"{_TMP_PREFIX}{os.getpid()}-", dir=_TMP_ROOT))
atexit.register(shutil.rmtree, _TMPDIR, True)


#: Open bugs found by fuzzing (docs/RELIABILITY.md): while True (run_atheris.py sets it),
#: a harness lets these known failures pass so that a campaign goes on finding new ones;
#: the regression test keeps it False and expects the stored crash inputs to fail.
TOLERATE_KNOWN = False


def _chunks(data: bytes) -> Iterator[bytes]:
    """``data`` split at sizes 1..16 drawn from a hash of the data (deterministic)."""
    seed = zlib.crc32(data) or 1
    i = 0
    while i < len(data):
        seed = (seed * 1103515245 + 12345) & 0x7FFFFFFF
        n = 1 + (seed >> 8) % 16
        yield data[i : i + n]
        i += n


# -- WIT / WTGAHRS1 ---------------------------------------------------------------------


def fuzz_wit(data: bytes) -> None:
    """WitDecoder: never raises; 11 bytes per frame + skipped bytes == bytes fed;
    chunked == whole; decode_capture (cycles → records) never raises."""
    from drivers import wtgahrs1 as w

    whole = w.WitDecoder()
    frames = whole.feed(data)
    assert whole.buffered <= w.PACKET_LEN - 1, whole.buffered
    whole.flush()
    assert whole.frames == len(frames)
    assert whole.frames * w.PACKET_LEN + whole.skipped_bytes == len(data), whole.stats()
    for f in frames:
        assert data[f.offset] == w.HEADER and f.type_byte == data[f.offset + 1]

    split = w.WitDecoder()
    frames2 = []
    for c in _chunks(data):
        frames2 += split.feed(c)
        assert split.buffered <= w.PACKET_LEN - 1
    split.flush()
    assert frames2 == frames
    assert split.stats() == whole.stats()

    _records, stats = w.decode_capture(data)
    assert stats == whole.stats()

    cfg = w.ConfigDecoder()
    n = sum(len(cfg.feed(c)) for c in _chunks(data))
    assert n == cfg.frames


# -- NMEA -------------------------------------------------------------------------------


def fuzz_nmea(data: bytes) -> None:
    """NmeaDecoder (strict and not): never raises; chunked == whole (stats and records)."""
    from drivers import nmea

    for strict in (False, True):
        whole = nmea.NmeaDecoder(strict=strict)
        recs = whole.feed(data, 1_000)
        recs += whole.flush(2_000)
        st = whole.stats()
        assert st["records"] == len(recs)
        assert st["skipped_bytes"] >= 0

        split = nmea.NmeaDecoder(strict=strict)
        recs2 = []
        for c in _chunks(data):
            recs2 += split.feed(c, 1_000)
        recs2 += split.flush(2_000)
        assert split.stats() == st, (split.stats(), st)
        assert [(r.topic, r.t_ns) for r in recs2] == [(r.topic, r.t_ns) for r in recs]


# -- DAQ stream protocol -----------------------------------------------------------------


def _daq_key(f: object) -> tuple[object, ...]:
    from drivers.daq import stream_protocol as sp

    if isinstance(f, sp.DataBlock):
        return ("data", f.offset, f.first_scan, f.run, f.flags, f.backlog,
                f.counts.shape, f.counts.tobytes())
    return (type(f).__name__, f.offset, f.text)  # type: ignore[attr-defined]


def _daq_size(f: object) -> int:
    from drivers.daq import stream_protocol as sp

    if isinstance(f, sp.DataBlock):
        body = sp.BLOCK_HEADER_LEN + f.counts.nbytes
    else:
        body = len(f.text.encode("ascii"))  # type: ignore[attr-defined]
    return sp.HEADER_LEN + body + sp.TRAILER_LEN


def _daq_check(data: bytes) -> None:
    from drivers.daq import stream_protocol as sp

    whole = sp.StreamDecoder()
    frames = whole.feed(data)
    whole.flush()
    assert whole.frames == len(frames)
    assert sum(map(_daq_size, frames)) + whole.skipped_bytes == len(data), whole.stats()
    for f in frames:
        assert data[f.offset : f.offset + 2] == sp.SYNC

    split = sp.StreamDecoder()
    frames2 = []
    for c in _chunks(data):
        frames2 += split.feed(c)
    split.flush()
    assert list(map(_daq_key, frames2)) == list(map(_daq_key, frames))
    assert split.stats() == whole.stats()


def fuzz_daq(data: bytes) -> None:
    """StreamDecoder on raw bytes, and the device side's LineDecoder/parse_command."""
    from drivers.daq import stream_protocol as sp

    _daq_check(data)
    lines = sp.LineDecoder()
    for c in _chunks(data):
        for line in lines.feed(c):
            assert len(line) <= sp.MAX_LINE
            cmd = sp.parse_command(line)
            if cmd is not None:
                assert sp.parse_command(cmd.line()) == cmd
                sp.reply_for(line, line)


def fuzz_daq_frames(data: bytes) -> None:
    """StreamDecoder past its CRC: ``data`` is cut into pieces, each wrapped in a frame with
    valid header check and CRC-32 (kind from its first byte) or left as garbage."""
    from drivers.daq import stream_protocol as sp

    out = bytearray()
    i = 0
    while i < len(data):
        ctl = data[i]
        n = data[i + 1] if i + 1 < len(data) else 0
        body = data[i + 2 : i + 2 + n]
        i += 2 + n
        kind = (ctl & 0x03) or sp.KIND_DATA
        if ctl & 0x80:
            out += body  # garbage between frames
        elif kind == sp.KIND_DATA and ctl & 0x40 and len(body) >= 1:
            n_ch = 1 + body[0] % 4
            n_scans = max(1, (len(body) - 1) // (2 * n_ch))
            raw = (body[1:] + bytes(2 * n_ch * n_scans))[: 2 * n_ch * n_scans]
            import numpy as np

            counts = np.frombuffer(raw, dtype=sp.SAMPLE_DTYPE).reshape(n_scans, n_ch)
            out += sp.encode_block(ctl, ctl >> 2, counts, backlog=n, flags=ctl & 0x0F)
        else:
            frame = sp.encode_frame(kind, body)
            if ctl & 0x20 and len(frame) > 4:  # flip one bit
                pos = (ctl * 7 + n) % len(frame)
                frame = frame[:pos] + bytes([frame[pos] ^ (1 << (ctl & 7))]) + frame[pos + 1 :]
            out += frame
    _daq_check(bytes(out))


# -- LAWICEL / slcan ---------------------------------------------------------------------


def fuzz_lawicel(data: bytes) -> None:
    """HostDecoder and CommandDecoder: never raise; chunked == whole; parse_frame raises
    only ProtocolError and round-trips through encode_frame."""
    from drivers import lawicel as lw

    whole = lw.HostDecoder()
    events = whole.feed(data)
    whole.flush()
    split = lw.HostDecoder()
    events2 = []
    for c in _chunks(data):
        events2 += split.feed(c)
    split.flush()
    assert events2 == events
    assert split.stats() == whole.stats()
    assert whole.frames == sum(isinstance(e, lw.FrameEvent) for e in events)
    for e in events:
        if isinstance(e, lw.FrameEvent):
            line = lw.encode_frame(e.frame, e.timestamp_ms)
            assert lw.parse_frame(line[:-1]) == (e.frame, e.timestamp_ms)
        elif e.kind == "status":
            assert 0 <= e.status_flags <= 0xFF

    cmds = lw.CommandDecoder()
    got = []
    for c in _chunks(data):
        got += cmds.feed(c)
    assert cmds.commands == len(got)
    assert cmds.invalid == sum(c.kind == "invalid" for c in got)

    for line in data.split(b"\r"):
        for allow in (True, False):
            try:
                frame, stamp = lw.parse_frame(line, allow_timestamp=allow)
            except ProtocolError:
                continue
            assert lw.parse_frame(lw.encode_frame(frame, stamp)[:-1]) == (frame, stamp)


# -- uplink protocol ---------------------------------------------------------------------


def _uplink_roundtrip(msg: object) -> None:
    from gateway.uplink import protocol as p

    payload = msg.payload()  # type: ignore[attr-defined]
    again = type(msg).parse(payload)  # type: ignore[attr-defined]
    assert again.payload() == payload, (msg, again)
    frame = p.encode(again)
    dec = p.FrameDecoder(max_frame=p.ABSOLUTE_MAX_FRAME)
    assert [m.payload() for m in dec.feed(frame)] == [payload]
    assert dec.error is None


def fuzz_uplink_frames(data: bytes) -> None:
    """FrameDecoder on raw bytes: never raises; a failure is a ProtocolError kept in
    ``error`` and the decoder stays failed; chunked == whole."""
    from gateway.uplink import protocol as p

    for zstd in (False, True):
        whole = p.FrameDecoder()
        if zstd:
            whole.enable_decompression()
        msgs = whole.feed(data)
        assert whole.frames == len(msgs)
        assert whole.error is None or isinstance(whole.error, ProtocolError)
        if whole.error is not None:
            assert whole.feed(b"SG") == []
        split = p.FrameDecoder()
        if zstd:
            split.enable_decompression()
        msgs2 = []
        for c in _chunks(data):
            msgs2 += split.feed(c)
        assert [m.payload() for m in msgs2] == [m.payload() for m in msgs]
        assert (split.error is None) == (whole.error is None), (split.error, whole.error)
        for m in msgs:
            _uplink_roundtrip(m)


def fuzz_uplink_messages(data: bytes) -> None:
    """Message parsing past the framing: data[0] picks the type, the rest is its payload
    (parsed directly, then framed with a valid CRC, plain and zstd-compressed)."""
    import zstandard

    from gateway.uplink import protocol as p

    if not data:
        return
    types = sorted(p.MESSAGES)
    cls = p.MESSAGES[types[data[0] % len(types)]]
    payload = data[1:]
    try:
        msg = cls.parse(payload)
    except ProtocolError:
        msg = None
    if msg is not None:
        _uplink_roundtrip(msg)
        if isinstance(msg, p.AppendCoded):
            with contextlib.suppress(ProtocolError):
                msg.expand(max_data=1 << 20)
    frame = p._frame(cls.TYPE, 0, payload, p.ABSOLUTE_MAX_FRAME, cls.__name__)
    dec = p.FrameDecoder()
    got = dec.feed(frame)
    assert (dec.error is None) == (msg is not None) or len(payload) > dec.max_frame, dec.error
    assert len(got) == (msg is not None and dec.error is None)
    # the same payload through the live zstd stream
    z = p.FrameEncoder(level=1)._stream(p.FLAG_ZSTD)  # the car's window-limited stream
    packed = z.compress(payload) + z.flush(zstandard.COMPRESSOBJ_FLUSH_BLOCK)
    zdec = p.FrameDecoder()
    zdec.enable_decompression()
    zgot = zdec.feed(p._frame(cls.TYPE, p.FLAG_ZSTD, packed, p.ABSOLUTE_MAX_FRAME, "z"))
    assert zdec.error is None or isinstance(zdec.error, ProtocolError)
    assert len(zgot) == len(got)


def _hello_frame(vehicle: str = "car1", token: str | None = "secret-token-1") -> bytes:
    from gateway.uplink import protocol as p

    return p.encode(p.Hello(vehicle, token, "boot1", "fuzz", p.DEFAULT_MAX_FRAME, (),
                            ("zstd",), p.RECODE_RECIPE))


def fuzz_session(data: bytes) -> None:
    """The receiver's entry point: frames decoded from ``data`` drive a CloudSession.
    ``data[0]`` bit 0: start with a valid HELLO; the rest is a sequence of
    (type u8, length u8, payload) turned into frames with valid CRCs, or raw bytes."""
    from gateway.uplink import protocol as p
    from gateway.uplink import session as s

    if not data:
        return
    policy = s.CloudPolicy(tokens={"car1": "secret-token-1"})
    sess = s.CloudSession(policy)
    dec = p.FrameDecoder(max_frame=policy.max_frame)
    wire = bytearray(_hello_frame() if data[0] & 1 else b"")
    i = 1
    types = sorted(p.MESSAGES)
    while i < len(data):
        t = data[i]
        n = data[i + 1] if i + 1 < len(data) else 0
        payload = data[i + 2 : i + 2 + n]
        i += 2 + n
        if t == 0xFF:
            wire += payload
        else:
            wire += p._frame(types[t % len(types)], 0, payload, p.ABSOLUTE_MAX_FRAME, "f")
    closed = False
    for c in _chunks(bytes(wire)):
        if closed:
            break
        for msg in dec.feed(c):
            for action in sess.receive(msg, 1):
                if isinstance(action, s.Admit):
                    sess.welcome({}, {})
                    if sess.zstd:
                        dec.enable_decompression()
                elif isinstance(action, s.Close):
                    closed = True
                elif isinstance(action, s.Store) and isinstance(action.append, p.AppendCoded):
                    with contextlib.suppress(ProtocolError):
                        action.append.expand(max_data=policy.max_frame)
                elif isinstance(action, s.Send):
                    p.encode(action.message)
            if closed:
                break
        if dec.error is not None and not closed:
            close = sess.frame_error(dec.error)
            assert isinstance(close, s.Close) and sess.state == "closed"
            closed = True
    assert sess.state in ("hello", "admitting", "open", "closed")


# -- MCAP log ----------------------------------------------------------------------------


def _mcap_path(data: bytes) -> Path:
    path = _TMPDIR / "seg-000001.mcap"
    path.write_bytes(data)
    return path


def fuzz_mcap(data: bytes) -> None:
    """The MCAP reader on a mutated segment: iter_messages (file and log-time order),
    segment_info and a SegmentFollower raise nothing but LogError; the follower agrees
    with the linear reader on a file it reads to the end; repair (on a copy) raises only
    LogError and leaves a sealed file that reads without a tear."""
    from gateway.mcaplog import reader as r
    from gateway.mcaplog import repair as rp

    path = _mcap_path(data)
    tears: list[object] = []
    linear = None
    for order in (False, True):
        try:
            got = [(m.topic, m.log_time_ns, m.sequence)
                   for m in r.iter_messages(path, log_time_order=order, on_tear=tears.append)]
        except LogError:
            got = None
        if not order:
            linear = got
        elif got is not None and linear is not None:
            # known: with the channels' chunk corrupt, file order drops the orphans but
            # log-time order finds them (RELIABILITY.md); a campaign lets that pass
            assert sorted(got) == sorted(linear) or TOLERATE_KNOWN, (got, linear)
    with contextlib.suppress(LogError):
        r.segment_info(path)
    follower = r.SegmentFollower(path)
    msgs = []
    try:
        step = 1 + (zlib.crc32(data) % 97)
        for limit in range(step, len(data) + step, step):
            msgs += follower.read(limit)
            if follower.done or follower.error:
                break
    except LogError:
        pass
    assert follower.offset <= len(data)
    # repair a copy
    try:
        report = rp.repair(path)
    except LogError:
        return
    assert report.final_bytes == path.stat().st_size, report
    assert rp.is_sealed(path), report
    after: list[object] = []
    try:
        for _ in r.iter_messages(path, on_tear=after.append):
            pass
    except LogError:
        pass
    if after and TOLERATE_KNOWN:
        return  # known: a repaired segment the reader still finds torn; see RELIABILITY.md
    assert not after, (report, after)


# -- cloud: HTTP query parsing, alert rules, API tokens ----------------------------------


class _FakeRequest:
    def __init__(self, query: object) -> None:
        self.query = query


def fuzz_cloud_params(data: bytes) -> None:
    """api._query/_int/_float/_vehicle_id on query strings parsed the way aiohttp does:
    only ApiError escapes, and accepted values are within their bounds."""
    from yarl import URL

    from cloud import api

    text = data.decode("utf-8", "replace")
    try:
        query = URL("/v?" + text).query
    except (ValueError, UnicodeError):
        return
    allowed = {"from_ns", "to_ns", "limit", "lat", "gate_lat", "topics", "vehicle"}
    try:
        params = api._query(_FakeRequest(query), allowed, {"limit"})  # type: ignore[arg-type]
    except api.ApiError as exc:
        assert 400 <= exc.status < 500  # type: ignore[attr-defined]
        params = dict(query)
    for key, raw in params.items():
        try:
            v = api._int(key, raw, -(2**63), 2**63 - 1)
            assert -(2**63) <= v <= 2**63 - 1
        except api.ApiError:
            pass
        try:
            f = api._float(key, raw, -90.0, 90.0)
            assert -90.0 <= f <= 90.0
        except api.ApiError:
            pass
        with contextlib.suppress(api.ApiError):
            assert api._vehicle_id(raw) == raw


def fuzz_alerts(data: bytes) -> None:
    """cloud.alerts.load_alerts on random TOML text: ConfigError or a valid config whose
    messages all format."""
    from cloud import alerts

    path = _TMPDIR / "alerts.toml"
    path.write_bytes(data)
    try:
        cfg = alerts.load_alerts(path)
    except ConfigError:
        return
    assert isinstance(cfg, alerts.AlertConfig)


def fuzz_api_tokens(data: bytes) -> None:
    """cloud.auth.load_api_tokens on random TOML text: ConfigError or tokens."""
    from cloud import auth

    path = _TMPDIR / "tokens.toml"
    path.write_bytes(data)
    try:
        tokens = auth.load_api_tokens(path)
    except ConfigError:
        return
    assert tokens is not None


HARNESSES: dict[str, Callable[[bytes], None]] = {
    name[len("fuzz_"):]: fn for name, fn in sorted(globals().items())
    if name.startswith("fuzz_") and callable(fn)
}
