"""What speaks on a serial port: the car's devices recognised from their bytes, sans-IO.

``Listener`` takes the bytes a port gave at one baud and says which device protocol they
are (WIT binary, NMEA, the DAQ stream's frames), by the same decoders the drivers use, so
a recognised device is one its driver will read. ``QUERIES`` are the read-only questions
a silent port is asked (the DAQ board's serial number, an slcan adapter's version): they
change no device setting, and the other devices ignore them.
"""

from __future__ import annotations

import datetime as dt
from collections import Counter
from dataclasses import dataclass, field

from drivers import lawicel
from drivers.daq import stream_protocol as sp
from drivers.nmea import NmeaCodec
from drivers.wtgahrs1 import WitDecoder

WIT_MIN_PACKETS, WIT_MIN_TYPES = 3, 2  # the driver's own acceptance rule for a baud
NMEA_MIN_SENTENCES = 2

DAQ_QUERY = "?DEV:MFGSER"
#: (device, bytes to send) asked, in order, of a port on which nothing was heard. Each
#: leaves neither device a half line: the slcan question starts with a CR (ending any junk
#: in an adapter's buffer); the DAQ's starts with LF (ending the ``\rV\r`` a DAQ board
#: was sent: a NAK) and ends with CR (the line end of an adapter; the board strips it).
QUERIES: tuple[tuple[str, bytes], ...] = (
    ("slcan", b"\rV\r"),
    ("usb2000", b"\n" + sp.command_bytes(DAQ_QUERY) + b"\r"),
)


@dataclass(frozen=True, slots=True)
class Found:
    """A device recognised on a port: its name in ``[devices.*]`` terms and what showed it."""

    device: str  # "wtgahrs1", "nmea", "usb2000" or "slcan"
    detail: str


@dataclass
class Listener:
    """Bytes heard at one baud in, a verdict out (:meth:`verdict`)."""

    wit: WitDecoder = field(default_factory=WitDecoder)
    nmea: NmeaCodec = field(default_factory=lambda: NmeaCodec(strict=True))
    daq: sp.StreamDecoder = field(default_factory=sp.StreamDecoder)
    slcan: lawicel.HostDecoder = field(default_factory=lawicel.HostDecoder)
    wit_types: Counter[int] = field(default_factory=Counter)
    talkers: Counter[str] = field(default_factory=Counter)
    sentences: int = 0
    daq_frames: int = 0
    daq_serial: str = ""
    slcan_version: str = ""
    heard: int = 0
    gps_utc_ns: int | None = None  # the last valid RMC time (UTC)
    gps_seen_ns: int | None = None  # the system time it was read at

    def feed(self, data: bytes, system_ns: int | None = None) -> None:
        """Bytes from the port, read at ``system_ns`` (for the GPS clock check)."""
        self.heard += len(data)
        for frame in self.wit.feed(data):
            self.wit_types[frame.type_byte] += 1
        for sentence in self.nmea.feed(data):
            self.sentences += 1
            self.talkers[sentence.talker] += 1
            if sentence.sentence_type == "RMC" and getattr(sentence.msg, "status", "") == "A":
                moment = getattr(sentence.msg, "datetime", None)
                if isinstance(moment, dt.datetime):
                    utc = moment if moment.tzinfo else moment.replace(tzinfo=dt.UTC)
                    self.gps_utc_ns = int(utc.timestamp() * 1e9)
                    self.gps_seen_ns = system_ns
        for item in self.daq.feed(data):
            self.daq_frames += 1
            if isinstance(item, sp.Reply) and sp.reply_for(DAQ_QUERY, item.text):
                self.daq_serial = sp.reply_value(item.text)
        for event in self.slcan.feed(data):
            if isinstance(event, lawicel.Reply) and event.kind == "version":
                self.slcan_version = event.text

    def verdict(self) -> Found | None:
        """The device these bytes come from, or None."""
        packets = sum(self.wit_types.values())
        if packets >= WIT_MIN_PACKETS and len(self.wit_types) >= WIT_MIN_TYPES:
            types = " ".join(f"0x{t:02X}" for t in sorted(self.wit_types))
            return Found("wtgahrs1", f"{packets} WIT packets of types {types}")
        if self.sentences >= NMEA_MIN_SENTENCES:
            talkers = ", ".join(sorted(self.talkers))
            return Found("nmea", f"{self.sentences} NMEA sentences (talker {talkers})")
        if self.daq_serial or self.daq_frames:
            serial = f", serial {self.daq_serial}" if self.daq_serial else ""
            return Found("usb2000", f"DAQ stream protocol{serial}")
        if self.slcan_version:
            return Found("slcan", f"LAWICEL adapter, version {self.slcan_version}")
        return None
