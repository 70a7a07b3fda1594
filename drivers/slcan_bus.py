"""python-can's ``slcan`` interface with the project's LAWICEL reader and status polling.

The stock interface opens, configures and sends exactly as before (it is the parent
class); only reception differs. Stock ``slcan`` reads one byte per call, raises
``ValueError`` out of ``recv`` on a malformed line and, after one non-ASCII byte, keeps
failing on every later line because its buffer is never cleared; it also drops ``F``
replies and every BEL, so error flags and refused commands stay invisible
(docs/devices/can.md, "python-can slcan interface").
:class:`SlcanBus` reads what is waiting in one call, parses it with
:class:`drivers.lawicel.HostDecoder` (bad lines are counted, never raised) and reports
``F`` status replies and BELs to callbacks, which is how the driver sees bus errors,
error-passive and bus-off on an slcan adapter.

It also switches the adapter's own receive timestamps on (``Z1``) and maps them onto
the host clock (:class:`drivers.lawicel.AdapterClock`), so frames keep the time the
adapter received them however late they are read; while they do, reads are batched by
default (one wake-up per 20 ms instead of per USB packet). :meth:`SlcanBus.recv_frames`
hands a whole read to the driver as (frame, time) pairs, without a ``can.Message`` each.
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import time
from collections import deque
from collections.abc import Callable
from typing import Any, cast

import can
import serial
from can.interfaces.slcan import slcanBus

from drivers import lawicel
from drivers.can_frame import CanFrame, frame_message

log = logging.getLogger(__name__)

READ_SIZE = 65536  # whatever is waiting, in one read (a USB adapter delivers bursts)


#: The read period while the adapter stamps frames itself (``rx_batch_s`` unset): each
#: wake-up costs ~0.25–0.5 ms of CPU on a small VM (docs/PERFORMANCE.md).
AUTO_BATCH_S = 0.05
#: A batch never waits longer than the port takes to receive this much at the rate of
#: the last read: Linux's tty line discipline buffers 4096 bytes, then throttles the
#: device (a USB adapter then has to hold frames in its own small FIFO).
BATCH_BUDGET_BYTES = 3072

TimedFrame = tuple[CanFrame, float]  # a frame and its receive time (host time.time() s)


class SlcanBus(slcanBus):
    """An slcan adapter; ``on_status(flags)`` gets each ``F`` reply, ``on_nak()`` each BEL.

    ``rx_batch_s`` > 0 reads the port at most that often: frames wait in the OS buffer
    and are read, parsed and handed on together, so a busy bus costs one thread wake-up
    per period instead of one per USB packet. Without adapter stamps a frame's receive
    time can then be up to ``rx_batch_s`` late; ``None`` (default) batches by
    :data:`AUTO_BATCH_S` only while frames carry the adapter's stamps, 0 never.
    ``adapter_timestamps`` sends ``Z1`` after opening (an adapter without it answers
    BEL and frames keep the host's read time).
    """

    def __init__(self, channel: str, *, on_status: Callable[[int], None] | None = None,
                 on_nak: Callable[[], None] | None = None, rx_batch_s: float | None = None,
                 adapter_timestamps: bool = True, **kwargs: Any) -> None:
        if rx_batch_s is not None and not 0.0 <= rx_batch_s <= 0.1:
            raise ValueError(f"rx_batch_s = {rx_batch_s!r}; must be 0 (off) .. 0.1 s")
        self.rx_batch_s = rx_batch_s
        self._last_read = 0.0
        self._budget_s = AUTO_BATCH_S  # BATCH_BUDGET_BYTES at the last read's rate
        self.decoder = lawicel.HostDecoder()
        self.on_status = on_status
        self.on_nak = on_nak
        self.naks = 0
        self.last_status: int | None = None
        self.adapter_clock = lawicel.AdapterClock()
        #: Whether the last frame read carried the adapter's timestamp.
        self.adapter_stamped = False
        self._pending: deque[TimedFrame] = deque()
        self._channel_name = channel
        super().__init__(channel, **kwargs)
        if adapter_timestamps:
            # Zn is accepted only while closed; a CANUSB keeps it in EEPROM
            # (docs/devices/can.md, "LAWICEL / slcan protocol").
            self.close()
            self._write("Z1")
            self.open()
        # Frames queued in the OS buffer before we (re)opened belong to an earlier session.
        with contextlib.suppress(serial.SerialException, OSError):
            self.serialPortOrig.reset_input_buffer()
        self._buffer.clear()

    @property
    def batch_s(self) -> float:
        """The read period in effect now (see ``rx_batch_s``), capped so that a batch
        fits the OS buffer (:data:`BATCH_BUDGET_BYTES` at the recent byte rate)."""
        if self.rx_batch_s is not None:
            period = self.rx_batch_s
        else:
            period = AUTO_BATCH_S if self.adapter_stamped else 0.0
        return min(period, self._budget_s)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """A frame of the last read, if one is left (no filters set), else ``BusABC.recv``.

        The shortcut skips python-can's per-call timing, filter and debug-log work for
        the frames of a burst, which are already parsed.
        """
        if self._pending and self._filters is None:
            return self._message(self._pending.popleft())
        return super().recv(timeout)

    def recv_frames(self, timeout: float | None = None) -> list[TimedFrame]:
        """Every frame of the next read (waiting up to ``timeout``; [] if none came), each
        with its receive time. python-can's software filters do not apply here."""
        if not self._pending:
            self._read_frames(timeout)
        out = list(self._pending)
        self._pending.clear()
        return out

    def request_status(self) -> None:
        """Send ``F``: the adapter answers ``Fxx`` (delivered to ``on_status``)."""
        self._write("F")

    def _message(self, timed: TimedFrame) -> can.Message:
        frame, t = timed
        return frame_message(frame, timestamp=t, channel=self._channel_name)

    def _fileno(self) -> int | None:
        try:
            return self.serialPortOrig.fileno()
        except Exception:  # loop://, socket:// without a descriptor
            return None

    def _read_chunk(self, timeout: float | None, *, read_first: bool = False) -> bytes:
        fd = self._fileno()
        if fd is not None:
            # One select and one read per burst, on the descriptor itself: pyserial's
            # read() would select again and ask in_waiting by ioctl first. After a batch
            # sleep data is most likely waiting: read first, select only if there is none.
            if read_first:
                # Non-blocking or VMIN 0: nothing waiting reads as b"" or EAGAIN here.
                with contextlib.suppress(BlockingIOError):
                    data = os.read(fd, READ_SIZE)
                    if data:
                        return data
            ready, _, _ = select.select([fd], [], [], timeout)
            if not ready:
                return b""
            try:
                data = os.read(fd, READ_SIZE)
            except BlockingIOError:  # pyserial opens non-blocking; a spurious wake-up
                return b""
            if not data:  # readable but empty: the adapter is gone (as pyserial says)
                raise serial.SerialException("device reports readiness to read but "
                                             "returned no data (device disconnected?)")
            return data
        port = self.serialPortOrig
        waiting = port.in_waiting
        if waiting:
            return port.read(waiting)
        return port.read(1)  # the port's own (short) timeout bounds this

    def _feed(self, data: bytes) -> None:
        wall_s = mono_s = 0.0
        pending = self._pending
        host_time = self.adapter_clock.host_time
        stamp = None
        for event in self.decoder.feed(data):
            if type(event) is lawicel.FrameEvent:
                if not wall_s:  # one clock reading per read: the frames arrived together
                    wall_s, mono_s = time.time(), time.monotonic()
                stamp = event.timestamp_ms
                if stamp is None:
                    pending.append((event.frame, wall_s))
                else:  # the adapter's receive time, on the host's wall clock
                    pending.append((event.frame, wall_s + host_time(stamp, mono_s) - mono_s))
                continue
            reply = cast(lawicel.Reply, event)  # (type() is: the per-frame test is cheap)
            if reply.kind == "status":
                self.last_status = reply.status_flags
                if self.on_status is not None:
                    self.on_status(reply.status_flags)
            elif reply.kind == "error":
                self.naks += 1
                if self.on_nak is not None:
                    self.on_nak()
        if wall_s:
            self.adapter_stamped = stamp is not None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if not self._pending:
            self._read_frames(timeout)
        if self._pending:
            return self._message(self._pending.popleft()), False
        return None, False

    def _read_frames(self, timeout: float | None) -> None:
        """Read until at least one frame is pending or ``timeout`` runs out."""
        while self._queue.qsize():  # lines the parent's get_version()/get_serial_number() kept
            self._feed(self._queue.get_nowait().encode("latin-1"))
        deadline = None if timeout is None else time.monotonic() + timeout
        batch_s = self.batch_s
        slept = gathered = False
        if batch_s and not self._pending:
            # Let a batch gather (bounded by the caller's timeout; the driver's is 0.1 s).
            wait = self._last_read + batch_s - time.monotonic()
            if deadline is not None:
                wait = min(wait, deadline - time.monotonic())
            if wait > 0:
                time.sleep(wait)
                slept = gathered = True
        while not self._pending:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                data = self._read_chunk(left, read_first=slept)
                slept = False
            except (serial.SerialException, OSError, TypeError) as exc:
                # TypeError: pyserial after close(); all mean the adapter is gone.
                raise can.CanOperationError(f"slcan read failed: {exc}") from exc
            if data:
                now = time.monotonic()
                if gathered:
                    self._budget_s = BATCH_BUDGET_BYTES * (now - self._last_read) / len(data)
                self._last_read = now
                self._feed(data)
            elif deadline is not None and time.monotonic() >= deadline:
                break
