"""LAWICEL codec: the examples of docs/devices/can.md, round trips, and fuzzing.

The codec never raises; errors are counted.
"""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import lawicel
from drivers.can_frame import CanFrame
from gateway.core.errors import ProtocolError


@st.composite
def frames(draw) -> CanFrame:
    extended = draw(st.booleans())
    ident = draw(st.integers(0, 0x1FFF_FFFF if extended else 0x7FF))
    if draw(st.booleans()):
        return CanFrame(ident, extended=extended, remote=True, dlc=draw(st.integers(0, 8)))
    return CanFrame(ident, draw(st.binary(max_size=8)), extended=extended)


def test_spec_examples():
    frame, stamp = lawicel.parse_frame(b"t402828E35A4100000000EA5F")
    assert (frame.arbitration_id, frame.dlc, frame.extended, stamp) == (0x402, 8, False, 59999)
    assert frame.data == bytes.fromhex("28E35A4100000000")
    frame, stamp = lawicel.parse_frame(b"T088502258ED0000C001000000")
    assert frame.extended and frame.arbitration_id == 0x08850225 and stamp is None
    assert frame.data == bytes.fromhex("ED0000C001000000")
    frame, _ = lawicel.parse_frame(b"r4028")
    assert frame.remote and frame.dlc == 8 and frame.data == b""
    longest = lawicel.encode_frame(CanFrame(0x11112222, bytes.fromhex("1122334455667788"),
                                            extended=True), 0xEA5F)
    assert longest == b"T1111222281122334455667788EA5F\r" and len(longest) == 31
    # python-can's transmissions (docs/devices/can.md, "python-can slcan interface")
    drive = CanFrame(0x501, bytes.fromhex("0080BBC400000000"))
    assert lawicel.encode_frame(drive) == b"t50180080BBC400000000\r"
    assert lawicel.encode_frame(CanFrame(0x08F89540, b"\x07", extended=True)) == \
        b"T08F89540107\r"
    assert lawicel.encode_frame(CanFrame(0x402, remote=True, dlc=8)) == b"r4028\r"


@pytest.mark.parametrize("line", [
    b"t40", b"t4028", b"t40G8" + b"00" * 8, b"t4029" + b"00" * 9, b"t8002", b"T2000000000",
    b"t40210011", b"t4021001", b"t402100EA60", b"x123", b"t4021ZZ",
])
def test_bad_frame_lines_raise_protocol_error(line):
    with pytest.raises(ProtocolError):
        lawicel.parse_frame(line)


def test_host_decoder_replies_and_frames():
    dec = lawicel.HostDecoder()
    events = dec.feed(b"\r\a" b"z\rZ\r" b"FA4\r" b"V1013\r" b"v0107\r" b"NSG01\r"
                      b"t1230\r" b"garbage\r")
    kinds = [e.kind if isinstance(e, lawicel.Reply) else "frame" for e in events]
    assert kinds == ["ok", "error", "tx_ack", "tx_ack", "status", "version",
                     "detailed_version", "serial", "frame"]
    assert events[4].status_flags == 0xA4
    assert lawicel.flag_names(0xA4) == ("error_warning", "error_passive", "bus_error")
    assert dec.bad_lines == 1 and dec.skipped_bytes == len(b"garbage\r")


@given(st.lists(frames(), max_size=20), st.lists(st.none() | st.integers(0, 59999),
                                                  min_size=20, max_size=20))
def test_round_trip(fs, stamps):
    wire = b"".join(lawicel.encode_frame(f, s) for f, s in zip(fs, stamps, strict=False))
    events = lawicel.HostDecoder().feed(wire)
    assert [e.frame for e in events] == fs
    assert [e.timestamp_ms for e in events] == stamps[: len(fs)]
    commands = lawicel.CommandDecoder().feed(b"".join(lawicel.encode_frame(f) for f in fs))
    assert [c.frame for c in commands] == fs


@settings(max_examples=300)
@given(st.binary(max_size=300))
def test_random_bytes_never_raise(data):
    dec = lawicel.HostDecoder()
    events = dec.feed(data)
    dec.flush()
    assert dec.frames == sum(isinstance(e, lawicel.FrameEvent) for e in events)
    assert dec.skipped_bytes <= len(data)
    lawicel.CommandDecoder().feed(data)


@given(st.lists(frames(), min_size=1, max_size=10), st.data())
def test_any_split_gives_the_same_events(fs, data):
    wire = b"".join(lawicel.encode_frame(f) for f in fs)
    cut = data.draw(st.integers(0, len(wire)))
    dec = lawicel.HostDecoder()
    events = dec.feed(wire[:cut]) + dec.feed(wire[cut:])
    assert [e.frame for e in events] == fs


@given(st.lists(frames(), min_size=2, max_size=10), st.data())
def test_bit_flips_are_counted_and_later_lines_survive(fs, data):
    lines = [lawicel.encode_frame(f) for f in fs]
    i = data.draw(st.integers(0, len(lines) - 2))
    bad = bytearray(lines[i])
    pos = data.draw(st.integers(0, len(bad) - 2))  # a flipped CR also takes the next line
    bad[pos] ^= 1 << data.draw(st.integers(0, 7))
    dec = lawicel.HostDecoder()
    events = dec.feed(b"".join(lines[:i]) + bytes(bad) + b"".join(lines[i + 1:]))
    got = [e.frame for e in events if isinstance(e, lawicel.FrameEvent)]
    assert got[:i] == fs[:i]
    assert got[len(got) - (len(fs) - i - 1):] == fs[i + 1:]  # resynchronised after it
    assert len(got) <= len(fs)
    # LAWICEL has no checksum: a flip may pass as other data, or as a reply ('t' → 'v').
    replies = sum(isinstance(e, lawicel.Reply) for e in events)
    assert len(got) + dec.bad_lines + replies >= len(fs)


def test_flipped_terminator_loses_at_most_the_next_line():
    lines = [lawicel.encode_frame(CanFrame(n, bytes([n]))) for n in range(4)]
    damaged = lines[1][:-1] + b"\x0c"
    events = lawicel.HostDecoder().feed(lines[0] + damaged + lines[2] + lines[3])
    assert [e.frame.arbitration_id for e in events] == [0, 3]


def test_truncated_stream_keeps_tail_until_flush():
    wire = lawicel.encode_frame(CanFrame(0x402, bytes(8)))
    dec = lawicel.HostDecoder()
    assert dec.feed(wire[:-1]) == [] and dec.buffered == len(wire) - 1
    assert dec.flush() == len(wire) - 1 and dec.skipped_bytes == len(wire) - 1


def test_overlong_line_is_dropped_then_resync():
    dec = lawicel.HostDecoder()
    events = dec.feed(b"t" + b"0" * 200 + b"\rt1230\r")
    assert [e.frame.arbitration_id for e in events] == [0x123]
    assert dec.stats()["errors"]["overlong_line"] == 1


def test_command_decoder_reads_python_can_start_up():
    cmds = lawicel.CommandDecoder().feed(b"C\rS6\r\rO\rO\rF\rZ1\rM00000000\rmFFFFFFFF\rS\rq\r")
    assert [c.kind for c in cmds] == ["C", "S", "", "O", "O", "F", "Z", "M", "m", "invalid",
                                      "invalid"]
    assert cmds[1].value == 6 and cmds[8].value == 0xFFFF_FFFF


def test_reply_encoders():
    assert lawicel.status_reply(0x80) == b"F80\r"
    assert lawicel.version_reply(10, 13) == b"V1013\r"
    assert lawicel.serial_reply("SG01") == b"NSG01\r"
    assert lawicel.tx_ack(True) == b"Z\r" and lawicel.tx_ack(False) == b"z\r"
    with pytest.raises(ValueError):
        lawicel.serial_reply("toolong")


def test_timestamp_unwrapper_handles_wraps_and_long_silences():
    u = lawicel.TimestampUnwrapper()
    ms = 1_000_000
    assert u.unwrap(59_000, 0) == 59_000
    assert u.unwrap(1_000, 2_000 * ms) == 61_000  # wrapped once
    assert u.unwrap(2_000, (2_000 + 121_000) * ms) == 182_000  # two silent minutes


@settings(max_examples=500)
@given(st.one_of(
    st.binary(max_size=32),
    st.builds(lambda f, s: lawicel.encode_frame(f, s)[:-1], frames(),
              st.none() | st.integers(0, 59999)),
    st.builds(lambda head, body: head + body, st.sampled_from([b"t", b"T", b"r", b"R"]),
              st.text("0123456789ABCDEFabcdefG ", max_size=30).map(str.encode)),
), st.booleans())
def test_fast_parse_path_agrees_with_the_checked_path(line, allow_timestamp):
    """parse_frame's fast path gives what the step-by-step checks give, or they raise."""
    try:
        expected = lawicel._parse_frame_checked(line, allow_timestamp)
    except ProtocolError:
        with pytest.raises(ProtocolError):
            lawicel.parse_frame(line, allow_timestamp=allow_timestamp)
        return
    assert lawicel.parse_frame(line, allow_timestamp=allow_timestamp) == expected


@settings(max_examples=300)
@given(st.lists(st.one_of(frames().map(lawicel.encode_frame),
                          st.binary(max_size=60),
                          st.sampled_from([b"\r", b"\a", b"z\r", b"F04\r", b"x" * 50 + b"\r"])),
                max_size=12),
       st.data())
def test_split_gives_what_byte_by_byte_feeding_gives(pieces, data):
    """The splitter's whole-buffer fast path and its general path agree, on any cut."""
    wire = b"".join(pieces)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(wire)), max_size=4)))
    chunked, one_by_one = lawicel.HostDecoder(), lawicel.HostDecoder()
    got, want = [], []
    for a, b in zip([0, *cuts], [*cuts, len(wire)], strict=True):
        got += chunked.feed(wire[a:b])
    for i in range(len(wire)):
        want += one_by_one.feed(wire[i:i + 1])
    assert got == want
    assert chunked.stats() == one_by_one.stats() and chunked.buffered == one_by_one.buffered


def test_adapter_clock_maps_stamps_onto_the_host_clock():
    clock = lawicel.AdapterClock()
    # the adapter's counter is at 59 990 ms when the host clock reads 100 s; frames take
    # 1..3 ms to be read. The lower envelope gives the offset within the smallest delay.
    times = []
    for i in range(200):  # 10 ms apart, across the 60 000 ms wrap
        stamp = (59_990 + 10 * i) % lawicel.TIMESTAMP_WRAP_MS
        rx = 100.0 + 0.010 * i
        read = rx + 0.001 + 0.002 * (i % 3 == 1)
        times.append((clock.host_time(stamp, read), rx, read))
    assert all(t <= read for t, _, read in times)
    assert max(abs(t - rx) for t, rx, _ in times[1:]) < 0.0015
    # read late and in a batch: each keeps its own time
    assert abs(clock.host_time(1_990, 102.5) - 102.0) < 0.0015
    # two silent minutes and more: the host clock says how many wraps went by
    assert abs(clock.host_time(2_000, 222.0 + 0.001) - 222.0) < 0.0015


@pytest.mark.parametrize("ppm", [-200.0, 200.0])
def test_adapter_clock_follows_a_drifting_adapter(ppm):
    clock = lawicel.AdapterClock(window_s=10.0)
    errors = []
    for i in range(6000):  # 60 s of frames every 10 ms, read 0.5..2.5 ms late
        rx = 50.0 + 0.010 * i
        stamp = int(rx * (1 + ppm * 1e-6) * 1000) % lawicel.TIMESTAMP_WRAP_MS
        t = clock.host_time(stamp, rx + 0.0005 + 0.002 * ((i * 7) % 5) / 4)
        errors.append(t - rx)
    # within the ms resolution plus the drift over two windows (200 ppm x 20 s = 4 ms)
    assert max(abs(e) for e in errors[1000:]) < 0.0055, max(errors[1000:])
