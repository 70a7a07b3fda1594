"""The uplink session state machines, without sockets: resume, window, seal, eviction,
commands, and a whole car ↔ cloud exchange over a link that drops."""

from __future__ import annotations

import hashlib
import random
from dataclasses import dataclass
from pathlib import Path

from hypothesis import given, settings
from hypothesis import strategies as st

from gateway.uplink import protocol as p
from gateway.uplink.session import (
    MAX_OFFERS,
    Admit,
    Answered,
    AppendPlan,
    CarSession,
    Close,
    CloudPolicy,
    CloudSession,
    Confirm,
    RunCommand,
    Send,
    Store,
    Verify,
    authenticate,
)

VEHICLE = "car1"
SESSION = Path("data/car1/20261218T160000Z-ab12")


def _path(i: int) -> Path:
    return SESSION / f"seg-{i:06d}.mcap"


def _key(i: int) -> str:
    return f"{SESSION.name}/seg-{i:06d}.mcap"


def _hello(car: CarSession, **kw: object) -> p.Hello:
    base: dict = dict(token="t", boot_id="b", software="sungate test", max_frame=1 << 20,
                      compression=True, recode=True)
    base.update(kw)
    return car.hello(**base)


def _cap(n: int):
    return lambda _key: n


# -- the car's side -----------------------------------------------------------------------

def test_hello_offers_the_live_segment_first_then_the_backlog_oldest_first():
    car = CarSession(VEHICLE)
    car.track(_path(2), 500, True, "aa")
    car.track(_path(1), 300, True, "bb")
    car.track(_path(3), 100, False, None, live=True)
    hello = _hello(car)
    assert [o.segment for o in hello.segments] == [_key(3), _key(1), _key(2)]
    assert hello.segments[0].sha256 is None and hello.segments[1].sha256 == "bb"
    assert hello.compression == (p.COMPRESSION_ZSTD,) and hello.recode == p.RECODE_RECIPE


def test_hello_offers_at_most_max_offers():
    car = CarSession(VEHICLE)
    for i in range(1, MAX_OFFERS + 11):
        car.track(_path(i), 10, True, "aa")
    assert len(_hello(car).segments) == MAX_OFFERS


def test_resume_starts_at_the_cloud_length_and_a_complete_segment_is_confirmed():
    car = CarSession(VEHICLE)
    car.track(_path(1), 1000, True, "d1")
    car.track(_path(2), 800, False, None, live=True)
    _hello(car)
    actions = car.handshake(p.Welcome(segments={_key(1): 1000, _key(2): 300},
                                      complete=(_key(1),)))
    assert actions == [Confirm(_key(1), _path(1), "d1")]
    assert car.connected
    car.confirmed(_key(1))
    plan = car.next_append(_cap(10_000))
    assert plan == AppendPlan(_key(2), _path(2), 300, 500, False)


def test_a_refused_handshake_closes_with_the_reason():
    car = CarSession(VEHICLE)
    [close] = car.handshake(p.Error("auth", "wrong token"))
    assert isinstance(close, Close) and "auth: wrong token" in close.reason
    [close] = car.handshake(p.Ack("x/seg-000001.mcap", 1))
    assert isinstance(close, Close) and "expected WELCOME" in close.reason


def test_the_window_bounds_bytes_in_flight_and_acks_open_it():
    car = CarSession(VEHICLE, window_bytes=1000)
    car.track(_path(1), 5000, False, None, live=True)
    car.handshake(p.Welcome())
    sizes = []
    while (plan := car.next_append(_cap(300))) is not None:
        sizes.append(plan.n)
        car.appended(plan.key, plan.n)
    assert sizes == [300, 300, 300, 100] and car.inflight() == 1000
    assert car.receive(p.Ack(_key(1), 600), 0) == [] and car.healthy
    assert car.inflight() == 400 and car.acked_bytes == 600
    plan = car.next_append(_cap(300))
    assert plan is not None and plan.offset == 1000 and plan.n == 300
    car.receive(p.Ack(_key(1), 100), 0)  # an older ACK moves nothing back
    assert car.segments[_key(1)].acked == 600


def test_bytes_in_flight_at_a_reconnect_are_sent_again_from_the_cloud_length():
    car = CarSession(VEHICLE)
    car.track(_path(1), 1000, False, None, live=True)
    car.handshake(p.Welcome())
    plan = car.next_append(_cap(1000))
    assert plan is not None
    car.appended(plan.key, plan.n)
    car.disconnected()
    assert not car.connected
    _hello(car)
    car.handshake(p.Welcome(segments={_key(1): 400}))
    plan = car.next_append(_cap(1000))
    assert plan is not None and (plan.offset, plan.n) == (400, 600)


def test_seal_goes_once_when_everything_is_acked_and_sealed_ok_confirms():
    car = CarSession(VEHICLE)
    car.track(_path(1), 100, True, "d1")
    car.handshake(p.Welcome())
    assert car.next_seal() is None  # nothing acked yet
    plan = car.next_append(_cap(1000))
    assert plan is not None
    car.appended(plan.key, plan.n)
    car.receive(p.Ack(_key(1), 100), 0)
    assert car.next_seal() == p.Seal(_key(1), 100, "d1")
    assert car.next_seal() is None
    assert car.receive(p.Sealed(_key(1), True), 0) == [Confirm(_key(1), _path(1), "d1")]
    assert not car.drained(True)
    car.confirmed(_key(1))
    assert car.drained(True) and not car.drained(False) and car.pending() == []
    assert car.status()["segments_confirmed"] == 1


def test_a_refused_seal_and_a_cloud_copy_longer_than_the_car_are_conflicts():
    car = CarSession(VEHICLE)
    car.track(_path(1), 100, True, "d1")
    car.track(_path(2), 100, True, "d2")
    car.handshake(p.Welcome(segments={_key(2): 150}))
    assert "holds 150 B" in car.segments[_key(2)].conflict
    car.receive(p.Sealed(_key(1), False, "sha256 differs"), 0)
    assert "sha256 differs" in car.segments[_key(1)].conflict
    assert car.pending() == [] and len(car.status()["conflicts"]) == 2


def test_a_short_file_is_a_conflict_and_is_not_shipped_again():
    car = CarSession(VEHICLE)
    car.track(_path(1), 100, True, "d1")
    car.handshake(p.Welcome())
    plan = car.next_append(_cap(1000))
    assert plan is not None
    car.short_read(plan.key, 40)
    assert "shorter (40 B)" in car.segments[_key(1)].conflict
    assert car.next_append(_cap(1000)) is None


def test_catching_up_uses_the_bulk_stream():
    car = CarSession(VEHICLE, bulk_threshold_bytes=1000)
    car.track(_path(1), 5000, True, "d1")
    car.handshake(p.Welcome())
    plan = car.next_append(_cap(4500))
    assert plan is not None and plan.bulk
    car.appended(plan.key, plan.n)
    plan = car.next_append(_cap(4500))
    assert plan is not None and not plan.bulk  # 500 B behind


def test_errors_pings_and_commands_from_the_cloud():
    car = CarSession(VEHICLE)
    car.track(_path(1), 100, False, None, live=True)
    car.handshake(p.Welcome())
    assert car.receive(p.Ping(5), 9) == [Send(p.Pong(5, 9))]
    car.receive(p.Pong(1_000_000, 0), 3_000_000)
    assert car.rtt_ms == 2.0
    cmd = p.Command("c1", "ping")
    assert car.receive(cmd, 0) == [RunCommand(cmd)]
    for _ in range(3):
        [close] = car.receive(p.Error("offset", "bad offset", _key(1)), 0)
        assert isinstance(close, Close)
    assert "keeps refusing" in car.segments[_key(1)].conflict
    car.receive(p.Error("coding", "cannot re-create"), 0)
    assert car.recode_refused and _hello(car).recode == ""
    [close] = car.receive(p.Hello(VEHICLE), 0)
    assert isinstance(close, Close) and "unexpected Hello" in close.reason


# -- the cloud's side ---------------------------------------------------------------------

POLICY = CloudPolicy(tokens={VEHICLE: "s3cret"}, heartbeat_s=5.0, prompt="hi")


def test_only_an_authenticated_hello_is_admitted():
    s = CloudSession(POLICY)
    [close] = s.receive(p.Ping(1), 0)
    assert isinstance(close, Close) and close.refusal == p.Error(
        "protocol", "expected HELLO, got Ping") and s.state == "closed"
    for hello, why in ((p.Hello(VEHICLE, "nope"), "wrong token"),
                       (p.Hello("car2", "s3cret"), "unknown vehicle"),
                       (p.Hello(VEHICLE, None), "wrong token")):
        [close] = CloudSession(POLICY).receive(hello, 0)
        assert isinstance(close, Close) and close.refusal is not None
        assert close.refusal.code == "auth" and why in close.refusal.reason
    s = CloudSession(POLICY)
    hello = p.Hello(VEHICLE, "s3cret")
    assert s.receive(hello, 0) == [Admit(hello)] and s.vehicle == VEHICLE


def test_a_client_certificate_stands_for_the_token_when_it_names_the_vehicle():
    cert = {"subject": ((("commonName", "car1"),),), "subjectAltName": (("DNS", "car1"),)}
    assert authenticate(POLICY, p.Hello(VEHICLE, None), cert) == ""
    assert "does not match" in authenticate(POLICY, p.Hello("car2", None), cert)
    assert authenticate(CloudPolicy(), p.Hello("any-car", None)) == ""


def test_welcome_reports_lengths_complete_segments_and_compression():
    s = CloudSession(POLICY)
    s.receive(p.Hello(VEHICLE, "s3cret", compression=("zstd",), recode=p.RECODE_RECIPE), 0)
    [close] = CloudSession(POLICY).receive(p.Append("k", 0, b""), 0)
    assert isinstance(close, Close)
    w = s.welcome({"a/seg-000001.mcap": 100, "a/seg-000002.mcap": 50,
                   "a/seg-000003.mcap": 0},
                  {"a/seg-000001.mcap": 100, "a/seg-000002.mcap": 80})
    assert w.segments == {"a/seg-000001.mcap": 100, "a/seg-000002.mcap": 50}
    assert w.complete == ("a/seg-000001.mcap",)  # 2's copy is short of its sealed length
    assert w.compression == "zstd" and w.recode and w.prompt == "hi" and s.zstd
    plain = CloudSession(CloudPolicy(compression=False))
    plain.receive(p.Hello(VEHICLE, compression=("zstd",), recode=p.RECODE_RECIPE), 0)
    w = plain.welcome({}, {})
    assert w.compression == "" and not w.recode and not plain.zstd


def _open_session() -> CloudSession:
    s = CloudSession(POLICY)
    s.receive(p.Hello(VEHICLE, "s3cret"), 0)
    s.welcome({}, {})
    return s


def test_an_open_session_stores_verifies_answers_and_pongs():
    s = _open_session()
    append = p.Append("a/seg-000001.mcap", 0, b"abc")
    assert s.receive(append, 0) == [Store(append)]
    assert s.stored(append.segment, 3) == Send(p.Ack(append.segment, 3))
    seal = p.Seal(append.segment, 3, "d")
    assert s.receive(seal, 0) == [Verify(seal)]
    assert s.verified(seal, "") == Send(p.Sealed(append.segment, True, ""))
    assert s.verified(seal, "length differs") == Send(
        p.Sealed(append.segment, False, "length differs"))
    result = p.CommandResult("c1", True, {})
    assert s.receive(result, 0) == [Answered(result)]
    assert s.receive(p.Ping(7), 11) == [Send(p.Pong(7, 11))]
    assert s.receive(p.Pong(1, 2), 0) == []
    [close] = s.receive(p.Welcome(), 0)
    assert isinstance(close, Close) and close.refusal is not None
    assert close.refusal.code == "protocol"


def test_an_evicted_session_may_not_write():
    s = _open_session()
    close = s.evict()
    assert close.refusal == p.Error("busy", "evicted by a newer connection")
    assert s.evicted
    s.state = "open"  # even if its loop reads one more frame
    assert s.receive(p.Append("a/seg-000001.mcap", 0, b"x"), 0) == [Close("evicted")]
    assert s.receive(p.Seal("a/seg-000001.mcap", 1, "d"), 0) == []


def test_timeouts_and_bad_frames_are_refused_with_the_right_code():
    s = CloudSession(POLICY)
    close = s.timed_out(10)
    assert close.refusal is not None and close.refusal.code == "limit"
    assert "no HELLO" in close.refusal.reason
    close = CloudSession(POLICY).frame_error(p.ProtocolError("bad crc"))
    assert close.refusal is not None and "bad HELLO frame" in close.refusal.reason
    s = _open_session()
    close = s.frame_error(p.FrameLimitError("too big"))
    assert close.refusal is not None and close.refusal.code == "limit"
    close = _open_session().timed_out(60)
    assert close.refusal is not None and "nothing received for 60 s" in close.refusal.reason


@dataclass
class _Pending:
    id: str
    kind: str = "ping"
    args: dict | None = None
    expires_ns: int | None = None


def test_commands_are_sent_once_then_again_only_after_the_resend_interval():
    s = _open_session()
    pending = [_Pending("c1", args={}), _Pending("c2", args={})]
    assert [c.id for c in s.commands_due(pending, 100.0)] == ["c1", "c2"]
    assert s.commands_due(pending, 105.0) == []
    assert [c.id for c in s.commands_due(pending, 110.0)] == ["c1", "c2"]
    assert [c.id for c in s.commands_due([_Pending("c3", args={})], 110.5)] == ["c3"]


# -- both sides over a link that drops ---------------------------------------------------

class _Cloud:
    """A cloud receiver without I/O: the session of each connection and dicts for files."""

    def __init__(self) -> None:
        self.files: dict[str, bytearray] = {}
        self.complete: dict[str, int] = {}
        self.srv = CloudSession(CloudPolicy())
        self.wire = p.FrameDecoder()
        self.frames_left = 0

    def connect(self, frames: int) -> None:
        """A new connection that breaks after ``frames`` frames from the car."""
        self.srv, self.wire, self.frames_left = CloudSession(CloudPolicy()), \
            p.FrameDecoder(), frames

    def deliver(self, msg: p.Message) -> list[p.Message]:
        """Car → cloud through the codec; the cloud's answers."""
        if self.frames_left <= 0:
            raise ConnectionError
        self.frames_left -= 1
        [got] = self.wire.feed(p.encode(msg))
        answers: list[p.Message] = []
        for a in self.srv.receive(got, 0):
            if isinstance(a, Admit):
                lengths = {o.segment: len(self.files.get(o.segment, b""))
                           for o in a.hello.segments}
                answers.append(self.srv.welcome(lengths, self.complete))
            elif isinstance(a, Store):
                assert isinstance(a.append, p.Append)
                answers.append(self._store(a.append))
            elif isinstance(a, Verify):
                data = bytes(self.files.get(a.seal.segment, b""))
                ok = len(data) == a.seal.length and \
                    hashlib.sha256(data).hexdigest() == a.seal.sha256
                if ok:
                    self.complete[a.seal.segment] = a.seal.length
                answers.append(self.srv.verified(a.seal, "" if ok else "differs").message)
        return answers

    def _store(self, append: p.Append) -> p.Message:
        # the storage rule: an APPEND at the stored length extends it; one below it is a
        # resend and must match what is there; one beyond it would leave a gap
        copy = self.files.setdefault(append.segment, bytearray())
        assert append.offset <= len(copy), "a gap"
        overlap = len(copy) - append.offset
        assert copy[append.offset:] == append.data[:overlap]
        copy[append.offset:append.offset + len(append.data)] = append.data
        return self.srv.stored(append.segment, len(copy)).message


def _exchange(car_files: dict[str, bytes], cuts: list[int], capacity: int,
              window: int) -> tuple[dict[str, bytearray], int]:
    """Ship ``car_files`` (all sealed) through encoded frames; the link drops after the
    frame counts in ``cuts``, losing what was in flight. Returns the cloud's copies and the
    connections it took."""
    car = CarSession(VEHICLE, window_bytes=window)
    for i, data in enumerate(car_files.values(), 1):
        car.track(_path(i), len(data), True, hashlib.sha256(data).hexdigest())
    by_key = {_key(i): data for i, data in enumerate(car_files.values(), 1)}
    cloud = _Cloud()
    connections = 0
    budget = iter(cuts)
    while not car.drained(True):
        connections += 1
        assert connections < 50
        cloud.connect(next(budget, 1 << 30))
        try:
            answers = cloud.deliver(_hello(car, compression=False, recode=False))
            for a in car.handshake(answers[0]):
                assert isinstance(a, Confirm)
                car.confirmed(a.key)
            while True:
                if (plan := car.next_append(_cap(capacity))) is not None:
                    data = by_key[plan.key][plan.offset:plan.offset + plan.n]
                    out = cloud.deliver(p.Append(plan.key, plan.offset, data))
                    car.appended(plan.key, plan.n)
                elif (seal := car.next_seal()) is not None:
                    out = cloud.deliver(seal)
                else:
                    break
                for msg in out:
                    for a in car.receive(msg, 0):
                        assert isinstance(a, Confirm)
                        car.confirmed(a.key)
        except ConnectionError:
            pass
        car.disconnected()
    return cloud.files, connections


@settings(max_examples=60, deadline=None)
@given(sizes=st.lists(st.integers(0, 3000), min_size=1, max_size=4),
       cuts=st.lists(st.integers(1, 12), max_size=6),
       capacity=st.integers(64, 1500), window=st.integers(256, 4000),
       seed=st.integers(0, 2**32 - 1))
def test_a_link_that_drops_anywhere_ends_with_identical_copies(sizes, cuts, capacity,
                                                               window, seed):
    rng = random.Random(seed)
    files = {f"f{i}": rng.randbytes(n) for i, n in enumerate(sizes)}
    cloud, connections = _exchange(files, cuts, capacity, window)
    for i, data in enumerate(files.values(), 1):
        assert bytes(cloud.get(_key(i), b"")) == data
    assert connections <= len(cuts) + 1
