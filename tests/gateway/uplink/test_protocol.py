"""The uplink codec: round trips, validation, and hostile bytes (never an exception)."""

from __future__ import annotations

import contextlib
import random
import zlib

import pytest
import zstandard
from hypothesis import given, settings
from hypothesis import strategies as st

from gateway.core.errors import ProtocolError
from gateway.uplink import protocol as p

SEG = "20261213T201500Z-ab12/seg-000001.mcap"
SHA = "ab" * 32

EXAMPLES: list[p.Message] = [
    p.Hello("car1", "s3cret", "boot-1", "sungate 0.1.0", 1 << 20,
            (p.SegmentOffer(SEG, 4096), p.SegmentOffer(SEG.replace("1.mcap", "2.mcap"), 99,
                                                       True, SHA))),
    p.Welcome("cloud-1", 1 << 20, 20.0, {SEG: 1024}, (SEG,), "Welcome back, car1"),
    p.Append(SEG, 1024, bytes(range(256)) * 4),
    p.Ack(SEG, 2048),
    p.Seal(SEG, 4096, SHA),
    p.Sealed(SEG, False, "sha256 mismatch"),
    p.Ping(123),
    p.Pong(123, 456),
    p.Error("auth", "unknown vehicle"),
    p.Error("offset", "APPEND differs from the stored bytes", SEG),
    p.Command("c-1", "set_config", {"key": "logging.flush_interval_s", "value": 0.5}, 10**18),
    p.CommandResult("c-1", True, {"applied": True}),
    p.Hello("car1", "t", compression=("zstd",), recode=p.RECODE_RECIPE),
    p.Welcome("cloud-1", 1 << 20, 20.0, {}, (), "", "zstd", True),
    p.AppendCoded(SEG, 77, (p.Literal(b"head"), p.Recompress(b"x" * 1000, 17, 12345),
                            p.Literal(b""))),
    p.Error("coding", "different zstd", SEG),
]


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip(msg):
    dec = p.FrameDecoder()
    assert dec.feed(p.encode(msg)) == [msg]
    assert dec.error is None and dec.buffered == 0


def test_stream_split_anywhere():
    stream = b"".join(p.encode(m) for m in EXAMPLES)
    for size in (1, 3, 17, 1000):
        dec = p.FrameDecoder()
        got: list[p.Message] = []
        for i in range(0, len(stream), size):
            got += dec.feed(stream[i : i + size])
        assert got == EXAMPLES


def test_length_checked_before_payload_is_buffered():
    dec = p.FrameDecoder(max_frame=1024)
    head = p.HEADER.pack(p.MAGIC, p.VERSION, p.Append.TYPE, 0, 2**32 - 1)
    assert dec.feed(head) == []
    assert "exceeds max_frame" in str(dec.error) and dec.buffered == 0
    with pytest.raises(ProtocolError, match="exceeds max_frame"):
        p.encode(p.Append(SEG, 0, b"x" * 2000), max_frame=1024)


@pytest.mark.parametrize(("msg", "why"), [
    (p.Hello("../../etc"), "bad vehicle id"),
    (p.Ack("../x/seg-000001.mcap", 1), "bad segment key"),
    (p.Seal(SEG, 1, "XYZ"), "sha256"),
    (p.Command("c 1", "ping"), "bad command id"),
])
def test_invalid_fields_fail_the_decoder(msg, why):
    dec = p.FrameDecoder()
    assert dec.feed(p.encode(msg)) == []
    assert why in str(dec.error)


def test_crc_and_magic_and_version():
    frame = bytearray(p.encode(p.Ping(1)))
    frame[10] ^= 1
    dec = p.FrameDecoder()
    assert dec.feed(bytes(frame)) == [] and "CRC" in str(dec.error)
    assert p.FrameDecoder().feed(b"XX" + bytes(p.encode(p.Ping(1))[2:])) == []
    bad_version = bytearray(p.encode(p.Ping(1)))
    bad_version[2] = 9
    dec = p.FrameDecoder()
    dec.feed(bytes(bad_version))
    assert "version 9" in str(dec.error)
    dec.feed(p.encode(p.Ping(2)))  # once failed, it stays failed
    assert dec.frames == 0


def test_append_capacity_fits_max_frame():
    cap = p.append_capacity(SEG, 4096)
    frame = p.encode(p.Append(SEG, 0, b"z" * cap), max_frame=4096)
    assert len(frame) == 4096 + p.OVERHEAD
    assert p.FrameDecoder(max_frame=4096).feed(frame)[0].data == b"z" * cap


@settings(max_examples=300)
@given(st.binary(max_size=2000), st.integers(1, 64))
def test_random_bytes_never_raise(data, chunk):
    dec = p.FrameDecoder(max_frame=4096)
    for i in range(0, len(data), chunk):
        dec.feed(data[i : i + chunk])
    assert dec.buffered <= 4096 + p.OVERHEAD


@settings(max_examples=300)
@given(st.data())
def test_truncation_and_bit_flips_never_yield_a_wrong_message(data):
    stream = b"".join(p.encode(m) for m in EXAMPLES)
    buf = bytearray(stream)
    flips = data.draw(st.lists(st.integers(0, len(buf) * 8 - 1), max_size=4))
    for bit in flips:
        buf[bit // 8] ^= 1 << (bit % 8)
    cut = data.draw(st.integers(0, len(buf)))
    got = p.FrameDecoder().feed(bytes(buf[:cut]))
    # Whatever came out is a prefix of what was sent: CRC-32 catches every ≤ 3-bit error.
    assert got == EXAMPLES[: len(got)]


def test_fuzz_random_frames_with_valid_crc():
    """Frames with a valid CRC but junk payloads: a clean ProtocolError, never a crash."""
    rng = random.Random(4)
    for _ in range(2000):
        ftype = rng.choice(list(p.MESSAGES))
        payload = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 40)))
        if rng.random() < 0.5:
            payload = rng.choice([b"{}", b"[]", b'{"segment": 5}', b'{"t_ns": -1}', b"null",
                                  b'{"vehicle": "car1", "max_frame": 1e99}'])
        head = p.HEADER.pack(p.MAGIC, p.VERSION, ftype, 0, len(payload))
        frame = head + payload + p.TRAILER.pack(zlib.crc32(payload, zlib.crc32(head)))
        dec = p.FrameDecoder()
        dec.feed(frame)
        assert dec.error is not None or dec.frames == 1


# -- protocol 2: compression and APPEND_CODED ------------------------------------------


def _coded(content: bytes) -> p.Recompress:
    frame = zstandard.compress(content, p.RECODE_LEVEL)
    return p.Recompress(content, len(frame), zlib.crc32(frame))


def test_compressed_stream_round_trip_both_streams():
    enc = p.FrameEncoder(p.DEFAULT_LEVEL)
    dec = p.FrameDecoder()
    dec.enable_decompression()
    sent, wire = [], b""
    rng = random.Random(5)
    for i in range(60):
        msg = p.Append(SEG, i, rng.randbytes(rng.randrange(0, 3000)) * rng.randrange(1, 9))
        sent.append(msg)
        wire += enc.encode(msg, max_frame=1 << 20, compress=True, bulk=i % 3 == 0)
        if i % 7 == 0:
            sent.append(p.Ping(i))
            wire += enc.encode(p.Ping(i))
    got = []
    for i in range(0, len(wire), 4093):  # split anywhere
        got += dec.feed(wire[i : i + 4093])
    assert dec.error is None and got == sent
    assert enc.wire_bytes < enc.payload_bytes  # the window spans frames: repeats shrink


def test_compressed_frame_needs_negotiation_and_known_flags():
    frame = p.FrameEncoder(3).encode(p.Ping(1), compress=True)
    dec = p.FrameDecoder()
    assert dec.feed(frame) == [] and "not negotiated" in str(dec.error)
    for flags, why in ((0x0004, "unknown frame flags"), (0x0003, "both zstd streams")):
        head = p.HEADER.pack(p.MAGIC, p.VERSION, p.Ping.TYPE, flags, 2)
        dec = p.FrameDecoder()
        dec.enable_decompression()
        dec.feed(head + b"{}" + p.TRAILER.pack(zlib.crc32(b"{}", zlib.crc32(head))))
        assert why in str(dec.error)


def test_zip_bomb_is_a_limit_error_not_an_allocation():
    """A payload that inflates past max_frame is refused while inflating."""
    enc = p.FrameEncoder(1)
    bomb = p.Append(SEG, 0, b"\0" * (64 << 20))
    z = enc._stream(p.FLAG_ZSTD)
    payload = z.compress(bomb.payload()) + z.flush(zstandard.COMPRESSOBJ_FLUSH_BLOCK)
    assert len(payload) < 1 << 20  # fits a frame on the wire...
    head = p.HEADER.pack(p.MAGIC, p.VERSION, p.Append.TYPE, p.FLAG_ZSTD, len(payload))
    frame = head + payload + p.TRAILER.pack(zlib.crc32(payload, zlib.crc32(head)))
    dec = p.FrameDecoder(max_frame=1 << 20)
    dec.enable_decompression()
    import tracemalloc
    tracemalloc.start()
    try:
        assert dec.feed(frame) == []
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert isinstance(dec.error, p.FrameLimitError) and "inflates" in str(dec.error)
    assert peak < 8 << 20  # ...and never becomes 64 MiB in memory


def test_garbage_compressed_payload_is_a_protocol_error():
    head = p.HEADER.pack(p.MAGIC, p.VERSION, p.Append.TYPE, p.FLAG_ZSTD, 8)
    junk = b"\x28\xb5\x2f\xfd" + b"junk"
    dec = p.FrameDecoder()
    dec.enable_decompression()
    dec.feed(head + junk + p.TRAILER.pack(zlib.crc32(junk, zlib.crc32(head))))
    assert dec.error is not None


def test_compressed_budget_always_fits_the_frame():
    enc = p.FrameEncoder(p.DEFAULT_LEVEL)
    budget = p.compressed_budget(1 << 16)
    data = random.Random(1).randbytes(p.append_capacity(SEG, budget))
    frame = enc.encode(p.Append(SEG, 0, data), max_frame=1 << 16, compress=True)
    assert len(frame) <= (1 << 16) + p.OVERHEAD
    with pytest.raises(p.FrameLimitError):
        enc.encode(p.Append(SEG, 0, data + b"x" * 2000), max_frame=1 << 16, compress=True)


def test_append_coded_expands_exactly_and_refuses_a_different_zstd():
    content = b'{"volts": [1.25, 2.5]}' * 200
    coded = p.AppendCoded(SEG, 8, (p.Literal(b"AB"), _coded(content), p.Literal(b"CD")))
    plain = coded.expand()
    assert plain == p.Append(SEG, 8, b"AB" + zstandard.compress(content, 3) + b"CD")
    assert coded.data_len == len(plain.data)
    wrong = p.AppendCoded(SEG, 8, (p.Recompress(content, coded.pieces[1].out_len, 1),))
    with pytest.raises(p.CodingError, match="different zstd"):
        wrong.expand()
    with pytest.raises(p.FrameLimitError):
        coded.expand(max_data=10)


def test_append_coded_claiming_huge_output_is_refused_at_parse():
    piece = p.Recompress(b"x", 2**32 - 1, 0)
    payload = p.AppendCoded(SEG, 0, (piece,) * 8).payload()
    with pytest.raises(p.FrameLimitError):
        p.AppendCoded.parse(payload)


_pieces = st.lists(st.one_of(st.binary(max_size=300).map(p.Literal),
                             st.binary(max_size=300).map(_coded)), max_size=6)


@settings(max_examples=150, deadline=None)
@given(_pieces, st.integers(0, 2**40), st.data())
def test_append_coded_fuzz_round_trip_and_corruption(pieces, offset, data):
    msg = p.AppendCoded(SEG, offset, tuple(pieces))
    enc = p.FrameEncoder(p.DEFAULT_LEVEL)
    frame = enc.encode(msg, max_frame=1 << 20, compress=data.draw(st.booleans()))
    dec = p.FrameDecoder()
    dec.enable_decompression()
    assert dec.feed(frame) == [msg]
    assert msg.expand().data == b"".join(
        x.data if isinstance(x, p.Literal) else zstandard.compress(x.content, 3)
        for x in pieces)
    # truncated or altered payloads (valid CRC): an error or a message, never a crash
    payload = bytearray(msg.payload())
    cut = data.draw(st.integers(0, len(payload)))
    for i in data.draw(st.lists(st.integers(0, max(0, cut - 1)), max_size=3)):
        if cut:
            payload[i] ^= 0xFF
    try:
        got = p.AppendCoded.parse(bytes(payload[:cut]))
        with contextlib.suppress(ProtocolError):
            got.expand()
    except ProtocolError:
        pass


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=3000), st.integers(1, 64))
def test_random_bytes_never_raise_with_decompression(data, chunk):
    dec = p.FrameDecoder(max_frame=4096)
    dec.enable_decompression()
    for i in range(0, len(data), chunk):
        dec.feed(data[i : i + chunk])
    assert dec.buffered <= 4096 + p.OVERHEAD


# -- the client's MCAP coder (gateway/uplink/coding.py) ----------------------------------


def _mcap_segment(tmp_path, flushes: int = 12) -> bytes:
    """A real zstd MCAP segment of the logger, flushed ``flushes`` times (one chunk each)."""
    from gateway.core.record import Record
    from gateway.mcaplog.sink import McapSink
    from tests.fake_time import FakeTime

    ft = FakeTime()
    sink = McapSink(tmp_path, "car1", "20261213T100000Z-aaaa", clock=ft.clock(),
                    flush_interval_s=1.0)
    sink.start()
    rng = random.Random(3)
    for _ in range(flushes):
        for i in range(200):
            sink.handle(Record("/daq/volts", ft.time_ns() + i, {
                "first_index": i, "rate_hz": 200.0, "channels": list(range(16)),
                "volts": [[round(rng.gauss(2.5, 0.01), 5) for _ in range(16)]]}))
        ft.advance(1.0)
        sink.tick()
    sink.stop()
    (seg,) = sorted((tmp_path / "car1").glob("*/seg-*.mcap"))
    return seg.read_bytes()


def test_coder_ships_an_mcap_segment_byte_identical_in_any_pieces(tmp_path):
    from gateway.uplink.coding import McapCoder

    data = _mcap_segment(tmp_path)
    rng = random.Random(8)
    for budget, max_step in ((1 << 20, 60_000), (8_000, 5_000), (1 << 20, 333)):
        coder, off, out, wire = McapCoder(), 0, bytearray(), 0
        enc = p.FrameEncoder(p.DEFAULT_LEVEL)
        dec = p.FrameDecoder(max_frame=1 << 20)
        dec.enable_decompression()
        while off < len(data):
            n = min(len(data) - off, rng.randint(1, max_step),
                    McapCoder.literal_capacity(SEG, budget))
            pieces, covered = coder.pieces(SEG, off, data[off : off + n],
                                           lambda o, k: data[o : o + k], budget)
            assert 0 < covered <= n
            msg = p.AppendCoded(SEG, off, pieces)
            assert len(msg.payload()) <= budget
            frame = enc.encode(msg, max_frame=1 << 20, compress=True)
            wire += len(frame)
            (got,) = dec.feed(frame)
            expanded = got.expand()
            assert expanded.offset == off and expanded.data == data[off : off + covered]
            out += expanded.data
            off += covered
        assert bytes(out) == data
        if max_step == 60_000:  # whole chunks fit: they went as their content
            assert coder.recoded_chunks >= 3 and coder.literal_chunks == 0
            assert wire < len(data) * 0.8


def test_coder_sends_other_bytes_literal(tmp_path):
    from gateway.uplink.coding import McapCoder

    data = random.Random(2).randbytes(50_000)
    coder = McapCoder()
    pieces, covered = coder.pieces(SEG, 0, data, lambda o, k: data[o : o + k], 1 << 20)
    assert covered == len(data) and pieces == (p.Literal(data),)
    assert coder.recoded_chunks == 0


def test_successive_connections_share_one_zstd_context_per_stream(monkeypatch):
    """Each connection's encoder starts new streams on the kept contexts: two contexts
    (live, bulk) over 40 connections, and every connection decodes on its own."""
    made: list[object] = []
    real = zstandard.ZstdCompressor

    def counting(*args, **kwargs):
        made.append(z := real(*args, **kwargs))
        return z

    monkeypatch.setattr(zstandard, "ZstdCompressor", counting)
    contexts = p.ZstdContexts()
    rng = random.Random(8)
    for conn in range(40):
        enc = p.FrameEncoder(p.DEFAULT_LEVEL, contexts=contexts)
        dec = p.FrameDecoder()
        dec.enable_decompression()
        sent = [p.Append(SEG, i, rng.randbytes(200) * 20) for i in range(3)]
        wire = b"".join(enc.encode(m, max_frame=1 << 20, compress=True, bulk=i == conn % 3)
                        for i, m in enumerate(sent))
        assert dec.feed(wire) == sent and dec.error is None
        enc.close()
    assert len(made) == 2 and len(contexts) == 2
