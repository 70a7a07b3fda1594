"""LAWICEL / SLCAN: the ASCII protocol of serial CAN adapters, as a sans-IO codec.

Both directions are here: :class:`HostDecoder` reads what an adapter sends (frames,
CR/BEL replies, ``z``/``Z`` acks, ``F`` status, ``V``/``v``/``N`` replies) and
:class:`CommandDecoder` reads what a host sends (the adapter's side, used by the
emulated adapter). Lines end with CR; BEL is the error reply. Facts: docs/devices/can.md,
"LAWICEL / slcan protocol". Malformed input never raises out of ``feed``: it is counted
(``bad_lines``, ``skipped_bytes``) and the stream resynchronises at the next terminator.
"""

from __future__ import annotations

import binascii
import math
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from drivers.can_frame import MAX_DLC, CanFrame
from gateway.core.errors import ProtocolError
from gateway.core.slots import slot_setter

CR = b"\r"
BEL = b"\a"
OK = CR
ERROR = BEL

#: ``Sn`` codes (LAWICEL; S7 is 800 kbit/s, python-can labels it 750k).
BITRATE_CODES: Mapping[int, int] = {
    0: 10_000, 1: 20_000, 2: 50_000, 3: 100_000, 4: 125_000, 5: 250_000, 6: 500_000,
    7: 800_000, 8: 1_000_000,
}
CODE_BY_BITRATE: Mapping[int, int] = {v: k for k, v in BITRATE_CODES.items()}
#: What python-can's slcan interface sends for a ``bitrate=`` (its S7 is 750k).
PYTHON_CAN_BITRATES: Mapping[int, int] = {
    10_000: 0, 20_000: 1, 50_000: 2, 100_000: 3, 125_000: 4, 250_000: 5, 500_000: 6,
    750_000: 7, 1_000_000: 8, 83_300: 9,
}

# ``F`` status flag bits.
FLAG_RX_FIFO_FULL = 0x01
FLAG_TX_FIFO_FULL = 0x02
FLAG_ERROR_WARNING = 0x04
FLAG_DATA_OVERRUN = 0x08
FLAG_ERROR_PASSIVE = 0x20
FLAG_ARBITRATION_LOST = 0x40
FLAG_BUS_ERROR = 0x80
FLAG_NAMES: Mapping[int, str] = {
    FLAG_RX_FIFO_FULL: "rx_fifo_full", FLAG_TX_FIFO_FULL: "tx_fifo_full",
    FLAG_ERROR_WARNING: "error_warning", FLAG_DATA_OVERRUN: "data_overrun",
    FLAG_ERROR_PASSIVE: "error_passive", FLAG_ARBITRATION_LOST: "arbitration_lost",
    FLAG_BUS_ERROR: "bus_error",
}

TIMESTAMP_WRAP_MS = 60_000
#: Longest classic line is 31 bytes with CR (docs/devices/can.md, "LAWICEL / slcan
#: protocol"); anything longer is garbage.
MAX_LINE = 40
_HEX = frozenset(b"0123456789ABCDEFabcdef")
_HEX_DIGITS = b"0123456789ABCDEFabcdef"  # for bytes.translate(None, ...): deletes them
_ID_DIGITS = {ord("t"): 3, ord("r"): 3, ord("T"): 8, ord("R"): 8}


def flag_names(flags: int) -> tuple[str, ...]:
    """Names of the bits set in an ``F`` status byte."""
    return tuple(name for bit, name in FLAG_NAMES.items() if flags & bit)


# -- frames ------------------------------------------------------------------------------


def encode_frame(frame: CanFrame, timestamp_ms: int | None = None) -> bytes:
    """The ``t``/``T``/``r``/``R`` line of ``frame`` (upper-case hex, CR-terminated).

    ``timestamp_ms`` appends the adapter's 4-digit ``Z1`` stamp (taken modulo 60 000).
    """
    if frame.error:
        raise ValueError("LAWICEL has no error-frame line")
    if frame.remote:
        head = f"R{frame.arbitration_id:08X}" if frame.extended else f"r{frame.arbitration_id:03X}"
        body = f"{head}{frame.dlc:d}"
    else:
        head = f"T{frame.arbitration_id:08X}" if frame.extended else f"t{frame.arbitration_id:03X}"
        body = f"{head}{frame.dlc:d}{frame.data.hex().upper()}"
    if timestamp_ms is not None:
        body += f"{timestamp_ms % TIMESTAMP_WRAP_MS:04X}"
    return body.encode("ascii") + CR


def _is_hex(chunk: bytes) -> bool:
    return bool(chunk) and not chunk.translate(None, _HEX_DIGITS)


def parse_frame(line: bytes, *, allow_timestamp: bool = True) -> tuple[CanFrame, int | None]:
    """Parse one frame line (without its CR) into (frame, timestamp ms or None).

    Raises :class:`ProtocolError` naming what is wrong and where.
    """
    # Fast path: a well-formed t/T data frame (all digits hex, lengths right). Anything
    # else, including every malformed line, goes through the checks below.
    kind = line[0] if line else 0
    if kind == 0x74 or kind == 0x54:  # t, T
        n_id = 3 if kind == 0x74 else 8
        n = len(line)
        if n >= 2 + n_id and not line[1:].translate(None, _HEX_DIGITS):
            dlc = line[1 + n_id] - 0x30
            end = 2 + n_id + 2 * dlc
            if 0 <= dlc <= MAX_DLC and (n == end or (n == end + 4 and allow_timestamp)):
                ident = int(line[1:1 + n_id], 16)
                stamp = int(line[end:], 16) if n > end else None
                if ident <= (0x7FF if kind == 0x74 else 0x1FFF_FFFF) and (
                        stamp is None or stamp < TIMESTAMP_WRAP_MS):
                    return CanFrame(ident, binascii.unhexlify(line[2 + n_id:end]),
                                    kind == 0x54, False, dlc=dlc), stamp
    return _parse_frame_checked(line, allow_timestamp)


def _parse_frame_checked(line: bytes, allow_timestamp: bool) -> tuple[CanFrame, int | None]:
    """:func:`parse_frame` step by step, raising a ProtocolError that says what is wrong."""
    if not line or line[0] not in _ID_DIGITS:
        raise ProtocolError(f"not a frame line: {line[:12]!r}")
    kind = line[0]
    n_id = _ID_DIGITS[kind]
    extended = kind in b"TR"
    remote = kind in b"rR"
    if len(line) < 2 + n_id:
        raise ProtocolError(f"frame line truncated at byte {len(line)}: {line!r}")
    ident_hex = line[1 : 1 + n_id]
    if not _is_hex(ident_hex):
        raise ProtocolError(f"bad id digits at byte 1: {line!r}")
    ident = int(ident_hex, 16)
    if ident > (0x1FFF_FFFF if extended else 0x7FF):
        raise ProtocolError(f"id 0x{ident:X} out of range at byte 1: {line!r}")
    dlc_ch = line[1 + n_id]
    if not 0x30 <= dlc_ch <= 0x30 + MAX_DLC:
        raise ProtocolError(f"bad DLC {chr(dlc_ch)!r} at byte {1 + n_id}: {line!r}")
    dlc = dlc_ch - 0x30
    pos = 2 + n_id
    data = b""
    if not remote:
        hexdata = line[pos : pos + 2 * dlc]
        if len(hexdata) < 2 * dlc:
            raise ProtocolError(f"data truncated at byte {len(line)}: {line!r}")
        if dlc and not _is_hex(hexdata):
            raise ProtocolError(f"bad data digits at byte {pos}: {line!r}")
        data = bytes.fromhex(hexdata.decode("ascii"))
        pos += 2 * dlc
    rest = line[pos:]
    stamp = None
    if rest:
        if not allow_timestamp or len(rest) != 4 or not _is_hex(rest):
            raise ProtocolError(f"trailing bytes at byte {pos}: {line!r}")
        stamp = int(rest, 16)
        if stamp >= TIMESTAMP_WRAP_MS:
            raise ProtocolError(f"timestamp {stamp} ms >= 60000 at byte {pos}: {line!r}")
    return CanFrame(ident, data, extended, remote, dlc=dlc), stamp


# -- what an adapter sends (host side) ---------------------------------------------------


@dataclass(frozen=True, slots=True, init=False)
class FrameEvent:
    """A frame the adapter received from the bus (``timestamp_ms`` after ``Z1``)."""

    frame: CanFrame
    timestamp_ms: int | None = None

    def __init__(self, frame: CanFrame, timestamp_ms: int | None = None) -> None:
        # The slots' own setters (one event per received frame), as in CanFrame.
        _SET_EVENT_FRAME(self, frame)
        _SET_EVENT_STAMP(self, timestamp_ms)


_SET_EVENT_FRAME = slot_setter(FrameEvent, "frame")
_SET_EVENT_STAMP = slot_setter(FrameEvent, "timestamp_ms")


@dataclass(frozen=True, slots=True)
class Reply:
    """A command reply: ``ok`` (CR), ``error`` (BEL), ``tx_ack`` (z/Z), ``status`` (F),
    ``version`` (V), ``detailed_version`` (v) or ``serial`` (N), with its text."""

    kind: str
    text: str = ""

    @property
    def status_flags(self) -> int:
        """The F byte of a ``status`` reply."""
        return int(self.text, 16)


HostEvent = FrameEvent | Reply


@dataclass
class _LineSplitter:
    """Bytes → lines on CR/BEL, bounded: an overlong line is dropped up to its terminator."""

    max_line: int = MAX_LINE
    skipped_bytes: int = 0
    overlong: int = 0
    _buf: bytearray = field(default_factory=bytearray)
    _discarding: bool = False

    def split(self, data: bytes) -> list[tuple[bytes, int]]:
        """Complete lines with their terminator byte (CR or BEL)."""
        if 7 not in data and not self._discarding:
            # The common case: CR-terminated lines only, none overlong.
            parts = bytes(data).split(b"\r")
            if self._buf:
                parts[0] = bytes(self._buf) + parts[0]
            if max(map(len, parts)) <= self.max_line:
                self._buf[:] = parts.pop()
                return [(line, 13) for line in parts]
        out: list[tuple[bytes, int]] = []
        buf = self._buf
        start = 0
        n = len(data)
        bel = -2
        while start < n:
            cr = data.find(13, start)
            if bel < start and bel != -1:  # look for the next BEL only once per BEL
                bel = data.find(7, start)
            end = cr if bel < 0 or 0 <= cr < bel else bel
            if end < 0:
                self._append(data[start:])
                break
            self._append(data[start:end])
            if self._discarding:
                self._discarding = False
                self.skipped_bytes += 1
            else:
                out.append((bytes(buf), data[end]))
            buf.clear()
            start = end + 1
        return out

    def _append(self, chunk: bytes) -> None:
        if self._discarding:
            self.skipped_bytes += len(chunk)
            return
        self._buf += chunk
        if len(self._buf) > self.max_line:
            self.overlong += 1
            self.skipped_bytes += len(self._buf)
            self._buf.clear()
            self._discarding = True

    @property
    def buffered(self) -> int:
        return len(self._buf)

    def flush(self) -> int:
        n = len(self._buf)
        self.skipped_bytes += n
        self._buf.clear()
        self._discarding = False
        return n


_SIMPLE_REPLIES = {ord("F"): ("status", 2), ord("V"): ("version", 4),
                   ord("v"): ("detailed_version", 4), ord("N"): ("serial", 4)}


@dataclass
class HostDecoder:
    """Adapter → host bytes in, :data:`HostEvent` s out; never raises on bad input."""

    frames: int = 0
    bad_lines: int = 0
    errors: Counter[str] = field(default_factory=Counter)
    _lines: _LineSplitter = field(default_factory=_LineSplitter)

    def feed(self, data: bytes) -> list[HostEvent]:
        """Consume ``data``; return every complete event in it, in order."""
        out: list[HostEvent] = []
        for line, term in self._lines.split(data):
            line = line.lstrip(b"\n")  # a CRLF-terminating clone
            event = self._event(line, term)
            if event is not None:
                out.append(event)
        return out

    def _bad(self, line: bytes, kind: str) -> None:
        self.bad_lines += 1
        self.errors[kind] += 1
        self._lines.skipped_bytes += len(line) + 1

    def _event(self, line: bytes, term: int) -> HostEvent | None:
        if term == 7:
            if line:  # garbage in front of a BEL: the BEL itself is still a reply
                self.bad_lines += 1
                self.errors["bad_line"] += 1
                self._lines.skipped_bytes += len(line)
            return Reply("error")
        if not line:
            return Reply("ok")
        head = line[0]
        if head in _ID_DIGITS:
            try:
                frame, stamp = parse_frame(line)
            except ProtocolError:
                self._bad(line, "bad_frame")
                return None
            self.frames += 1
            return FrameEvent(frame, stamp)
        if line in (b"z", b"Z"):
            return Reply("tx_ack", line.decode())
        simple = _SIMPLE_REPLIES.get(head)
        if simple is not None:
            kind, n = simple
            body = line[1:]
            valid = len(body) == n and (_is_hex(body) if kind == "status" else
                                        all(48 <= c < 127 and c != 32 for c in body))
            if valid:
                return Reply(kind, body.decode("ascii"))
        self._bad(line, "bad_line")
        return None

    @property
    def skipped_bytes(self) -> int:
        """Bytes that were not part of any valid line."""
        return self._lines.skipped_bytes

    @property
    def buffered(self) -> int:
        """Bytes of an incomplete line."""
        return self._lines.buffered

    def flush(self) -> int:
        """End of input: drop the incomplete tail; returns its length."""
        return self._lines.flush()

    def stats(self) -> dict[str, Any]:
        """Counters in the decode-stats form."""
        errors = dict(self.errors)
        if self._lines.overlong:
            errors["overlong_line"] = self._lines.overlong
        return {"frames": self.frames, "errors": errors, "skipped_bytes": self.skipped_bytes}


# -- what a host sends (adapter side) ----------------------------------------------------


@dataclass(frozen=True, slots=True)
class Command:
    """One host command line. ``kind`` is the command letter (``S``, ``O``, ``t``, ...),
    ``""`` for an empty line, ``"invalid"`` for a line that is not well formed."""

    kind: str
    raw: bytes = b""
    value: int | None = None
    frame: CanFrame | None = None


# command letter → (argument hex digits or None for none, argument is decimal?)
_ARGS: Mapping[str, int] = {"S": 1, "s": 4, "Z": 1, "M": 8, "m": 8, "U": 1, "Q": 1, "X": 1,
                            "W": 1, "A": 1}
_BARE = frozenset("OLCFVvNPA")


@dataclass
class CommandDecoder:
    """Host → adapter bytes in, :class:`Command` s out (the emulated adapter's parser)."""

    commands: int = 0
    invalid: int = 0
    _lines: _LineSplitter = field(default_factory=lambda: _LineSplitter(max_line=MAX_LINE))

    def feed(self, data: bytes) -> list[Command]:
        """Consume ``data``; one :class:`Command` per complete line (BEL counts as a line)."""
        out = []
        for line, _term in self._lines.split(data):
            cmd = self._command(line.lstrip(b"\n"))
            self.commands += 1
            if cmd.kind == "invalid":
                self.invalid += 1
            out.append(cmd)
        return out

    def _command(self, line: bytes) -> Command:
        if not line:
            return Command("", line)
        letter = chr(line[0])
        if line[0] in _ID_DIGITS:
            try:
                frame, _ = parse_frame(line, allow_timestamp=False)
            except ProtocolError:
                return Command("invalid", line)
            return Command(letter, line, frame=frame)
        arg = line[1:]
        if letter in _BARE and not arg:
            return Command(letter, line)
        n = _ARGS.get(letter)
        if n is not None and len(arg) == n and _is_hex(arg):
            return Command(letter, line, value=int(arg, 16))
        return Command("invalid", line)

    @property
    def skipped_bytes(self) -> int:
        """Bytes dropped as parts of overlong lines."""
        return self._lines.skipped_bytes


# -- replies and commands as bytes ------------------------------------------------------


def status_reply(flags: int) -> bytes:
    """``Fxx\\r``."""
    return b"F%02X\r" % (flags & 0xFF)


def version_reply(hardware: int, software: int) -> bytes:
    """``Vhhss\\r`` with two decimal digits each (python-can parses them as decimal)."""
    return b"V%02d%02d\r" % (hardware % 100, software % 100)


def detailed_version_reply(major: int, minor: int) -> bytes:
    """``vmami\\r``."""
    return b"v%02d%02d\r" % (major % 100, minor % 100)


def serial_reply(serial: str) -> bytes:
    """``Nxxxx\\r`` (four alphanumerics)."""
    if len(serial) != 4 or not serial.isalnum() or not serial.isascii():
        raise ValueError(f"serial must be 4 ASCII alphanumerics, got {serial!r}")
    return b"N" + serial.encode("ascii") + CR


def tx_ack(extended: bool) -> bytes:
    """``z\\r`` after a standard frame was queued, ``Z\\r`` after an extended one."""
    return b"Z\r" if extended else b"z\r"


def command(letter: str, arg: str = "") -> bytes:
    """One host command line, e.g. ``command("S", "6")`` → ``b"S6\\r"``."""
    return (letter + arg).encode("ascii") + CR


@dataclass
class TimestampUnwrapper:
    """Turn the adapter's wrapping 0–59 999 ms stamps into a monotonic ms count.

    The stamp gives the time modulo 60 s; the host's receive time says how many whole
    wraps went by, so a silence longer than a minute is unwrapped correctly too.
    """

    _last_stamp: int | None = None
    _last_host_ns: int = 0
    _total_ms: int = 0

    def unwrap(self, stamp_ms: int, host_ns: int) -> int:
        """Monotonic device milliseconds for ``stamp_ms`` received at ``host_ns``."""
        if self._last_stamp is None:
            self._total_ms = stamp_ms
        else:
            step = (stamp_ms - self._last_stamp) % TIMESTAMP_WRAP_MS
            elapsed_ms = max(0.0, (host_ns - self._last_host_ns) / 1e6)
            wraps = max(0, round((elapsed_ms - step) / TIMESTAMP_WRAP_MS))
            self._total_ms += step + wraps * TIMESTAMP_WRAP_MS
        self._last_stamp = stamp_ms
        self._last_host_ns = host_ns
        return self._total_ms


@dataclass
class AdapterClock:
    """Map the adapter's ``Z1`` stamps (ms, wrapping at 60 s) onto the host's clock.

    A frame is read some time after the adapter stamped it, never before, so the offset
    host − adapter of each frame is the true offset plus that delay: the smallest offset
    seen (the lower envelope) is the best estimate. It is renewed every ``window_s`` from
    that window's smallest, so a drifting adapter crystal is followed to within the
    drift over one window (100 ppm × 10 s = 1 ms); a new smallest applies at once.
    Wraps are unwrapped as :class:`TimestampUnwrapper` does (inlined: one call a frame).
    """

    window_s: float = 10.0
    _last_stamp: int = -1
    _last_host_s: float = 0.0
    _device_ms: int = 0
    _offset_s: float = math.inf
    _window_min_s: float = math.inf
    _window_end_s: float = -math.inf

    def host_time(self, stamp_ms: int, host_s: float) -> float:
        """When (host seconds) the adapter received the frame it stamped ``stamp_ms``,
        given that the host read it at ``host_s``; never later than ``host_s``."""
        last = self._last_stamp
        if 0 <= last <= stamp_ms and host_s - self._last_host_s < 30.0:
            # No wrap in between (one needs a later stamp smaller, or a minute's silence).
            self._device_ms = device_ms = self._device_ms + stamp_ms - last
        elif last < 0:
            self._device_ms = device_ms = stamp_ms
        else:  # the host's clock tells how many whole wraps went by (TimestampUnwrapper)
            step = (stamp_ms - last) % TIMESTAMP_WRAP_MS
            elapsed_ms = max(0.0, (host_s - self._last_host_s) * 1000.0)
            wraps = max(0, round((elapsed_ms - step) / TIMESTAMP_WRAP_MS))
            self._device_ms = device_ms = self._device_ms + step + wraps * TIMESTAMP_WRAP_MS
        self._last_stamp = stamp_ms
        self._last_host_s = host_s
        device_s = device_ms / 1000.0
        offset = host_s - device_s
        if offset < self._offset_s:
            self._offset_s = offset
        if offset < self._window_min_s:
            self._window_min_s = offset
        if host_s >= self._window_end_s:
            # A new window: the last one's lower envelope replaces the held offset, so a
            # slow adapter clock (offset growing) is followed too.
            self._offset_s = self._window_min_s
            self._window_min_s = offset
            self._window_end_s = host_s + self.window_s
        t = device_s + self._offset_s
        return t if t < host_s else host_s
