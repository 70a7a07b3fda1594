"""The ``stream`` backend: the sungate streaming protocol over a USB-CDC serial port.

A thin transport around :mod:`drivers.daq.stream_protocol`: pyserial bytes in and out,
one command at a time with its reply awaited (docs/protocols/usb2000-stream.md §4).
Replies that answer nothing pending (left over from before a reconnect) are skipped;
blocks of another run are dropped and counted, so data from before a restart is never
taken for the new scan's.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

import numpy as np
import serial

from drivers.daq.api import (
    BackendOptions,
    Block,
    DaqBackend,
    DaqDisconnected,
    DaqOverrun,
    DeviceInfo,
    ScanConfig,
    ScanStart,
    ScanStatus,
    limits_arrays,
    volts_from_counts,
)
from drivers.daq.stream_protocol import (
    DataBlock,
    Event,
    Reply,
    StreamDecoder,
    command_bytes,
    max_block_scans,
    nak,
    reply_for,
    reply_value,
)
from drivers.serial_link import LINK_ERRORS, open_serial
from gateway.core.errors import DeviceError

log = logging.getLogger(__name__)

SerialFactory = Callable[[str, int, float], serial.SerialBase]
CDC_BAUD = 115200  # a USB-CDC port ignores the baud; any value opens it
OVERRUN_EVENT = "AISCAN:STATUS=OVERRUN"
LINK_TIMEOUT_S = 0.01


class StreamBackend(DaqBackend):
    """A board that speaks the stream protocol on ``port``."""

    name = "stream"

    def __init__(self, port: str, *, reply_timeout_s: float = 1.0,
                 serial_factory: SerialFactory = open_serial,
                 on_raw: Callable[[bytes], None] | None = None) -> None:
        self.port = port
        self.reply_timeout_s = reply_timeout_s
        self._factory = serial_factory
        self._on_raw = on_raw
        self.link: serial.SerialBase | None = None
        self.decoder = StreamDecoder()
        self._pending: list[DataBlock] = []
        self._overrun_pending = False
        self._run: int | None = None
        self._low = self._lsb = np.zeros(0)
        self._n_ch = 0
        self._errors: Counter[str] = Counter()  # kept across reconnects
        self._skipped = 0
        self._frames = 0

    @classmethod
    def from_options(cls, options: BackendOptions) -> StreamBackend:
        """From the driver's options (``port``, ``reply_timeout_s``, ``on_raw``)."""
        if not options.port:
            raise DeviceError("the stream backend needs a port (devices.daq.port)")
        return cls(options.port, reply_timeout_s=options.reply_timeout_s, on_raw=options.on_raw)

    # -- life cycle ----------------------------------------------------------------------

    def open(self) -> DeviceInfo:
        """Open the port, stop any scan left running, identify the board."""
        self.close()
        try:
            self.link = self._factory(self.port, CDC_BAUD, LINK_TIMEOUT_S)
        except LINK_ERRORS as exc:
            self.link = None
            raise DaqDisconnected(f"{self.port}: cannot open: {exc}") from None
        self.decoder = StreamDecoder()
        self._pending.clear()
        self._overrun_pending = False
        self._run = None
        self.command("AISCAN:STOP")
        serial_no = reply_value(self.command("?DEV:MFGSER"))
        product = reply_value(self.command("?DEV:ID"))
        firmware = reply_value(self.command("?DEV:FWV"))
        n_ch = _int(reply_value(self.command("?AI")), "?AI")
        return DeviceInfo(self.name, product, serial_no, firmware, n_ch)

    def start(self, scan: ScanConfig) -> ScanStart:
        """Load the queue, set rate and block size, start; returns the actual rate."""
        n_ch = len(scan.channels)
        self.command("AISCAN:STOP")
        self.command("AIQUEUE:CLEAR")
        for i, ch in enumerate(scan.channels):
            self.command(f"AIQUEUE{{{i}}}:CHAN={ch.channel}")
            self.command(f"AIQUEUE{{{i}}}:RANGE={ch.range}")
            self.command(f"AIQUEUE{{{i}}}:CHMODE={ch.mode}")
        self.command("AISCAN:SAMPLES=0")  # continuous
        rate = _float(reply_value(self.command(f"AISCAN:RATE={scan.rate_hz:.6f}")),
                      "AISCAN:RATE")
        per_block = min(scan.scans_per_block(rate), max_block_scans(n_ch))
        self.command(f"AISCAN:BLOCKSIZE={per_block}")
        self._low, self._lsb = limits_arrays(scan.channels)
        self._n_ch = n_ch
        self._pending.clear()
        self._overrun_pending = False
        run = _int(reply_value(self.command("AISCAN:START")), "AISCAN:START")
        self._run = run
        return ScanStart(rate, scan.rate_hz, run, per_block)

    def read(self, timeout_s: float) -> list[Block]:
        """Blocks of the current run that arrived within ``timeout_s``."""
        if not self._pending:
            if self._overrun_pending:  # after the blocks that came before the event
                self._overrun_pending = False
                raise DaqOverrun(f"{self.port}: the board reported a FIFO overrun")
            self._pump(timeout_s)
        blocks, self._pending = self._pending, []
        return [self._to_block(b) for b in blocks]

    def stop(self) -> None:
        """``AISCAN:STOP``."""
        if self.link is not None:
            self.command("AISCAN:STOP")
        self._run = None

    def status(self) -> ScanStatus:
        """``?AISCAN:STATUS`` and ``?AISCAN:COUNT``."""
        if self.link is None:
            return ScanStatus(connected=False, running=False)
        state = reply_value(self.command("?AISCAN:STATUS"))
        count = _int(reply_value(self.command("?AISCAN:COUNT")), "?AISCAN:COUNT")
        backlog = self._pending[-1].backlog if self._pending else 0
        return ScanStatus(True, state == "RUNNING", state == "OVERRUN", backlog, count)

    def close(self) -> None:
        """Close the port (the board keeps whatever state it has)."""
        if self.link is not None:
            with contextlib.suppress(*LINK_ERRORS):
                self.link.close()
            self.link = None
        self._merge_decoder()

    def stats(self) -> dict[str, Any]:
        """Decoder and protocol counters, cumulative over reconnects."""
        errors = Counter(self._errors)
        errors.update(self.decoder.errors)
        return {"errors": dict(errors), "skipped_bytes": self._skipped
                + self.decoder.skipped_bytes, "wire_frames": self._frames + self.decoder.frames}

    # -- commands ------------------------------------------------------------------------

    def command(self, line: str) -> str:
        """Send one command line and wait for its reply; a NAK raises DeviceError."""
        if self.link is None:
            raise DaqDisconnected(f"{self.port}: not open")
        try:
            self.link.write(command_bytes(line))
            self.link.flush()
        except LINK_ERRORS as exc:
            raise DaqDisconnected(f"{self.port}: write: {exc}") from None
        deadline = time.monotonic() + self.reply_timeout_s
        while True:
            for frame in self._read_frames(max(0.0, deadline - time.monotonic())):
                if isinstance(frame, Reply):
                    if reply_for(line, frame.text):
                        if frame.text == nak(line):
                            self._errors["nak"] += 1
                            raise DeviceError(f"{self.port}: the board refused {line!r}")
                        return frame.text
                    self._errors["unexpected_reply"] += 1  # left over from before
                else:
                    self._route(frame)
            if time.monotonic() >= deadline:
                self._errors["reply_timeout"] += 1
                raise DaqDisconnected(f"{self.port}: no reply to {line!r} within "
                                      f"{self.reply_timeout_s:g} s")

    # -- bytes ---------------------------------------------------------------------------

    def _pump(self, timeout_s: float) -> None:
        for frame in self._read_frames(timeout_s):
            if isinstance(frame, Reply):
                self._errors["unexpected_reply"] += 1
            else:
                self._route(frame)

    def _route(self, frame: DataBlock | Event | Reply) -> None:
        if isinstance(frame, DataBlock):
            if self._run is None or frame.run != (self._run & 0xFFFF):
                self._errors["stale_run"] += 1
            elif frame.n_channels != self._n_ch:
                self._errors["bad_channel_count"] += 1
            else:
                self._pending.append(frame)
        elif isinstance(frame, Event):
            if frame.text == OVERRUN_EVENT and self._run is not None:
                self._overrun_pending = True
            else:
                self._errors["unknown_event"] += 1

    def _read_frames(self, timeout_s: float) -> list[DataBlock | Event | Reply]:
        """Bytes for up to ``timeout_s`` (returns as soon as some arrived), decoded."""
        link = self.link
        if link is None:
            raise DaqDisconnected(f"{self.port}: not open")
        deadline = time.monotonic() + timeout_s
        try:
            while True:
                data = link.read(1)  # the port's own short timeout: no reconfiguring
                if data:
                    waiting = link.in_waiting
                    if waiting:
                        data += link.read(waiting)
                    break
                if time.monotonic() >= deadline:
                    return []
        except LINK_ERRORS as exc:
            raise DaqDisconnected(f"{self.port}: read: {exc}") from None
        if self._on_raw is not None:
            self._on_raw(data)
        return self.decoder.feed(data)

    def _to_block(self, b: DataBlock) -> Block:
        volts = volts_from_counts(b.counts, self._low, self._lsb)
        return Block(b.first_scan, volts, b.counts, b.run, b.backlog)

    def _merge_decoder(self) -> None:
        self._errors.update(self.decoder.errors)
        self._skipped += self.decoder.skipped_bytes
        self._frames += self.decoder.frames
        self.decoder = StreamDecoder()


def _int(text: str, what: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise DeviceError(f"reply to {what} is not an integer: {text!r}") from None


def _float(text: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise DeviceError(f"reply to {what} is not a number: {text!r}") from None
    if not value > 0:
        raise DeviceError(f"reply to {what} is not a positive rate: {text!r}")
    return value
