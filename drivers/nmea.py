"""NMEA 0183 GPS input: a sans-IO line framer and sentence codec (pynmea2), the mapping of
receiver epochs to sungate records, the sentence encoder the emulator shares, the driver.

Layers, each usable alone: :class:`NmeaFramer` (bytes → text lines), :class:`NmeaCodec`
(bytes → parsed sentences, every bad line counted by kind), :class:`NmeaEpochs` (sentences
of one receiver epoch → ``/gps/fix``, ``/gps/velocity``, ``/gps/status``, ``/gps/time``),
:class:`NmeaDecoder` (all three), :func:`decode_capture` (a whole file) and
:class:`NmeaDriver` (a serial port). Nothing here raises on bad input.
"""

from __future__ import annotations

import datetime as dt
import logging
import math
import re
from collections import Counter
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from decimal import Decimal
from typing import Any

import pynmea2

from drivers.serial_link import Publish, SerialDriver, stall_after_s
from gateway.core.clock import Clock
from gateway.core.errors import ConfigError
from gateway.core.record import Record

log = logging.getLogger(__name__)

KNOT_M_S = 0.514444  # m/s per knot, the factor gpsd uses for TPV speed
KMH_M_S = 1 / 3.6
MAX_LINE_BYTES = 1024
DEFAULT_UERE_M = 2.5
DEFAULT_BAUD = 9600
MIN_PLAUSIBLE_YEAR = 2000  # receivers send defaults such as 1980-01-05 before a fix
FRAME_ID = "gps"
NS_PER_S = 1_000_000_000
DAY_NS = 86_400 * NS_PER_S

TOPIC_FIX = "/gps/fix"
TOPIC_VELOCITY = "/gps/velocity"
TOPIC_STATUS = "/gps/status"
TOPIC_TIME = "/gps/time"

# Error kinds, as counted in ``errors``.
ERR_CHECKSUM = "checksum"
ERR_NO_CHECKSUM = "no_checksum"
ERR_PARSE = "parse"
ERR_UNKNOWN_TYPE = "unknown_type"
ERR_OVERLONG = "overlong"
ERR_FIELD = "field"
ERR_INCONSISTENT = "inconsistent"

COVARIANCE_UNKNOWN = 0
COVARIANCE_APPROXIMATED = 1

TimeReference = Callable[[int, int | None], None]

_EOL = re.compile(rb"\r\n|\r|\n")
_CHECKSUM_RE = re.compile(r"\*[0-9A-Fa-f]{2}$")
_NUM_RE = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)", re.ASCII)
_INT_RE = re.compile(r"[+-]?\d+", re.ASCII)
_DM_RE = re.compile(r"(\d+)(\d\d\.\d+)", re.ASCII)  # the shape pynmea2.dm_to_sd accepts
_LEAP_RE = re.compile(r"\d{4}60(?:\.\d*)?", re.ASCII)
_TALKER_RE = re.compile(r"[A-Z0-9]{2}")
_TYPE_RE = re.compile(r"[A-Z]{3}")
_FIELD_FORBIDDEN = frozenset("$!*,\r\n")
_EPOCH_ORDINAL = dt.date(1970, 1, 1).toordinal()
_UTC0 = dt.datetime(1970, 1, 1, tzinfo=dt.UTC)

# Sentences that carry a UTC time of day and so delimit receiver epochs.
_TIMED = frozenset({"GGA", "RMC", "GLL", "ZDA"})
# A second one of these inside an open epoch starts a new epoch even without a time.
_ONCE_PER_EPOCH = frozenset({"GGA", "RMC", "GLL", "ZDA", "VTG"})
_MAPPED = _TIMED | {"VTG", "GSA"}


# ---------------------------------------------------------------------------------------
# Framing
# ---------------------------------------------------------------------------------------
class NmeaFramer:
    """Split bytes into stripped text lines on CR, LF or CRLF; bound the line length.

    Bytes are decoded here (ASCII, ``errors='replace'``) because pynmea2 takes ``str``;
    a non-ASCII byte becomes U+FFFD and fails the checksum later.
    """

    def __init__(self, max_line_bytes: int = MAX_LINE_BYTES) -> None:
        self.max_line_bytes = max_line_bytes
        self.lines = 0
        self.blank_lines = 0
        self.skipped_bytes = 0
        self.errors: Counter[str] = Counter()
        self._buf = bytearray()
        self._after_cr = False  # the last chunk ended in CR: a leading LF belongs to it
        self._discarding = False  # inside an overlong line: drop up to the next line end

    def feed(self, data: bytes) -> list[str]:
        """The complete lines in ``data`` (plus what was buffered), blank lines left out."""
        out: list[str] = []
        if not data:
            return out
        i = 1 if self._after_cr and data[:1] == b"\n" else 0
        for m in _EOL.finditer(data, i):
            self._end_line(data[i : m.start()], out)
            i = m.end()
        if i < len(data):
            self._append(data[i:])
        self._after_cr = data.endswith(b"\r")
        return out

    def flush(self) -> list[str]:
        """The final unterminated line at end of input, if any."""
        out: list[str] = []
        if self._discarding:
            self._discarding = False
        elif self._buf:
            self._end_line(b"", out)
        self._after_cr = False
        return out

    def reset(self) -> int:
        """Drop a partial line (the link went away); returns the bytes dropped."""
        dropped = len(self._buf)
        self.skipped_bytes += dropped
        self._buf.clear()
        self._discarding = False
        self._after_cr = False
        return dropped

    def _append(self, part: bytes) -> None:
        if self._discarding:
            self.skipped_bytes += len(part)
            return
        self._buf += part
        if len(self._buf) > self.max_line_bytes:
            self._overlong(len(self._buf))
            self._buf.clear()
            self._discarding = True

    def _overlong(self, n: int) -> None:
        self.errors[ERR_OVERLONG] += 1
        self.skipped_bytes += n
        log.debug("nmea: line longer than %d bytes discarded", self.max_line_bytes)

    def _end_line(self, segment: bytes, out: list[str]) -> None:
        if self._discarding:
            self.skipped_bytes += len(segment)
            self._discarding = False
            return
        if self._buf:
            self._buf += segment
            raw = bytes(self._buf)
            self._buf.clear()
        else:
            raw = segment
        if len(raw) > self.max_line_bytes:
            self._overlong(len(raw))
            return
        text = raw.decode("ascii", errors="replace").strip()
        if not text:
            self.blank_lines += 1
            self.skipped_bytes += len(raw)
            return
        self.lines += 1
        out.append(text)


# ---------------------------------------------------------------------------------------
# Sentences
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class NmeaFrame:
    """One sentence that parsed: the pynmea2 object, its text and its quality flags."""

    msg: pynmea2.NMEASentence
    line: str
    sentence_type: str  # "GGA", "RMC", ... for talker sentences; "PMTK", "PSRF" proprietary
    talker: str  # "GP", "GN", ...; "P" for proprietary sentences
    has_checksum: bool
    arrival_ns: int | None = None


def sentence_kind(msg: pynmea2.NMEASentence) -> tuple[str, str]:
    """(sentence type, talker) of a parsed sentence, talker-agnostic: ("GGA", "GN")."""
    if isinstance(msg, pynmea2.TalkerSentence):
        return msg.sentence_type, msg.talker
    if isinstance(msg, pynmea2.ProprietarySentence):
        return "P" + msg.manufacturer, "P"
    if isinstance(msg, pynmea2.QuerySentence):
        return msg.sentence_type + "Q", msg.talker
    return type(msg).__name__, ""


class NmeaCodec:
    """Bytes in, parsed sentences out; every line that does not parse is counted by kind.

    ``strict`` (the live default) rejects a sentence without a checksum; otherwise it is
    accepted and still counted as ``no_checksum``. ``#`` comments and blank lines of
    capture files are skipped lines, not errors.
    """

    def __init__(self, *, strict: bool = True, max_line_bytes: int = MAX_LINE_BYTES) -> None:
        self.strict = strict
        self.framer = NmeaFramer(max_line_bytes)
        self.errors = self.framer.errors
        self.frames = 0
        self.comment_lines = 0
        self.sentence_types: Counter[str] = Counter()
        self.talkers: Counter[str] = Counter()
        self._rejected_bytes = 0

    @property
    def skipped_bytes(self) -> int:
        """Bytes that became no sentence (bad, overlong, comment and blank lines)."""
        return self.framer.skipped_bytes + self._rejected_bytes

    @property
    def skipped_lines(self) -> int:
        """Comment and blank lines."""
        return self.comment_lines + self.framer.blank_lines

    def feed(self, data: bytes, arrival_ns: int | None = None) -> list[NmeaFrame]:
        """The sentences completed by ``data``, stamped ``arrival_ns``."""
        return self._parse_all(self.framer.feed(data), arrival_ns)

    def flush(self, arrival_ns: int | None = None) -> list[NmeaFrame]:
        """Parse the final unterminated line at end of input."""
        return self._parse_all(self.framer.flush(), arrival_ns)

    def _parse_all(self, lines: list[str], arrival_ns: int | None) -> list[NmeaFrame]:
        frames = []
        for line in lines:
            frame = self.parse_line(line, arrival_ns)
            if frame is not None:
                frames.append(frame)
        return frames

    def parse_line(self, line: str, arrival_ns: int | None = None) -> NmeaFrame | None:
        """One stripped line → a frame, or None (counted as an error or a skipped line)."""
        if line.startswith("#"):
            self.comment_lines += 1
            self._rejected_bytes += len(line)
            return None
        # pynmea2 also takes a line without '$'; on a live link that is a torn fragment.
        if not line.startswith("$"):
            return self._reject(line, ERR_PARSE, "no '$'")
        has_checksum = _CHECKSUM_RE.search(line) is not None
        try:
            msg = pynmea2.parse(line, check=self.strict)
        except pynmea2.ChecksumError as exc:
            return self._reject(line, ERR_CHECKSUM if has_checksum else ERR_NO_CHECKSUM, exc)
        except pynmea2.SentenceTypeError as exc:
            return self._reject(line, ERR_UNKNOWN_TYPE, exc)
        except Exception as exc:  # pynmea2 sentence classes are not hardened against junk
            return self._reject(line, ERR_PARSE, exc)
        if not has_checksum:
            self.errors[ERR_NO_CHECKSUM] += 1
        kind, talker = sentence_kind(msg)
        self.frames += 1
        self.sentence_types[kind] += 1
        self.talkers[talker] += 1
        return NmeaFrame(msg, line, kind, talker, has_checksum, arrival_ns)

    def _reject(self, line: str, kind: str, why: object) -> NmeaFrame | None:
        """Count a line that is no frame; None, for ``return self._reject(...)``."""
        self.errors[kind] += 1
        # ASCII decoding with 'replace' maps each byte to one character.
        self._rejected_bytes += len(line)
        log.debug("nmea: %s: %r (%s)", kind, line[:100], why)
        return None


# ---------------------------------------------------------------------------------------
# Field conversion (pure; garbled values count one ``field`` error and become None)
# ---------------------------------------------------------------------------------------
def to_float(value: object, errors: Counter[str]) -> float | None:
    """A field as a finite float: Decimal, float, int or numeric text; empty → None."""
    if value is None or value == "":
        return None
    result: float | None = None
    if isinstance(value, (int, float, Decimal)) and not isinstance(value, bool):
        try:
            result = float(value)
        except (ValueError, OverflowError):
            result = None
    elif isinstance(value, str) and _NUM_RE.fullmatch(value):
        result = float(value)
    if result is None or not math.isfinite(result):
        errors[ERR_FIELD] += 1
        return None
    return result


def to_int(value: object, errors: Counter[str]) -> int | None:
    """A field as an int (``'08'`` → 8); empty → None."""
    if value is None or value == "":
        return None
    if isinstance(value, int) and not isinstance(value, bool):
        return value
    if isinstance(value, str) and _INT_RE.fullmatch(value):
        return int(value)
    errors[ERR_FIELD] += 1
    return None


def coordinate(raw: str, hemisphere: str, *, latitude: bool, errors: Counter[str]) -> float | None:
    """``ddmm.mmmm``/``dddmm.mmmm`` plus N/S/E/W → signed degrees; None when malformed.

    Same arithmetic as ``pynmea2.dm_to_sd`` (degrees + minutes/60), but an empty field is
    None instead of 0.0 ("null island") and minutes ≥ 60 (the MTK ``8960.000000``
    placeholder) are refused.
    """
    positive, negative, limit = ("N", "S", 90.0) if latitude else ("E", "W", 180.0)
    m = _DM_RE.fullmatch(raw or "")
    if m is None or hemisphere not in (positive, negative):
        errors[ERR_FIELD] += 1
        return None
    minutes = float(m.group(2))
    value = float(m.group(1)) + minutes / 60
    if minutes >= 60 or value > limit:
        errors[ERR_FIELD] += 1
        return None
    return -value if hemisphere == negative else value


def position(msg: pynmea2.NMEASentence, errors: Counter[str]) -> tuple[float, float] | None:
    """(latitude, longitude) of a GGA/RMC/GLL sentence, or None (validity not checked)."""
    lat = coordinate(msg.lat, msg.lat_dir, latitude=True, errors=errors)
    lon = coordinate(msg.lon, msg.lon_dir, latitude=False, errors=errors)
    if lat is None or lon is None:
        return None
    return lat, lon


def time_of_day_ns(msg: pynmea2.NMEASentence, errors: Counter[str]) -> int | None:
    """The sentence's UTC time of day in ns since midnight; None if empty or a leap second."""
    ts = msg.timestamp
    if ts is None or ts == "":
        return None
    if isinstance(ts, dt.time):
        seconds = (ts.hour * 60 + ts.minute) * 60 + ts.second
        return seconds * NS_PER_S + ts.microsecond * 1000
    if isinstance(ts, str) and _LEAP_RE.fullmatch(ts):
        return None  # 23:59:60 cannot be a datetime.time; not an error
    errors[ERR_FIELD] += 1
    return None


def utc_ns(date: dt.date, tod_ns: int) -> int:
    """UTC ns since the Unix epoch of a date plus a time of day."""
    return (date.toordinal() - _EPOCH_ORDINAL) * DAY_NS + tod_ns


def iso_utc(ns: int) -> str:
    """ISO 8601 UTC with milliseconds and ``Z`` (the form gpsd writes)."""
    sec, rem = divmod(ns, NS_PER_S)
    t = _UTC0 + dt.timedelta(seconds=sec)
    return f"{t:%Y-%m-%dT%H:%M:%S}.{rem // 1_000_000:03d}Z"


def rmc_valid(msg: pynmea2.NMEASentence) -> bool:
    """RMC status A (and a valid mode / NMEA 4.10 nav status where present)."""
    try:
        return bool(msg.is_valid)
    except Exception:  # is_valid reads lazily converted fields
        return False


def gga_valid(msg: pynmea2.NMEASentence, errors: Counter[str]) -> bool:
    """GGA fix quality above 0 (1 GPS, 2 DGPS, 4 RTK fixed, 6 dead reckoning...)."""
    quality = to_int(msg.gps_qual, errors)
    return quality is not None and quality > 0


def gll_valid(msg: pynmea2.NMEASentence) -> bool:
    """GLL status A and a mode other than N (not valid)."""
    return msg.status == "A" and msg.faa_mode != "N"


def vtg_valid(msg: pynmea2.NMEASentence) -> bool:
    """VTG mode other than N; before NMEA 2.3 there is no mode and it counts as valid."""
    return msg.faa_mode != "N"


def rmc_utc_ns(msg: pynmea2.NMEASentence, errors: Counter[str]) -> int | None:
    """UTC ns of a valid RMC with a plausible date (≥ 2000), else None.

    Only the date field counts errors here: the time field is counted once, when the
    sentence joins its epoch.
    """
    if not rmc_valid(msg):
        return None
    date = msg.datestamp
    if isinstance(date, str):
        errors[ERR_FIELD] += 1
    tod = time_of_day_ns(msg, Counter())
    if not isinstance(date, dt.date) or tod is None:
        return None
    return utc_ns(date, tod) if date.year >= MIN_PLAUSIBLE_YEAR else None


def zda_utc_ns(msg: pynmea2.NMEASentence, errors: Counter[str]) -> int | None:
    """UTC ns of a ZDA with a plausible date (≥ 2000), else None (time counted as for RMC)."""
    day, month, year = (to_int(msg.day, errors), to_int(msg.month, errors),
                        to_int(msg.year, errors))
    tod = time_of_day_ns(msg, Counter())
    if None in (day, month, year) or tod is None:
        return None
    try:
        date = dt.date(year, month, day)  # type: ignore[arg-type]
    except ValueError:
        errors[ERR_FIELD] += 1
        return None
    return utc_ns(date, tod) if date.year >= MIN_PLAUSIBLE_YEAR else None


def location_fix_data(
    latitude: float,
    longitude: float,
    altitude_m: float | None,
    *,
    hdop: float | None,
    vdop: float | None,
    stamp_ns: int | None,
    uere_m: float = DEFAULT_UERE_M,
) -> dict[str, Any]:
    """A ``foxglove.LocationFix`` payload; covariance from DOP × UERE when HDOP is known."""
    covariance = [0.0] * 9
    covariance_type = COVARIANCE_UNKNOWN
    # Unknown altitude (RMC/GLL fixes) is sent as 0.0 with covariance UNKNOWN: LocationFix
    # requires a number (NaN is not JSON) and no covariance may vouch for a made-up height.
    if hdop is not None and altitude_m is not None:
        horizontal = (hdop * uere_m) ** 2
        vertical = ((vdop if vdop is not None else 2 * hdop) * uere_m) ** 2
        covariance[0] = covariance[4] = horizontal
        covariance[8] = vertical
        covariance_type = COVARIANCE_APPROXIMATED
    sec, nsec = divmod(stamp_ns, NS_PER_S) if stamp_ns is not None else (0, 0)
    return {
        "timestamp": {"sec": sec, "nsec": nsec},
        "frame_id": FRAME_ID,
        "latitude": latitude,
        "longitude": longitude,
        "altitude": altitude_m if altitude_m is not None else 0.0,
        "position_covariance": covariance,
        "position_covariance_type": covariance_type,
    }


# ---------------------------------------------------------------------------------------
# Epochs → records
# ---------------------------------------------------------------------------------------
@dataclass(slots=True)
class _Epoch:
    tod_ns: int | None = None
    arrival_ns: int | None = None
    sentences: dict[str, list[pynmea2.NMEASentence]] = field(default_factory=dict)

    def first(self, kind: str) -> Any:
        found = self.sentences.get(kind)
        return found[0] if found else None


class NmeaEpochs:
    """Merge the sentences of one receiver epoch (same UTC time of day) into records.

    One ``/gps/fix`` per epoch, from GGA when valid, else RMC, else GLL; GGA quality 0
    and RMC/GLL status V give none. ``t_ns`` is the GPS UTC of the epoch once a date is
    known (from a valid RMC or a ZDA seen so far), else the arrival stamp (None in
    captures without one).
    """

    def __init__(
        self,
        *,
        uere_m: float = DEFAULT_UERE_M,
        errors: Counter[str] | None = None,
        on_time_reference: TimeReference | None = None,
    ) -> None:
        self.uere_m = uere_m
        self.errors: Counter[str] = errors if errors is not None else Counter()
        self.on_time_reference = on_time_reference
        self.epochs = 0
        self._epoch: _Epoch | None = None
        self._ref_ns: int | None = None  # last trusted UTC: supplies the date of a GGA
        self._last_tod: int | None = None
        self._last_topics: set[str] = set()

    @property
    def open(self) -> bool:
        """True while an epoch is collecting sentences."""
        return self._epoch is not None

    def push(self, frame: NmeaFrame) -> list[Record]:
        """Add one sentence; returns the records of the epoch it closed, if any."""
        kind = frame.sentence_type
        if kind not in _MAPPED or not isinstance(frame.msg, pynmea2.TalkerSentence):
            return []
        tod = time_of_day_ns(frame.msg, self.errors) if kind in _TIMED else None
        out: list[Record] = []
        ep = self._epoch
        if ep is not None and (
            (tod is not None and ep.tod_ns is not None and tod != ep.tod_ns)
            or (kind in _ONCE_PER_EPOCH and kind in ep.sentences)
        ):
            out = self.close()
            ep = None
        if ep is None:
            ep = self._epoch = _Epoch(arrival_ns=frame.arrival_ns)
        if ep.tod_ns is None:
            ep.tod_ns = tod
        ep.sentences.setdefault(kind, []).append(frame.msg)
        return out

    def close(self) -> list[Record]:
        """End the open epoch (next epoch began, a pause, end of input): its records."""
        ep, self._epoch = self._epoch, None
        if ep is None:
            return []
        self.epochs += 1
        records = self._records(ep)
        # A sentence that came after its epoch was closed by a pause opens the same
        # epoch again; never publish a topic twice for one epoch.
        if ep.tod_ns is not None and ep.tod_ns == self._last_tod:
            records = [r for r in records if r.topic not in self._last_topics]
            self._last_topics.update(r.topic for r in records)
        else:
            self._last_tod = ep.tod_ns
            self._last_topics = {r.topic for r in records}
        return records

    def _records(self, ep: _Epoch) -> list[Record]:
        e = self.errors
        gga, rmc, gll = ep.first("GGA"), ep.first("RMC"), ep.first("GLL")
        vtg, zda = ep.first("VTG"), ep.first("ZDA")

        rmc_time = rmc_utc_ns(rmc, e) if rmc is not None else None
        trusted_ns = rmc_time if rmc_time is not None else (
            zda_utc_ns(zda, e) if zda is not None else None)

        quality = to_int(gga.gps_qual, e) if gga is not None else None
        candidates = [(msg, pos) for msg, pos in (
            (gga, position(gga, e) if quality is not None and quality > 0 else None),
            (rmc, position(rmc, e) if rmc is not None and rmc_valid(rmc) else None),
            (gll, position(gll, e) if gll is not None and gll_valid(gll) else None),
        ) if pos is not None]
        fix_pos = candidates[0][1] if candidates else None
        from_gga = bool(candidates) and candidates[0][0] is gga
        if candidates and not all(_same_position(candidates[0], c) for c in candidates[1:]):
            # The XOR checksum misses two flips of the same bit; sentences of one epoch
            # that disagree are refused rather than guessed between.
            e[ERR_INCONSISTENT] += 1
            log.debug("nmea: epoch positions disagree: %s", [c[1] for c in candidates])
            fix_pos = None
        has_position_sentence = gga is not None or rmc is not None or gll is not None
        epoch_valid = True if fix_pos else (False if has_position_sentence else None)

        epoch_ns: int | None = None
        if trusted_ns is not None:
            epoch_ns = self._ref_ns = trusted_ns
        elif ep.tod_ns is not None and self._ref_ns is not None:
            epoch_ns = _same_day(self._ref_ns, ep.tod_ns)
            if epoch_valid:
                self._ref_ns = epoch_ns
        t_ns = epoch_ns if epoch_ns is not None else ep.arrival_ns
        recv = ep.arrival_ns

        gsa = None
        for candidate in ep.sentences.get("GSA", ()):
            if candidate.pdop or candidate.hdop or candidate.vdop:
                gsa = candidate
                break
        pdop = to_float(gsa.pdop, e) if gsa is not None else None
        vdop = to_float(gsa.vdop, e) if gsa is not None else None
        hdop = to_float(gsa.hdop, e) if gsa is not None else None
        if hdop is None and gga is not None:
            hdop = to_float(gga.horizontal_dil, e)

        out: list[Record] = []
        if fix_pos is not None:
            altitude = to_float(gga.altitude, e) if from_gga else None
            stamp = epoch_ns if epoch_ns is not None else ep.arrival_ns
            data = location_fix_data(fix_pos[0], fix_pos[1], altitude, hdop=hdop, vdop=vdop,
                                     stamp_ns=stamp, uere_m=self.uere_m)
            out.append(Record(TOPIC_FIX, t_ns, data, recv))

        velocity = self._velocity(rmc, vtg, epoch_valid)
        if velocity is not None:
            out.append(Record(TOPIC_VELOCITY, t_ns, velocity, recv))

        if gga is not None or gsa is not None:
            status = {
                "satellites": to_int(gga.num_sats, e) if gga is not None else None,
                "pdop": pdop,
                "hdop": hdop,
                "vdop": vdop,
                "fix_quality": quality,
            }
            out.append(Record(TOPIC_STATUS, t_ns, status, recv))

        if trusted_ns is not None:
            out.append(Record(TOPIC_TIME, t_ns, {"utc": iso_utc(trusted_ns), "source": "nmea"},
                              recv))
        if rmc_time is not None and self.on_time_reference is not None:
            self.on_time_reference(rmc_time, ep.arrival_ns)
        return out

    def _velocity(self, rmc: Any, vtg: Any, epoch_valid: bool | None) -> dict[str, Any] | None:
        """Speed and true course from a valid RMC, completed or replaced by a valid VTG."""
        e = self.errors
        speed = course = None
        found = False
        if rmc is not None and rmc_valid(rmc):
            found = True
            knots = to_float(rmc.spd_over_grnd, e)
            speed = knots * KNOT_M_S if knots is not None else None
            course = to_float(rmc.true_course, e)
        if vtg is not None and vtg_valid(vtg) and epoch_valid is not False:
            found = True
            if speed is None:
                kmh = to_float(vtg.spd_over_grnd_kmph, e)
                knots = to_float(vtg.spd_over_grnd_kts, e) if kmh is None else None
                if kmh is not None:
                    speed = kmh * KMH_M_S
                elif knots is not None:
                    speed = knots * KNOT_M_S
            if course is None:
                course = to_float(vtg.true_track, e)
        if not found:
            return None
        return {"speed_m_s": speed, "course_deg": course}


def _same_position(a: tuple[Any, tuple[float, float]], b: tuple[Any, tuple[float, float]]) -> bool:
    """True when two sentences of one epoch give one position, to the coarser precision."""
    (msg_a, pos_a), (msg_b, pos_b) = a, b
    for raw_a, raw_b, va, vb in ((msg_a.lat, msg_b.lat, pos_a[0], pos_b[0]),
                                 (msg_a.lon, msg_b.lon, pos_a[1], pos_b[1])):
        decimals = min(len(raw_a.partition(".")[2]), len(raw_b.partition(".")[2]))
        if abs(va - vb) > 1.001 * 10.0**-decimals / 60:  # one unit of the last minute digit
            return False
    return True


def _same_day(ref_ns: int, tod_ns: int) -> int:
    """The UTC instant with time of day ``tod_ns`` nearest to ``ref_ns`` (midnight rollover)."""
    candidate = ref_ns - ref_ns % DAY_NS + tod_ns
    if candidate - ref_ns > DAY_NS // 2:
        candidate -= DAY_NS
    elif ref_ns - candidate > DAY_NS // 2:
        candidate += DAY_NS
    return candidate


# ---------------------------------------------------------------------------------------
# Bytes → records
# ---------------------------------------------------------------------------------------
class NmeaDecoder:
    """Bytes in, sungate records out: :class:`NmeaCodec` plus :class:`NmeaEpochs`."""

    def __init__(
        self,
        *,
        strict: bool = True,
        uere_m: float = DEFAULT_UERE_M,
        max_line_bytes: int = MAX_LINE_BYTES,
        on_time_reference: TimeReference | None = None,
    ) -> None:
        self.codec = NmeaCodec(strict=strict, max_line_bytes=max_line_bytes)
        self.epochs = NmeaEpochs(uere_m=uere_m, errors=self.codec.errors,
                                 on_time_reference=on_time_reference)
        self.records = 0

    def feed(self, data: bytes, arrival_ns: int | None = None) -> list[Record]:
        """Records of the epochs that ``data`` completed."""
        return self._push(self.codec.feed(data, arrival_ns))

    def end_epoch(self) -> list[Record]:
        """Close the open epoch now (a pause in the stream ends a receiver's burst)."""
        out = self.epochs.close()
        self.records += len(out)
        return out

    def flush(self, arrival_ns: int | None = None) -> list[Record]:
        """End of input: parse the unterminated last line and close the last epoch."""
        return self._push(self.codec.flush(arrival_ns)) + self.end_epoch()

    def reset_stream(self) -> int:
        """Forget a partial line (after a disconnect); returns the bytes dropped."""
        return self.codec.framer.reset()

    def _push(self, frames: Iterable[NmeaFrame]) -> list[Record]:
        out: list[Record] = []
        for frame in frames:
            out.extend(self.epochs.push(frame))
        self.records += len(out)
        return out

    def stats(self) -> dict[str, Any]:
        """Counters for ``sungate decode`` and health: frames, errors, skipped bytes..."""
        c = self.codec
        return {
            "frames": c.frames,
            "errors": dict(c.errors),
            "skipped_bytes": c.skipped_bytes,
            "lines": c.framer.lines,
            "skipped_lines": c.skipped_lines,
            "records": self.records,
            "epochs": self.epochs.epochs,
            "sentence_types": dict(c.sentence_types),
            "talkers": dict(c.talkers),
        }


def decode_capture(
    data: bytes, *, strict: bool = False, uere_m: float = DEFAULT_UERE_M
) -> tuple[list[Record], dict[str, Any]]:
    """Decode a whole NMEA capture: (records, stats). ``t_ns`` is None until a date is known.

    Non-strict by default: capture files hold checksum-less sentences (``$POLYN``), which
    are decoded and counted as ``no_checksum``.
    """
    decoder = NmeaDecoder(strict=strict, uere_m=uere_m)
    records = decoder.feed(data)
    records += decoder.flush()
    return records, decoder.stats()


# ---------------------------------------------------------------------------------------
# Encoding (shared with firmware_mocks.nmea_gps)
# ---------------------------------------------------------------------------------------
def nmea_checksum(body: str) -> int:
    """XOR of every character between ``$`` and ``*``."""
    value = 0
    for ch in body:
        value ^= ord(ch)
    return value


def encode_sentence(talker: str, sentence_type: str, fields: Iterable[str]) -> bytes:
    """``$TTSSS,f1,...*hh\\r\\n`` with its checksum; raises ValueError on a bad field."""
    if not _TALKER_RE.fullmatch(talker) or not _TYPE_RE.fullmatch(sentence_type):
        raise ValueError(f"bad NMEA address {talker!r}{sentence_type!r}")
    values = list(fields)
    for value in values:
        if not value.isascii() or not value.isprintable() or _FIELD_FORBIDDEN & set(value):
            raise ValueError(f"bad NMEA field {value!r} in {talker}{sentence_type}")
    body = f"{talker}{sentence_type}," + ",".join(values)
    return f"${body}*{nmea_checksum(body):02X}\r\n".encode("ascii")


def format_coordinate(degrees: float, *, latitude: bool, decimals: int = 5) -> tuple[str, str]:
    """Signed degrees → (``ddmm.mmmmm`` or ``dddmm.mmmmm``, hemisphere letter)."""
    scale = 10**decimals
    # Round the minutes as an integer count first so 59.999995' carries into the degree.
    units = round(abs(degrees) * 60 * scale)
    whole_deg, rem = divmod(units, 60 * scale)
    minutes, fraction = divmod(rem, scale)
    width = 2 if latitude else 3
    text = f"{whole_deg:0{width}d}{minutes:02d}"
    if decimals > 0:
        text += f".{fraction:0{decimals}d}"
    if latitude:
        return text, "S" if degrees < 0 else "N"
    return text, "W" if degrees < 0 else "E"


def _centiseconds(utc_ns_value: int) -> int:
    return (utc_ns_value + 5_000_000) // 10_000_000


def format_time(utc_ns_value: int) -> str:
    """UTC ns → ``hhmmss.ss`` (rounded to the centisecond)."""
    day_cs = _centiseconds(utc_ns_value) % 8_640_000
    hours, rest = divmod(day_cs, 360_000)
    minutes, rest = divmod(rest, 6_000)
    seconds, cs = divmod(rest, 100)
    return f"{hours:02d}{minutes:02d}{seconds:02d}.{cs:02d}"


def utc_date(utc_ns_value: int) -> dt.date:
    """The UTC date of ``utc_ns_value`` after the same centisecond rounding as format_time."""
    return dt.date.fromordinal(_EPOCH_ORDINAL + _centiseconds(utc_ns_value) // 8_640_000)


def format_date(utc_ns_value: int) -> str:
    """UTC ns → RMC ``ddmmyy``."""
    return f"{utc_date(utc_ns_value):%d%m%y}"


@dataclass(frozen=True, slots=True)
class NmeaConfig:
    """A GPS receiver streaming NMEA 0183 on its own serial port."""

    enabled: bool = True  # read the NMEA receiver
    port: str = "/dev/ttyUSB1"  # serial port
    baud: int = 38400  # 5 Hz with all seven sentences needs > 9600 baud
    strict_checksum: bool = True  # reject sentences without a checksum
    rate_hz: float = 5.0  # epochs per second (emulator)
    raw: bool = False  # also log the raw bytes on /raw/nmea for re-decoding

    def check(self, where: str = "devices.nmea", source: str = "") -> None:
        """A rate the receiver can be held to."""
        at = f"{source}: {where}" if source else where
        if not self.rate_hz > 0:
            raise ConfigError(f"{at}.rate_hz = {self.rate_hz}; must be > 0")


# ---------------------------------------------------------------------------------------
# Driver
# ---------------------------------------------------------------------------------------
class NmeaDriver(SerialDriver):
    """An NMEA receiver on a serial port: records stamped on arrival (gateway clock).

    Same argument order as the other serial drivers (port, baud, publish, clock); NMEA
    receivers ship at :data:`DEFAULT_BAUD` (9600).

    ``time_reference(utc_ns, arrival_ns)`` is called for each valid RMC time so that the
    runtime can discipline the clock; ``arrival_ns`` is :meth:`Clock.now_ns` at arrival.
    The GPS time stays inside ``/gps/fix`` ``timestamp``.
    """

    def __init__(
        self,
        port: str,
        baud: int,
        publish: Publish,
        clock: Clock,
        *,
        strict: bool = True,
        uere_m: float = DEFAULT_UERE_M,
        time_reference: TimeReference | None = None,
        name: str = "nmea",
        expected_rate_hz: float = 1.0,
        **kwargs: Any,
    ) -> None:
        super().__init__(name, port, baud, publish, clock, **kwargs)
        self.time_reference = time_reference
        self.decoder = NmeaDecoder(strict=strict, uere_m=uere_m,
                                   on_time_reference=self._time_reference)
        self._errors_seen: Counter[str] = Counter()
        self.stall_s = stall_after_s(expected_rate_hz, clock)
        self._last_frame_ns: int | None = None  # clock time of the last valid sentence
        self._frames_seen = 0

    @classmethod
    def from_config(cls, cfg: NmeaConfig, publish: Publish, clock: Clock, *,
                    source: str = "") -> NmeaDriver:
        """The driver of a ``[devices.nmea]`` table; its RMC times discipline ``clock``
        (GPS UTC sets the gateway axis when the host booted with a wrong date)."""
        def time_reference(utc_ns: int, arrival_ns: int | None) -> None:
            if arrival_ns is None:
                return
            step = clock.discipline(utc_ns, clock.from_utc_ns(arrival_ns), "nmea")
            if step:
                log.warning("gateway clock stepped by %.3f s to GPS time", step / 1e9)

        return cls(cfg.port, cfg.baud, publish, clock, strict=cfg.strict_checksum,
                   time_reference=time_reference, raw=cfg.raw, expected_rate_hz=cfg.rate_hz)

    def on_open(self) -> None:
        """A fresh link: whatever was half-received belongs to the old one."""
        self.decoder.reset_stream()
        self._last_frame_ns = None

    def on_bytes(self, data: bytes, t_ns: int) -> None:
        """Feed the decoder; publish the epochs that completed."""
        self._publish_all(self.decoder.feed(data, t_ns))
        if self.decoder.codec.frames > self._frames_seen:
            self._frames_seen = self.decoder.codec.frames
            self._last_frame_ns = t_ns
            self.counters.unstall()
        else:
            self._check_silence(t_ns)

    def on_idle(self, t_ns: int) -> None:
        """A quiet read timeout ends the receiver's burst: publish its epoch now."""
        if self.decoder.epochs.open:
            self._publish_all(self.decoder.end_epoch())
        self._check_silence(t_ns)

    def _check_silence(self, t_ns: int) -> None:
        """No valid sentence for ``stall_s`` (a line of noise counts as silence)."""
        if self._last_frame_ns is None:
            self._last_frame_ns = t_ns
            return
        silent_s = (t_ns - self._last_frame_ns) / 1e9
        if silent_s > self.stall_s:
            self.counters.stall(f"no valid sentence on {self.port} at {self.baud} baud "
                                f"for {silent_s:.0f} s")

    def on_close(self, t_ns: int) -> None:
        """Drop the torn line, publish the last complete epoch."""
        self.decoder.reset_stream()
        self._publish_all(self.decoder.end_epoch())

    def _time_reference(self, utc_ns_value: int, arrival_ns: int | None) -> None:
        if self.time_reference is not None and arrival_ns is not None:
            try:
                self.time_reference(utc_ns_value, arrival_ns)
            except Exception:  # a faulty consumer must not stop acquisition
                log.exception("nmea: time_reference callback failed")

    def _publish_all(self, records: list[Record]) -> None:
        for r in records:
            stamp = r.recv_ns if r.recv_ns is not None else self.clock.now_ns()
            try:
                self.publish(Record(r.topic, stamp, r.data, stamp))
            except Exception:  # a faulty subscriber must not kill the reader thread
                log.exception("nmea: publish failed")
                self.counters.error("publish")
                continue
            self.counters.records += 1
        self._sync_counters()

    def _sync_counters(self) -> None:
        codec = self.decoder.codec
        self.counters.frames = codec.frames
        self.counters.skipped_bytes = codec.skipped_bytes
        for kind, total in codec.errors.items():
            delta = total - self._errors_seen[kind]
            if delta:
                self.counters.error(kind, delta)
                self._errors_seen[kind] = total

    def stats(self) -> Mapping[str, Any]:
        """The decoder's counters (sentence types, skipped lines, ...)."""
        return self.decoder.stats()
