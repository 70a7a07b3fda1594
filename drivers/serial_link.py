"""A serial device driver's thread: open, read, reconnect with backoff, count the gaps.

Device drivers subclass :class:`SerialDriver` and implement the hooks; the codec stays
sans-IO. Works on any pyserial URL (``/dev/ttyUSB0``, a pty path, ``loop://``).
"""

from __future__ import annotations

import base64
import contextlib
import logging
import threading
from collections.abc import Callable

import serial

from drivers.counters import DeviceCounters
from gateway.core.backoff import Backoff
from gateway.core.clock import Clock
from gateway.core.record import Record

log = logging.getLogger(__name__)

Publish = Callable[[Record], None]
SerialFactory = Callable[..., serial.SerialBase]

LINK_ERRORS: tuple[type[BaseException], ...] = (serial.SerialException, OSError, ValueError)


#: Host seconds of silence that may be scheduling rather than the device (see stall_after_s).
HOST_PAUSE_S = 0.25


def stall_after_s(rate_hz: float, clock: Clock) -> float:
    """Silence longer than this is a stall: max(1 s, 5 output periods), and at least
    :data:`HOST_PAUSE_S` of host time on a sped-up clock (at 30x a 33 ms scheduling pause
    of the emulator or the reader is a second of the clock's time)."""
    return max(1.0, 5.0 / rate_hz, HOST_PAUSE_S * clock.speedup)


def open_serial(port: str, baud: int, timeout_s: float) -> serial.SerialBase:
    """Open ``port`` raw 8N1 at ``baud``, with exclusive access where the OS has it."""
    kwargs: dict[str, object] = {"baudrate": baud, "timeout": timeout_s, "write_timeout": 1.0}
    if "://" not in port:
        kwargs["exclusive"] = True
    return serial.serial_for_url(port, **kwargs)


class SerialDriver:
    """Base of the serial drivers: one thread, survives unplug/replug."""

    def __init__(
        self,
        name: str,
        port: str,
        baud: int,
        publish: Publish,
        clock: Clock,
        *,
        read_timeout_s: float = 0.05,
        backoff: Backoff | None = None,
        serial_factory: SerialFactory = open_serial,
        raw: bool = False,
    ) -> None:
        self.name = name
        self.port = port
        self.baud = baud
        self.publish = publish
        self.clock = clock
        self.counters = DeviceCounters(name)
        self._read_timeout_s = read_timeout_s
        self._backoff = backoff or Backoff()
        self._factory = serial_factory
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.link: serial.SerialBase | None = None
        self._ever_connected = False
        self.raw_topic = f"/raw/{name}" if raw else None

    # -- hooks ---------------------------------------------------------------------------
    def on_open(self) -> None:
        """Called in the driver thread right after the port opened (configure here)."""

    def on_bytes(self, data: bytes, t_ns: int) -> None:
        """Bytes that arrived at ``t_ns``."""
        raise NotImplementedError

    def on_idle(self, t_ns: int) -> None:
        """A read timed out with no bytes."""

    def on_close(self, t_ns: int) -> None:
        """The link went away (unplug or stop); flush partial state."""

    # -- life cycle ----------------------------------------------------------------------
    def start(self) -> None:
        """Start the reader thread."""
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"driver-{self.name}", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the thread and close the port."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    @property
    def stopping(self) -> bool:
        """True once :meth:`stop` was called."""
        return self._stop.is_set()

    def wait(self, seconds: float) -> bool:
        """Sleep clock-``seconds`` unless stopped; True when stopped."""
        return self._stop.wait(self.clock.wall_seconds(seconds))

    def health(self) -> dict[str, object]:
        """Counters snapshot for ``/gateway/health``."""
        snap = self.counters.snapshot()
        snap["port"] = self.port
        snap["baud"] = self.baud
        return snap

    # -- I/O -----------------------------------------------------------------------------
    def reopen(self, baud: int) -> None:
        """Close and reopen at ``baud`` (after a baud change or during probing)."""
        self._close_link()
        self.baud = baud
        self.link = self._factory(self.port, baud, self._read_timeout_s)

    def write(self, data: bytes) -> None:
        """Write to the device; a failure surfaces as a disconnect in the read loop."""
        if self.link is not None:
            self.link.write(data)
            self.link.flush()

    def read_once(self) -> bytes:
        """Block up to the read timeout for bytes; empty on timeout."""
        assert self.link is not None
        data = self.link.read(1)
        waiting = self.link.in_waiting
        if data and waiting:
            data += self.link.read(waiting)
        if data and self.raw_topic is not None:
            # Every byte as read (probing and configuration too), for re-decoding later.
            t_ns = self.clock.now_ns()
            self.publish(Record(self.raw_topic, t_ns, {
                "data_b64": base64.b64encode(data).decode("ascii"), "length": len(data)}, t_ns))
        return data

    def _close_link(self) -> None:
        if self.link is not None:
            with contextlib.suppress(*LINK_ERRORS):
                self.link.close()
            self.link = None

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                if self.link is None and not self._connect():
                    continue
                try:
                    data = self.read_once()
                except LINK_ERRORS as exc:
                    self._lost(f"read: {exc}")
                    continue
                t_ns = self.clock.now_ns()
                try:
                    if data:
                        self.on_bytes(data, t_ns)
                    else:
                        self.on_idle(t_ns)
                except LINK_ERRORS as exc:  # a write or reopen inside a hook failed
                    self._lost(f"hook: {exc}")
                except Exception:  # a bug must not end the reader thread silently
                    log.exception("%s: driver hook failed", self.name)
                    self.counters.error("internal")
        finally:
            self.on_close(self.clock.now_ns())
            self._close_link()
            self.counters.disconnected(self.clock.now_ns())

    def _connect(self) -> bool:
        try:
            self.link = self._factory(self.port, self.baud, self._read_timeout_s)
            self.counters.connected_at(self.clock.now_ns(), first=not self._ever_connected)
            self._ever_connected = True
            self.on_open()
        except LINK_ERRORS as exc:
            self._close_link()
            self.counters.disconnected(self.clock.now_ns())
            self.counters.error("open")
            delay = self._backoff.next_delay()
            self.counters.trouble(f"cannot open {self.port}: {exc}")
            log.debug("%s: retry in %.2f s", self.name, delay)
            self._stop.wait(delay)
            return False
        self._backoff.reset()
        self.counters.fine(f"opened {self.port}")
        log.info("%s: opened %s at %d baud", self.name, self.port, self.baud)
        return True

    def _lost(self, why: str) -> None:
        t_ns = self.clock.now_ns()
        log.warning("%s: link lost (%s); reconnecting", self.name, why)
        self.on_close(t_ns)
        self._close_link()
        self.counters.disconnected(t_ns)
        self.counters.error("disconnect")
