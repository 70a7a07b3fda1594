"""The bus: fan-out, a slow sink never blocks a publisher, drops are counted, drain on stop."""

from __future__ import annotations

import threading
import time

from gateway.core.bus import Bus
from gateway.core.record import Record
from tests.polling import wait_for


class FakeSeconds:
    """A monotonic clock that moves only when told to (thread-safe enough for floats)."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += seconds


class ListSink:
    def __init__(self, name: str, gate: threading.Event | None = None,
                 clock: FakeSeconds | None = None, cost_s: float = 0.0):
        self.name = name
        self.gate = gate
        self.clock, self.cost_s = clock, cost_s  # each record moves the fake clock this much
        self.entered = threading.Event()  # set when handle() is first called
        self.got: list[Record] = []
        self.started = self.stopped = False
        self.ticks = 0

    def start(self) -> None:
        self.started = True

    def handle(self, record: Record) -> None:
        self.entered.set()
        if self.gate is not None:
            self.gate.wait()
        if self.clock is not None:
            self.clock.advance(self.cost_s)
        self.got.append(record)

    def tick(self) -> None:
        self.ticks += 1

    def stop(self) -> None:
        self.stopped = True


def _rec(i: int, topic: str = "/env/wind") -> Record:
    return Record(topic, i, {"speed_m_s": float(i)})


def test_fan_out_and_drain_on_stop():
    bus = Bus()
    a, b = ListSink("a"), ListSink("b")
    bus.add_sink(a)
    bus.add_sink(b, topics=["/env/wind"])
    bus.start()
    for i in range(500):
        bus.publish(_rec(i))
    bus.publish(_rec(0, "/env/temperature"))
    bus.stop()
    assert [r.t_ns for r in a.got[:500]] == list(range(500)) and len(a.got) == 501
    assert len(b.got) == 500 and a.stopped and b.stopped


def test_slow_sink_never_blocks_and_drops_are_counted():
    gate = threading.Event()
    bus = Bus(queue_size=10)
    slow, fast = ListSink("slow", gate=gate), ListSink("fast")
    bus.add_sink(slow)
    bus.add_sink(fast, queue_size=10_000)
    bus.start()
    t0 = time.monotonic()
    for i in range(1000):
        bus.publish(_rec(i))
    elapsed = time.monotonic() - t0
    stats = bus.stats()
    assert stats["slow"]["dropped"] >= 1000 - 11
    assert stats["fast"]["dropped"] == 0
    gate.set()
    bus.stop()
    assert len(fast.got) == 1000
    assert len(slow.got) + stats["slow"]["dropped"] == 1000
    assert elapsed < 5  # sanity only: publish returned although the sink was blocked


def test_failing_sink_is_counted_not_fatal():
    class Bad(ListSink):
        def handle(self, record: Record) -> None:
            raise RuntimeError("boom")

    bus = Bus()
    bad, good = Bad("bad"), ListSink("good")
    bus.add_sink(bad)
    bus.add_sink(good)
    bus.start()
    for i in range(5):
        bus.publish(_rec(i))
    bus.stop()
    assert bus.stats()["bad"]["failed"] == 5 and len(good.got) == 5


def test_tick_runs_without_records():
    clock = FakeSeconds()
    bus = Bus(tick_s=0.01, monotonic=clock)
    s = ListSink("s")
    bus.add_sink(s)
    bus.start()
    for n in range(1, 4):
        clock.advance(0.01)
        bus.wake()
        assert wait_for(lambda n=n: s.ticks >= n, 5)
    bus.stop()
    assert s.ticks >= 3


def test_tick_runs_under_constant_load():
    clock = FakeSeconds()
    bus = Bus(tick_s=0.02, monotonic=clock)
    gate = threading.Event()
    s = ListSink("s", gate=gate, clock=clock, cost_s=0.001)  # each record takes 1 ms
    bus.add_sink(s)
    bus.start()
    bus.publish(_rec(0))
    assert s.entered.wait(5)
    for i in range(1, 1001):  # queued behind the first: the queue never empties
        bus.publish(_rec(i))
    gate.set()
    assert wait_for(lambda: len(s.got) == 1001, 10)
    ticks = s.ticks  # 1 s of handling at 1 ms per record: a tick every 20 ms
    bus.stop()
    assert 45 <= ticks <= 51


class BatchSink(ListSink):
    """A sink with handle_many (and, optionally, a linger)."""

    def __init__(self, name: str, linger_s: float = 0.0, fail: bool = False):
        super().__init__(name)
        self.batch_linger_s = linger_s
        self.fail = fail
        self.batches: list[int] = []

    def handle(self, record: Record) -> None:
        raise AssertionError("handle_many should be used")

    def handle_many(self, records: list[Record]) -> None:
        if self.fail:
            raise RuntimeError("boom")
        self.batches.append(len(records))
        self.got.extend(records)


def test_publish_many_keeps_order_and_filters_topics():
    bus = Bus()
    a, b = ListSink("a"), BatchSink("b")
    bus.add_sink(a)
    bus.add_sink(b, topics=["/env/temperature"])
    bus.start()
    for i in range(200):
        bus.publish_many([_rec(i), _rec(i, "/env/temperature")])
    bus.publish_many([])
    bus.stop()
    assert [r.t_ns for r in a.got] == [i for i in range(200) for _ in (0, 1)]
    assert [r.t_ns for r in b.got] == list(range(200))
    assert {r.topic for r in b.got} == {"/env/temperature"}
    assert bus.published == 400 and bus.stats()["b"]["delivered"] == 200


def test_a_lingering_sink_gets_few_large_batches_and_everything():
    bus = Bus(tick_s=0.05)
    s = BatchSink("s", linger_s=0.05)
    bus.add_sink(s)
    bus.start()
    t0 = time.monotonic()
    for i in range(400):  # ~0.4 s of records at 1 kHz
        bus.publish(_rec(i))
        time.sleep(0.001)
    elapsed = time.monotonic() - t0
    bus.stop()
    assert [r.t_ns for r in s.got] == list(range(400))
    assert len(s.batches) <= elapsed / 0.05 + 3  # woken at most once per linger
    assert s.ticks >= 3 and s.stopped


def test_a_lingering_sink_is_woken_early_before_its_queue_fills():
    bus = Bus(queue_size=100)
    s = BatchSink("s", linger_s=10.0)  # would otherwise sleep through everything
    bus.add_sink(s)
    bus.start()
    bus.publish(_rec(-1))
    assert wait_for(lambda: len(s.got) == 1)  # first batch handled: the linger starts
    for i in range(60):
        bus.publish(_rec(i))
    # the half-full queue wakes the thread long before its 10 s linger ends
    assert wait_for(lambda: len(s.got) >= 51, 5)
    bus.stop()
    assert bus.stats()["s"]["dropped"] == 0 and len(s.got) == 61


def test_bound_covers_the_batch_in_hand_and_publish_many_drops_the_excess():
    gate = threading.Event()
    bus = Bus(queue_size=10)
    slow = ListSink("slow", gate=gate)
    bus.add_sink(slow)
    bus.start()
    bus.publish(_rec(0))
    assert slow.entered.wait(5)  # the thread holds record 0, blocked in handle
    bus.publish_many([_rec(i) for i in range(1, 21)])
    stats = bus.stats()["slow"]
    assert stats["dropped"] == 11 and stats["queued"] == 10
    gate.set()
    bus.stop()
    assert [r.t_ns for r in slow.got] == list(range(10))


def test_failing_handle_many_counts_the_batch():
    bus = Bus()
    bad = BatchSink("bad", fail=True)
    bus.add_sink(bad)
    bus.start()
    bus.publish_many([_rec(i) for i in range(5)])
    bus.stop()
    stats = bus.stats()["bad"]
    assert stats["failed"] == 5 and stats["delivered"] == 0


def test_what_a_later_sink_publishes_as_it_stops_reaches_the_earlier_ones():
    bus = Bus(tick_s=0.05)
    logger = ListSink("mcap")

    class Twin(ListSink):
        def stop(self) -> None:  # releases what it held, as the twin sink does
            bus.publish(_rec(99, "/twin/energy"))
            super().stop()

    twin = Twin("twin")
    bus.add_sink(logger)
    bus.add_sink(twin, topics=["/env/wind"])
    bus.start()
    for i in range(5):
        bus.publish(_rec(i))
    bus.stop()
    assert twin.stopped and logger.stopped
    assert [r.t_ns for r in logger.got] == [0, 1, 2, 3, 4, 99]
