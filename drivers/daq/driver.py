"""The DAQ driver: one thread that runs a backend, times its scans and publishes records.

It opens the configured backend, starts a continuous scan, reads blocks about ten times
a second, places every scan on the gateway clock (``drivers.daq.timing``), converts
volts to engineering units (``drivers.daq.sensors``) and publishes ``/daq/volts`` plus the
engineering topics (``drivers.daq.records``). An overrun, a counter gap, a stall or an
unplug ends the time segment, is recorded as an event (and published on
``/gateway/health`` at once through :attr:`DaqDriver.health_event`), and the scan is
restarted; a replugged board is picked up again with capped backoff, without a restart
of the gateway.
"""

from __future__ import annotations

import base64
import dataclasses
import logging
import threading
from collections.abc import Callable
from typing import Any

import numpy as np

from drivers.counters import DeviceCounters
from drivers.daq import create_backend
from drivers.daq.api import (
    BackendOptions,
    Block,
    DaqBackend,
    DaqDisconnected,
    DaqOverrun,
    DeviceInfo,
    ScanConfig,
)
from drivers.daq.config import DaqConfig
from drivers.daq.records import RecordBuilder
from drivers.daq.sensors import ChannelMap, assumptions
from drivers.daq.timing import BlockTimes, ScanTimeline
from gateway.core.backoff import Backoff
from gateway.core.clock import Clock
from gateway.core.errors import DeviceError
from gateway.core.record import Record

log = logging.getLogger(__name__)

Publish = Callable[[Record], None]
MAX_EVENTS = 16


class DaqDriver:
    """The DAQ device's thread; :meth:`poll_once` is one step (tests call it directly)."""

    def __init__(self, settings: DaqConfig, channels: ChannelMap, publish: Publish,
                 clock: Clock, *, name: str = "daq", backend: DaqBackend | None = None,
                 backoff: Backoff | None = None) -> None:
        self.name = name
        self.settings = settings
        self.channels = channels
        self.publish = publish
        self.clock = clock
        self.counters = DeviceCounters(name)
        options = BackendOptions(port=settings.port, device=settings.device,
                                 reply_timeout_s=settings.reply_timeout_s,
                                 read_timeout_s=settings.read_timeout_s,
                                 monotonic_ns=clock.monotonic_ns,
                                 on_raw=self._publish_raw if settings.raw else None)
        self.backend = backend or create_backend(settings.backend, options)
        self.timeline = ScanTimeline(settings.rate_hz, max_slew=settings.max_slew)
        self.builder = RecordBuilder(channels, publish_hz=settings.publish_hz,
                                     rate_hz=settings.rate_hz)
        #: Called after a segment break so the owner can publish ``/gateway/health`` now.
        self.health_event: Callable[[], None] | None = None
        self._scan_list = channels.scan_list()
        self._backoff = backoff or Backoff()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._scanning = False
        self._ever_connected = False
        self._rate_hz = settings.rate_hz
        self._run = -1
        self._expect: int | None = None  # next scan index of the current run
        self._new_segment = True
        self._restart_pending = False
        self._last_data_ns = 0
        self._scans = 0
        self._backend_stats: dict[str, Any] = {}
        self._device: DeviceInfo | None = None
        self.counters.extra.update({"backend": settings.backend, "segment": 0, "events": [],
                                    "assumptions": assumptions(channels.channels)})

    @classmethod
    def from_config(cls, settings: DaqConfig, publish: Publish, clock: Clock, *,
                    source: str = "<built-in reference car>") -> DaqDriver:
        """The driver of a ``[devices.daq]`` table (its channel map read from it)."""
        return cls(settings, settings.channel_map(source), publish, clock)

    def _publish_raw(self, data: bytes) -> None:
        """Every byte as read, for `sungate log raw --device daq` + `sungate decode daq`."""
        t_ns = self.clock.now_ns()
        self.publish(Record("/raw/daq", t_ns, {"data_b64": base64.b64encode(data).decode(
            "ascii"), "length": len(data)}, t_ns))

    # -- life cycle ----------------------------------------------------------------------

    def start(self) -> None:
        """Start the driver thread."""
        self._stop.clear()
        self._thread = threading.Thread(target=self._run_loop, name=f"driver-{self.name}",
                                        daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the thread, stop the scan and release the device."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        else:
            self._shutdown()

    @property
    def stopping(self) -> bool:
        """True once :meth:`stop` was called."""
        return self._stop.is_set()

    def health(self) -> dict[str, Any]:
        """Counters snapshot for ``/gateway/health``, with the backend's own counters."""
        snap = self.counters.snapshot()
        extra = self._backend_stats
        errors = dict(snap["errors_by_kind"])
        for kind, n in extra.get("errors", {}).items():
            errors[kind] = errors.get(kind, 0) + n
        snap["errors_by_kind"] = errors
        snap["errors"] = sum(errors.values())
        snap["skipped_bytes"] = snap["skipped_bytes"] + extra.get("skipped_bytes", 0)
        snap["port"] = self.settings.port or self.settings.device
        snap["rate_hz"] = self._rate_hz
        snap["scans"] = self._scans
        snap["rate_error_ppm"] = round(self.timeline.rate_error_ppm(), 3)
        if self._device is not None:
            snap["device"] = dataclasses.asdict(self._device)
        return snap

    # -- the loop ------------------------------------------------------------------------

    def _run_loop(self) -> None:
        try:
            while not self._stop.is_set():
                if not self._scanning and not self.connect():
                    continue
                try:
                    self.poll_once()
                except Exception:  # a bug must not end the reader thread silently
                    log.exception("%s: driver step failed", self.name)
                    self.counters.error("internal")
                    self._stop.wait(0.1)
        finally:
            self._shutdown()

    def connect(self) -> bool:
        """Open the device and start scanning; on failure wait the backoff and say False."""
        try:
            self._device = self.backend.open()
            self.counters.connected_at(self.clock.now_ns(), first=not self._ever_connected)
            self._ever_connected = True
            self._start_scan()
        except (DaqDisconnected, DeviceError, OSError) as exc:
            with_suppressed(self.backend.close)
            self.counters.disconnected(self.clock.now_ns())
            self.counters.error("open")
            delay = self._backoff.next_delay()
            self.counters.trouble(f"cannot start {self.settings.backend} "
                                  f"{self.settings.port or self.settings.device}: {exc}")
            log.debug("%s: retry in %.2f s", self.name, delay)
            self._stop.wait(delay)
            return False
        self._backoff.reset()
        self.counters.fine("scanning")
        log.info("%s: %s %s scanning %d channels at %.6g Hz", self.name,
                 self._device.product if self._device else "?", self._device.serial
                 if self._device else "", len(self._scan_list), self._rate_hz)
        return True

    def poll_once(self) -> None:
        """Read once (up to the read timeout) and handle what came."""
        if not self._scanning:
            return
        try:
            blocks = self.backend.read(self.settings.read_timeout_s)
        except DaqOverrun as exc:
            self._note_backend()
            self._break("overrun", str(exc))
            self._restart()
            return
        except (DaqDisconnected, OSError) as exc:
            self._note_backend()
            self._lost(str(exc))
            return
        self._note_backend()
        arrival = self.clock.monotonic_ns()
        for block in blocks:
            self._block(block, arrival)
        if self._restart_pending:  # after a gap: the blocks read with it were kept first
            self._restart_pending = False
            self._restart()
            return
        if blocks:
            self._last_data_ns = arrival
        elif arrival - self._last_data_ns > self._stall_ns():
            self._break("stall", f"no data for {(arrival - self._last_data_ns) / 1e9:.2f} s")
            self._restart()

    def _stall_ns(self) -> int:
        block_s = ScanConfig(self._scan_list, self._rate_hz, self.settings.block_scans
                             ).scans_per_block(self._rate_hz) / self._rate_hz
        return int(max(self.settings.stall_s, 5 * block_s) * 1e9)

    def _note_backend(self) -> None:
        self._backend_stats = self.backend.stats()  # a fresh dict: health reads it as is

    # -- scans ---------------------------------------------------------------------------

    def _start_scan(self) -> None:
        scan = ScanConfig(self._scan_list, self.settings.rate_hz, self.settings.block_scans)
        started = self.backend.start(scan)
        self._rate_hz = started.rate_hz
        self._run = started.run
        self._expect = 0
        self._new_segment = True
        self._scanning = True
        self._last_data_ns = self.clock.monotonic_ns()
        self.timeline.set_rate(started.rate_hz)
        self.builder.set_rate(started.rate_hz)
        self.counters.extra["run"] = started.run
        self.counters.extra["requested_rate_hz"] = started.requested_hz
        if abs(started.rate_hz - started.requested_hz) > 1e-9 * started.requested_hz:
            log.info("%s: requested %.6g Hz, device runs at %.9g Hz", self.name,
                     started.requested_hz, started.rate_hz)

    def _restart(self) -> None:
        """Stop and start the scan again (a new run, so a new segment)."""
        try:
            with_suppressed(self.backend.stop)
            self._start_scan()
            self.counters.extra["restarts"] = self.counters.extra.get("restarts", 0) + 1
        except (DaqDisconnected, DeviceError, OSError) as exc:
            self._lost(f"restart: {exc}")

    def _block(self, block: Block, arrival_ns: int) -> None:
        c = self.counters
        if block.run != self._run:
            c.error("stale_run")
            return
        if self._expect is not None and block.first_index != self._expect:
            if block.first_index < self._expect:  # a repeat of scans already published
                c.error("stale")
                return
            lost = block.first_index - self._expect
            c.drops += lost
            self._break("gap", f"{lost} scans lost before scan {block.first_index}", lost=lost)
            self._restart_pending = self.settings.restart_on_gap  # after this read's blocks
        self._publish_block(block, arrival_ns)

    def _publish_block(self, block: Block, arrival_ns: int) -> None:
        if self._new_segment:
            segment = self.timeline.new_segment(block.first_index)
            self._new_segment = False
            self.counters.extra["segment"] = segment
        times = self.timeline.place(block.first_index, block.n_scans, arrival_ns)
        utc = dataclasses.replace(times, t0_ns=self.clock.to_utc_ns(times.t0_ns))
        recv = self.clock.to_utc_ns(arrival_ns)
        self._expect = block.end_index
        self._scans += block.n_scans
        c = self.counters
        c.frames += 1
        if block.backlog is not None:
            c.extra["backlog_scans"] = block.backlog
        if self.settings.publish_volts:
            self._emit(self.builder.volts_record(block, utc, times.segment, recv,
                                                 self._rate_hz))
        values, bad = self.channels.convert(block.volts)
        if bad.any():
            counts = dict(c.extra.get("out_of_range_scans", {}))
            for i in np.flatnonzero(bad.any(axis=0)):
                name = self.channels.channels[i].name
                counts[name] = counts.get(name, 0) + int(bad[:, i].sum())
            c.extra["out_of_range_scans"] = counts
        for rec in self.builder.add(values, bad, utc, times.segment, recv):
            self._emit(rec)

    def _emit(self, rec: Record) -> None:
        self.publish(rec)
        self.counters.records += 1

    # -- breaks --------------------------------------------------------------------------

    def _break(self, kind: str, detail: str, *, lost: int = 0) -> None:
        """End the current segment: flush its window, record and announce the event."""
        for rec in self.builder.flush(self.clock.now_ns()):
            self._emit(rec)
        segment = self.timeline.segment
        event = {"kind": kind, "t_ns": self.clock.now_ns(), "segment": segment,
                 "next_segment": segment + 1, "run": self._run, "expected_index": self._expect,
                 "lost_scans": lost, "detail": detail}
        c = self.counters
        c.error(kind)
        c.extra["events"] = [*c.extra.get("events", [])[-(MAX_EVENTS - 1):], event]
        c.extra["last_event"] = event
        self._new_segment = True
        log.warning("%s: %s (%s); segment %d ends", self.name, kind, detail, segment)
        hook = self.health_event
        if hook is not None:
            try:
                hook()
            except Exception:
                log.exception("%s: health event hook failed", self.name)

    def _lost(self, why: str) -> None:
        t_ns = self.clock.now_ns()
        if self._scanning:
            self._break("disconnect", why)
        self._scanning = False
        with_suppressed(self.backend.close)
        self.counters.disconnected(t_ns)

    def _shutdown(self) -> None:
        for rec in self.builder.flush(self.clock.now_ns()):
            self._emit(rec)
        if self._scanning:
            with_suppressed(self.backend.stop)
        self._scanning = False
        with_suppressed(self.backend.close)
        self.counters.disconnected(self.clock.now_ns())


def with_suppressed(fn: Callable[[], object]) -> None:
    """Call ``fn`` and log (not raise) a device error: used on the way down."""
    try:
        fn()
    except (DeviceError, OSError, ValueError) as exc:
        log.debug("ignored on the way down: %s", exc)


__all__ = ["BlockTimes", "DaqDriver"]
