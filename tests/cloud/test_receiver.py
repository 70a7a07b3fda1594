"""The receiver at the wire: append rules, idempotent resend, rejections, eviction, HTTP."""

from __future__ import annotations

import json
import socket
import struct
import time
import urllib.request

import pytest

from cloud.catalog import Catalog
from cloud.receiver import ReceiverConfig, ReceiverThread, load_tokens
from gateway.core.errors import ConfigError
from gateway.uplink import protocol as p
from tests.cloud.conftest import SESSION, TOKEN, VEHICLE, receiver_config

KEY = f"{SESSION}/seg-000001.mcap"


class Wire:
    """A raw, blocking protocol client."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=5)
        self.dec = p.FrameDecoder()
        self.pending: list[p.Message] = []

    def send(self, msg: p.Message) -> None:
        self.sock.sendall(p.encode(msg))

    def raw(self, data: bytes) -> None:
        self.sock.sendall(data)

    def recv(self, timeout: float = 5) -> p.Message | None:
        """The next message; None when the peer closed."""
        self.sock.settimeout(timeout)
        while not self.pending:
            try:
                data = self.sock.recv(65536)
            except ConnectionError:
                return None
            if not data:
                return None
            self.pending += self.dec.feed(data)
        return self.pending.pop(0)

    def recv_not_ping(self) -> p.Message | None:
        while True:
            m = self.recv()
            if not isinstance(m, p.Ping):
                return m

    def hello(self, vehicle: str = VEHICLE, token: str | None = TOKEN,
              segments: tuple[p.SegmentOffer, ...] = ()) -> p.Message | None:
        self.send(p.Hello(vehicle, token, "boot", "test", p.DEFAULT_MAX_FRAME, segments))
        return self.recv()

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def wires():
    made: list[Wire] = []
    yield made
    for w in made:
        w.close()


def wire(receiver: ReceiverThread, wires: list[Wire]) -> Wire:
    w = Wire(receiver.port)
    wires.append(w)
    return w


def test_append_rules_and_idempotent_resend(receiver, wires, cloud_dir):
    w = wire(receiver, wires)
    welcome = w.hello(segments=(p.SegmentOffer(KEY, 0),))
    assert isinstance(welcome, p.Welcome) and welcome.segments == {}
    data = bytes(range(256)) * 4
    w.send(p.Append(KEY, 0, data[:600]))
    assert w.recv_not_ping() == p.Ack(KEY, 600)
    w.send(p.Append(KEY, 0, data[:600]))  # identical resend: re-acked, not written
    assert w.recv_not_ping() == p.Ack(KEY, 600)
    w.send(p.Append(KEY, 500, data[500:]))  # overlap + new tail
    assert w.recv_not_ping() == p.Ack(KEY, 1024)
    stored = cloud_dir / VEHICLE / KEY
    assert stored.read_bytes() == data
    w.send(p.Append(KEY, 10, b"\xff" * 10))  # differs from what is stored
    err = w.recv_not_ping()
    assert isinstance(err, p.Error) and err.code == "offset"
    assert stored.read_bytes() == data
    # a fresh connection learns the length; a gap is refused
    w2 = wire(receiver, wires)
    welcome = w2.hello(segments=(p.SegmentOffer(KEY, 1024),))
    assert welcome.segments == {KEY: 1024}
    w2.send(p.Append(KEY, 2000, b"x"))
    err = w2.recv_not_ping()
    assert isinstance(err, p.Error) and err.code == "offset"
    assert stored.stat().st_size == 1024


def test_seal_checks_length_and_digest(receiver, wires, cloud_dir):
    import hashlib

    w = wire(receiver, wires)
    w.hello()
    w.send(p.Append(KEY, 0, b"abc"))
    assert w.recv_not_ping() == p.Ack(KEY, 3)
    w.send(p.Seal(KEY, 3, "0" * 64))
    bad = w.recv_not_ping()
    assert isinstance(bad, p.Sealed) and not bad.ok and "sha256" in bad.reason
    w.send(p.Seal(KEY, 4, hashlib.sha256(b"abc").hexdigest()))
    assert not w.recv_not_ping().ok
    w.send(p.Seal(KEY, 3, hashlib.sha256(b"abc").hexdigest()))
    assert w.recv_not_ping() == p.Sealed(KEY, True, "")
    w2 = wire(receiver, wires)
    welcome = w2.hello(segments=(p.SegmentOffer(KEY, 3, True, "1" * 64),))
    assert welcome.complete == (KEY,)


def _no_state(cloud_dir):
    assert not (cloud_dir / VEHICLE).exists()
    assert not (cloud_dir / "car9").exists()
    cat = Catalog(cloud_dir)
    try:
        assert cat.vehicles() == []
    finally:
        cat.close()


@pytest.mark.parametrize("case", ["wrong_token", "unknown_vehicle", "no_token", "oversized",
                                  "bad_crc", "garbage", "append_first", "slow_handshake",
                                  "bad_vehicle_id"])
def test_rejections_leave_no_state(receiver, wires, cloud_dir, case):
    w = wire(receiver, wires)
    if case == "wrong_token":
        reply = w.hello(token="nope")
    elif case == "unknown_vehicle":
        reply = w.hello(vehicle="car9", token=TOKEN)
    elif case == "no_token":
        reply = w.hello(token=None)
    elif case == "oversized":
        w.raw(p.HEADER.pack(p.MAGIC, p.VERSION, p.Hello.TYPE, 0, 1 << 30))
        reply = w.recv()
    elif case == "bad_crc":
        frame = bytearray(p.encode(p.Hello(VEHICLE, TOKEN)))
        frame[-1] ^= 0xFF
        w.raw(bytes(frame))
        reply = w.recv()
    elif case == "garbage":
        w.raw(b"GET / HTTP/1.1\r\n\r\n")
        reply = w.recv()
    elif case == "append_first":
        w.send(p.Append(KEY, 0, b"data before auth"))
        reply = w.recv()
    elif case == "bad_vehicle_id":
        body = json.dumps({"protocol": 1, "vehicle": "../etc", "token": TOKEN,
                           "max_frame": 1 << 20}).encode()
        head = p.HEADER.pack(p.MAGIC, p.VERSION, p.Hello.TYPE, 0, len(body))
        import zlib
        w.raw(head + body + struct.pack("<I", zlib.crc32(body, zlib.crc32(head))))
        reply = w.recv()
    else:  # slow handshake: half a header, then nothing (timeout is 1 s)
        w.raw(b"SG\x01")
        reply = w.recv(timeout=5)
    assert isinstance(reply, p.Error), reply
    assert reply.code == {"wrong_token": "auth", "unknown_vehicle": "auth", "no_token": "auth",
                          "slow_handshake": "limit"}.get(case, "protocol")
    assert w.recv() is None  # closed
    assert receiver.call(lambda: receiver.receiver.rejections)
    _no_state(cloud_dir)


def test_new_hello_evicts_the_old_connection(receiver, wires):
    old = wire(receiver, wires)
    assert isinstance(old.hello(), p.Welcome)
    new = wire(receiver, wires)
    assert isinstance(new.hello(), p.Welcome)
    err = old.recv_not_ping()
    assert isinstance(err, p.Error) and err.code == "busy"
    new.send(p.Append(KEY, 0, b"hi"))
    assert new.recv_not_ping() == p.Ack(KEY, 2)
    assert receiver.call(receiver.receiver.online) == [VEHICLE]


def test_idle_connection_is_closed(receiver, wires):
    w = wire(receiver, wires)
    assert isinstance(w.hello(), p.Welcome)
    # heartbeat 1 s: nothing sent back for 3 s closes the link (pings arrive meanwhile)
    end = time.monotonic() + 10
    last = None
    while time.monotonic() < end:
        last = w.recv()
        if last is None or isinstance(last, p.Error):
            break
    assert isinstance(last, p.Error) and last.code == "limit"


def test_disk_quota(cloud_dir, wires):
    rt = ReceiverThread(receiver_config(cloud_dir, max_vehicle_bytes=100)).start()
    try:
        w = wire(rt, wires)
        w.hello()
        w.send(p.Append(KEY, 0, b"x" * 80))
        assert w.recv_not_ping() == p.Ack(KEY, 80)
        w.send(p.Append(KEY, 80, b"x" * 40))
        err = w.recv_not_ping()
        assert isinstance(err, p.Error) and err.code == "limit"
    finally:
        rt.stop()


def test_plaintext_refused_off_loopback(cloud_dir):
    from cloud.receiver import Receiver

    with pytest.raises(ConfigError, match="plaintext"):
        Receiver(ReceiverConfig(cloud_dir, host="0.0.0.0"))
    assert not cloud_dir.exists()


def test_tokens_file(tmp_path):
    f = tmp_path / "tokens.toml"
    f.write_text('[vehicles]\ncar1 = "s3cret"\n')
    assert load_tokens(f) == {"car1": "s3cret"}
    f.write_text('[vehicles]\n"../x" = "s"\n')
    with pytest.raises(ConfigError, match="vehicle id"):
        load_tokens(f)


def test_http_api(cloud_dir, wires):
    rt = ReceiverThread(receiver_config(cloud_dir, http_host="127.0.0.1")).start()
    try:
        w = wire(rt, wires)
        w.hello(segments=(p.SegmentOffer(KEY, 10),))
        w.send(p.Append(KEY, 0, b"0123456789"))
        assert w.recv_not_ping() == p.Ack(KEY, 10)
        base = f"http://127.0.0.1:{rt.receiver.http_port}"
        vehicles = json.load(urllib.request.urlopen(f"{base}/api/v1/vehicles", timeout=5))
        assert vehicles[0]["id"] == VEHICLE and vehicles[0]["online"] is True
        segs = json.load(urllib.request.urlopen(
            f"{base}/api/v1/vehicles/{VEHICLE}/segments", timeout=5))
        seg = segs["sessions"][0]["segments"][0]
        assert segs["online"] and seg["length"] == 10
        assert seg["state"] == "caught_up" and seg["key"] == KEY
    finally:
        rt.stop()
