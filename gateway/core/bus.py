"""Fan-out of records to sinks through bounded queues: a slow sink never blocks a driver.

Each sink gets its own queue and thread. ``publish`` never waits: when a sink's queue is
full the record is dropped for that sink and counted, and the count is reported on
``/gateway/health``. The thread takes everything queued in one go; a sink with a
``handle_many(records)`` method gets that batch in one call, and a sink with a
``batch_linger_s`` attribute (the MCAP logger: its data reaches disk only at its next
flush anyway) is woken for records at most that often (read after every batch, so it may
change), so records cost no thread wake-up each.

Time (ticks, lingers) comes from an injected ``monotonic`` (seconds; host time by
default), so tests can drive the Bus with a fake clock and :meth:`Bus.wake` it.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Protocol

from gateway.core.record import Record

log = logging.getLogger(__name__)


class Sink(Protocol):
    """Something that consumes records; called from its own thread only.

    Optional: ``handle_many(records)`` (a batch in order; raising counts the whole batch
    as failed) and ``batch_linger_s`` (how long records may wait for the next batch; a
    property may vary it). Ticks still come every ``tick_s`` and deliver what waits.
    """

    name: str

    def start(self) -> None: ...

    def handle(self, record: Record) -> None: ...

    def tick(self) -> None:
        """Called about every ``tick_s`` even when no records arrive (timers, flushes)."""

    def stop(self) -> None: ...


@dataclass(slots=True)
class SinkStats:
    """Counters of one sink's queue."""

    delivered: int = 0
    dropped: int = 0
    failed: int = 0
    high_water: int = 0


class _SinkWorker:
    """One sink's bounded queue and thread.

    The bound covers the records queued plus the batch being handled, so a stuck sink
    holds at most ``maxsize`` records.
    """

    def __init__(self, sink: Sink, maxsize: int, tick_s: float, topics: frozenset[str] | None,
                 monotonic: Callable[[], float] = time.monotonic):
        self.sink = sink
        self._monotonic = monotonic
        self.maxsize = maxsize
        self.stats = SinkStats()
        self.tick_s = tick_s
        self.topics = topics
        self._lingers = hasattr(sink, "batch_linger_s")
        self._handle_many: Callable[[Sequence[Record]], None] | None = getattr(
            sink, "handle_many", None)
        self._lock = threading.Lock()  # producers take the bare lock: C-level, cheap
        self._cond = threading.Condition(self._lock)
        self._items: list[Record] = []
        self._in_flight = 0
        self._wake_at = max(1, maxsize // 2)  # wake a lingering thread before drops start
        self._sleeping = False
        self._lingering = False
        self._stopping = False
        self._next_tick = 0.0
        self.thread = threading.Thread(target=self._run, name=f"sink-{sink.name}", daemon=True)

    def wants(self, topic: str) -> bool:
        return self.topics is None or topic in self.topics

    def offer(self, record: Record) -> None:
        with self._lock:
            items = self._items
            n = len(items)
            if n + self._in_flight >= self.maxsize:
                self.stats.dropped += 1
                return
            items.append(record)
            n += 1
            if n > self.stats.high_water:
                self.stats.high_water = n
            if self._sleeping and (n >= self._wake_at or not self._lingering):
                self._sleeping = False
                self._cond.notify()

    def offer_many(self, records: Sequence[Record]) -> None:
        with self._lock:
            items = self._items
            room = self.maxsize - self._in_flight - len(items)
            if room < len(records):
                self.stats.dropped += len(records) - max(room, 0)
                records = records[:max(room, 0)]
            items.extend(records)
            n = len(items)
            if n > self.stats.high_water:
                self.stats.high_water = n
            if n and self._sleeping and (n >= self._wake_at or not self._lingering):
                self._sleeping = False
                self._cond.notify()

    def linger_s(self) -> float:
        """The sink's ``batch_linger_s`` now (0 when it has none or it is unusable)."""
        try:
            linger = float(getattr(self.sink, "batch_linger_s", 0.0) or 0.0)
        except Exception:  # a failing property must not stop the records
            log.exception("sink %s: batch_linger_s failed", self.sink.name)
            return 0.0
        return min(max(linger, 0.0), 10.0)

    def queued(self) -> int:
        """Records waiting or being handled."""
        with self._lock:
            return len(self._items) + self._in_flight

    def wake(self) -> None:
        """Make the thread look at the time again now (its clock may have jumped)."""
        with self._cond:
            self._cond.notify()

    def request_stop(self) -> None:
        """Ask the thread to handle what is queued now, tick once and end."""
        with self._cond:
            self._stopping = True
            self._cond.notify()

    def _next_batch(self, next_tick: float, linger_until: float) -> tuple[list[Record], bool]:
        """Wait for records, the tick or stop; returns (records, stopping)."""
        cond = self._cond
        with cond:
            while not self._stopping:
                now = self._monotonic()
                if now >= next_tick:
                    break
                n = len(self._items)
                lingering = now < linger_until
                if n and (not lingering or n >= self._wake_at):
                    break
                self._lingering = lingering
                self._sleeping = True
                cond.wait((min(next_tick, linger_until) if lingering else next_tick) - now)
                self._sleeping = False
            batch = self._items
            if batch:
                self._items = []
                self._in_flight = len(batch)
            return batch, self._stopping

    def _run(self) -> None:
        # Ticks come at least every tick_s, also under constant load: timers must fire.
        self._next_tick = self._monotonic() + self.tick_s
        linger_until = 0.0
        while True:
            batch, stopping = self._next_batch(self._next_tick, linger_until)
            if batch:
                self._deliver(batch)
                with self._lock:
                    self._in_flight = 0
                if self._lingers:
                    linger_until = self._monotonic() + self.linger_s()
            if stopping:
                self._tick()
                return
            self._tick_if_due()

    def _tick_if_due(self) -> None:
        now = self._monotonic()
        if now >= self._next_tick:
            self._tick()
            self._next_tick = now + self.tick_s

    def _deliver(self, batch: list[Record]) -> None:
        stats = self.stats
        if self._handle_many is not None:
            try:
                self._handle_many(batch)
                stats.delivered += len(batch)
            except Exception:  # a failing sink must not kill the bus
                stats.failed += len(batch)
                log.exception("sink %s failed on a batch of %d records", self.sink.name,
                              len(batch))
            return
        handle = self.sink.handle
        for record in batch:
            try:
                handle(record)
                stats.delivered += 1
            except Exception:
                stats.failed += 1
                log.exception("sink %s failed on a record", self.sink.name)
            self._tick_if_due()  # a slow sink's batch may last longer than tick_s

    def _tick(self) -> None:
        try:
            self.sink.tick()
        except Exception:
            self.stats.failed += 1
            log.exception("sink %s failed on tick", self.sink.name)


class Bus:
    """Publishes records to every subscribed sink; explicit start/stop."""

    def __init__(self, *, queue_size: int = 10_000, tick_s: float = 0.2,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        self._queue_size = queue_size
        self._tick_s = tick_s
        self._monotonic = monotonic
        self._workers: list[_SinkWorker] = []
        self._lock = threading.Lock()
        self._started = False
        self.published = 0

    def add_sink(
        self, sink: Sink, *, topics: Iterable[str] | None = None, queue_size: int | None = None
    ) -> None:
        """Subscribe ``sink`` to all topics, or to ``topics`` only."""
        worker = _SinkWorker(
            sink,
            queue_size or self._queue_size,
            self._tick_s,
            frozenset(topics) if topics is not None else None,
            self._monotonic,
        )
        with self._lock:
            self._workers = [*self._workers, worker]  # publishers iterate without the lock
            if self._started:
                sink.start()
                worker.thread.start()

    def start(self) -> None:
        """Start every sink, then its thread."""
        with self._lock:
            for w in self._workers:
                w.sink.start()
                w.thread.start()
            self._started = True

    def publish(self, record: Record) -> None:
        """Hand ``record`` to every sink that wants it; never blocks."""
        self.published += 1
        topic = record.topic
        for w in self._workers:
            if w.topics is None or topic in w.topics:
                w.offer(record)

    def publish_many(self, records: Sequence[Record]) -> None:
        """Hand ``records`` (in order) to every sink that wants them; never blocks."""
        if not records:
            return
        self.published += len(records)
        for w in self._workers:
            if w.topics is None:
                w.offer_many(records)
            else:
                wanted = [r for r in records if r.topic in w.topics]
                if wanted:
                    w.offer_many(wanted)

    def wake(self) -> None:
        """Wake every sink thread to re-read the time (after a fake clock moved)."""
        for w in self._workers:
            w.wake()

    def stop(self, timeout_s: float = 10.0) -> None:
        """Let each sink handle what is queued (up to ``timeout_s``), then stop it; the
        last added first, one after the other, so what a sink publishes on its way out
        (the twin's last records) still reaches the sinks added before it (the logger)."""
        with self._lock:
            workers = list(self._workers)
            self._started = False
        for w in reversed(workers):
            w.request_stop()
            if w.thread.is_alive():
                w.thread.join(timeout_s)
                if w.thread.is_alive():
                    log.error("sink %s did not drain in %.1f s", w.sink.name, timeout_s)
            try:
                w.sink.stop()
            except Exception:
                log.exception("sink %s failed to stop", w.sink.name)

    def stats(self) -> dict[str, dict[str, int]]:
        """Per-sink counters for ``/gateway/health``."""
        return {
            w.sink.name: {
                "delivered": w.stats.delivered,
                "dropped": w.stats.dropped,
                "failed": w.stats.failed,
                "queued": w.queued(),
                "high_water": w.stats.high_water,
            }
            for w in self._workers
        }
