"""python-can's ``slcan`` interface with the project's LAWICEL reader and status polling.

The stock interface opens, configures and sends exactly as before (it is the parent
class); only reception differs. Stock ``slcan`` reads one byte per call, raises
``ValueError`` out of ``recv`` on a malformed line and, after one non-ASCII byte, keeps
failing on every later line because its buffer is never cleared; it also drops ``F``
replies and every BEL, so error flags and refused commands stay invisible (spec §4).
:class:`SlcanBus` reads what is waiting in one call, parses it with
:class:`drivers.lawicel.HostDecoder` (bad lines are counted, never raised) and reports
``F`` status replies and BELs to callbacks, which is how the driver sees bus errors,
error-passive and bus-off on an slcan adapter.
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import can
import serial
from can.interfaces.slcan import slcanBus

from drivers import lawicel
from drivers.can_frame import frame_message

log = logging.getLogger(__name__)

READ_SIZE = 65536  # whatever is waiting, in one read (a USB adapter delivers bursts)


class SlcanBus(slcanBus):
    """An slcan adapter; ``on_status(flags)`` gets each ``F`` reply, ``on_nak()`` each BEL.

    ``rx_batch_s`` > 0 reads the port at most that often: frames wait in the OS buffer
    and are read, parsed and handed on together, so a busy bus costs one thread wake-up
    per period instead of one per USB packet. The price: a frame's host receive time
    (``msg.timestamp``, and the driver's stamp) can be up to ``rx_batch_s`` late.
    """

    def __init__(self, channel: str, *, on_status: Callable[[int], None] | None = None,
                 on_nak: Callable[[], None] | None = None, rx_batch_s: float = 0.0,
                 **kwargs: Any) -> None:
        if not 0.0 <= rx_batch_s <= 0.1:
            raise ValueError(f"rx_batch_s = {rx_batch_s!r}; must be 0 (off) .. 0.1 s")
        self.rx_batch_s = rx_batch_s
        self._last_read = 0.0
        self.decoder = lawicel.HostDecoder()
        self.on_status = on_status
        self.on_nak = on_nak
        self.naks = 0
        self.last_status: int | None = None
        self._pending: deque[can.Message] = deque()
        self._channel_name = channel
        super().__init__(channel, **kwargs)
        # Frames queued in the OS buffer before we (re)opened belong to an earlier session.
        with contextlib.suppress(serial.SerialException, OSError):
            self.serialPortOrig.reset_input_buffer()
        self._buffer.clear()

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """A frame of the last read, if one is left (no filters set), else ``BusABC.recv``.

        The shortcut skips python-can's per-call timing, filter and debug-log work for
        the frames of a burst, which are already parsed.
        """
        if self._pending and self._filters is None:
            return self._pending.popleft()
        return super().recv(timeout)

    def request_status(self) -> None:
        """Send ``F``: the adapter answers ``Fxx`` (delivered to ``on_status``)."""
        self._write("F")

    def _fileno(self) -> int | None:
        try:
            return self.serialPortOrig.fileno()
        except Exception:  # loop://, socket:// without a descriptor
            return None

    def _read_chunk(self, timeout: float | None) -> bytes:
        fd = self._fileno()
        if fd is not None:
            # One select and one read per burst, on the descriptor itself: pyserial's
            # read() would select again and ask in_waiting by ioctl first.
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
        for event in self.decoder.feed(data):
            if isinstance(event, lawicel.FrameEvent):
                self._pending.append(frame_message(event.frame, timestamp=time.time(),
                                                   channel=self._channel_name))
            elif event.kind == "status":
                self.last_status = event.status_flags
                if self.on_status is not None:
                    self.on_status(event.status_flags)
            elif event.kind == "error":
                self.naks += 1
                if self.on_nak is not None:
                    self.on_nak()

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._pending:
            return self._pending.popleft(), False
        while self._queue.qsize():  # lines the parent's get_version()/get_serial_number() kept
            self._feed(self._queue.get_nowait().encode("latin-1"))
        deadline = None if timeout is None else time.monotonic() + timeout
        if self.rx_batch_s:
            # Let a batch gather (bounded by the caller's timeout; the Notifier's is 0.1 s).
            wait = self._last_read + self.rx_batch_s - time.monotonic()
            if deadline is not None:
                wait = min(wait, deadline - time.monotonic())
            if wait > 0:
                time.sleep(wait)
        while not self._pending:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                data = self._read_chunk(left)
            except (serial.SerialException, OSError, TypeError) as exc:
                # TypeError: pyserial after close(); all mean the adapter is gone.
                raise can.CanOperationError(f"slcan read failed: {exc}") from exc
            if data:
                self._last_read = time.monotonic()
                self._feed(data)
            elif deadline is not None and time.monotonic() >= deadline:
                break
        if self._pending:
            return self._pending.popleft(), False
        return None, False
