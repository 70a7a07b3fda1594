"""WitMotion WTGAHRS1 GPS/IMU: WIT standard protocol codec, configuration frames, driver.

Facts and their sources are in docs/devices/wtgahrs1.md. Output packets are 11 bytes
``55 TYPE payload[8] SUM``; configuration frames are ``FF AA reg valueL valueH``. Packet
layouts are declared once in :data:`LAYOUTS` and read by both the decoder and the
encoder. Scalings marked *corrected* there (lon/lat ``dddmm.mmmmm``, GPS yaw /100,
DOP /100) are the ones used here.
"""

from __future__ import annotations

import functools
import logging
import math
import struct
from collections import Counter
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from drivers.frame_buffer import FrameBuffer
from drivers.serial_link import LINK_ERRORS, SerialDriver, stall_after_s
from gateway.core.clock import Clock
from gateway.core.errors import ConfigError
from gateway.core.record import Record
from gateway.core.tables import check_choices

log = logging.getLogger(__name__)

HEADER = 0x55
PACKET_LEN = 11
CONFIG_HEADER = b"\xff\xaa"
G = 9.80665

# -- packet layouts ----------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Layout:
    """One packet type: payload struct, field names and the linear scale of each field.

    ``scales[i]`` turns raw field *i* into its engineering value; None means the field
    has a special conversion (lon/lat) or stays raw.
    """

    type_byte: int
    name: str
    fmt: str
    fields: tuple[str, ...]
    scales: tuple[float | None, ...]
    rsw_bit: int | None

    @property
    def struct(self) -> struct.Struct:
        """The payload's struct (8 bytes, little-endian), compiled once per format."""
        return _compiled(self.fmt)


@functools.cache
def _compiled(fmt: str) -> struct.Struct:
    """struct.Struct(fmt), kept: compiling it per packet was an eighth of the decoding."""
    return struct.Struct(fmt)


_ACC = 16.0 / 32768
_GYRO = 2000.0 / 32768
_ANGLE = 180.0 / 32768
_Q = 1.0 / 32768

LAYOUTS: Mapping[int, Layout] = {
    lay.type_byte: lay
    for lay in (
        Layout(0x50, "time", "<BBBBBBH", ("yy", "mo", "dd", "hh", "mi", "ss", "ms"),
               (None,) * 7, 0),
        Layout(0x51, "acceleration", "<hhhh", ("ax_g", "ay_g", "az_g", "temp_c"),
               (_ACC, _ACC, _ACC, 0.01), 1),
        Layout(0x52, "angular_rate", "<hhhh", ("wx_dps", "wy_dps", "wz_dps", "temp_c"),
               (_GYRO, _GYRO, _GYRO, 0.01), 2),
        Layout(0x53, "angle", "<hhhH", ("roll_deg", "pitch_deg", "yaw_deg", "version"),
               (_ANGLE, _ANGLE, _ANGLE, None), 3),
        Layout(0x54, "magnetometer", "<hhhh", ("hx", "hy", "hz", "temp_c"),
               (None, None, None, 0.01), 4),
        Layout(0x55, "port_status", "<HHHH", ("d0", "d1", "d2", "d3"), (None,) * 4, 5),
        Layout(0x56, "pressure_height", "<ii", ("pressure_pa", "height_m"), (None, 0.01), 6),
        Layout(0x57, "lon_lat", "<ii", ("lon_deg", "lat_deg"), (None, None), 7),
        Layout(0x58, "gps_height_yaw_speed", "<hHi",
               ("gps_height_m", "gps_yaw_deg", "ground_speed_kmh"), (0.1, 0.01, 0.001), 8),
        Layout(0x59, "quaternion", "<hhhh", ("q0", "q1", "q2", "q3"), (_Q, _Q, _Q, _Q), 9),
        Layout(0x5A, "satellites_dop", "<HHHH", ("satellites", "pdop", "hdop", "vdop"),
               (None, 0.01, 0.01, 0.01), 10),
        Layout(0x5F, "register_reply", "<HHHH", ("r0", "r1", "r2", "r3"), (None,) * 4, None),
    )
}
VALID_TYPES = frozenset(LAYOUTS)
GPS_TYPES = frozenset({0x57, 0x58, 0x5A})
#: RSW of the reference car's unit: 51 52 53 54 56 57 58 59 5A (the capture's unit).
RSW_REFERENCE = 0x07DE


def checksum(data: bytes) -> int:
    """Low byte of the sum of ``data`` (header and type byte included)."""
    return sum(data) & 0xFF


def ddmm_to_degrees(raw: int) -> float:
    """Corrected 0x57 decoding: ``|raw|`` is ``dddmm.mmmmm`` without the point; sign kept."""
    mag = abs(raw)
    value = mag // 10_000_000 + (mag % 10_000_000) / 100_000 / 60
    return -value if raw < 0 else float(value)


def degrees_to_ddmm(value: float) -> int:
    """Inverse of :func:`ddmm_to_degrees`, rounded to the 1e-5 minute LSB."""
    mag = abs(value)
    deg = int(mag)
    minutes_e5 = round((mag - deg) * 60 * 100_000)
    if minutes_e5 >= 6_000_000:  # rounding carried into the next degree
        deg, minutes_e5 = deg + 1, minutes_e5 - 6_000_000
    raw = deg * 10_000_000 + minutes_e5
    return -raw if value < 0 else raw


# -- frames ------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class WitFrame:
    """One valid output packet: type, raw payload fields and stream offset."""

    type_byte: int
    raw: tuple[int, ...]
    offset: int = 0

    @property
    def layout(self) -> Layout:
        """The packet's layout."""
        return LAYOUTS[self.type_byte]

    def values(self) -> dict[str, float | int]:
        """Engineering values by field name (units in the names)."""
        lay = self.layout
        if self.type_byte == 0x57:
            lon, lat = self.raw
            return {"lon_deg": ddmm_to_degrees(lon), "lat_deg": ddmm_to_degrees(lat)}
        return {
            name: (raw if scale is None else raw * scale)
            for name, raw, scale in zip(lay.fields, self.raw, lay.scales, strict=True)
        }


def encode_packet(type_byte: int, raw: Iterable[int]) -> bytes:
    """Bytes of one output packet from its raw fields."""
    lay = LAYOUTS[type_byte]
    body = bytes((HEADER, type_byte)) + lay.struct.pack(*raw)
    return body + bytes((checksum(body),))


def raw_from_values(type_byte: int, values: Mapping[str, float]) -> tuple[int, ...]:
    """Raw fields from engineering values (the encoder's inverse of :meth:`WitFrame.values`).

    Values outside a field's range are clamped, as the device saturates.
    """
    lay = LAYOUTS[type_byte]
    if type_byte == 0x57:
        return (degrees_to_ddmm(values["lon_deg"]), degrees_to_ddmm(values["lat_deg"]))
    out = []
    for name, scale, code in zip(lay.fields, lay.scales, _codes(lay.fmt), strict=True):
        v = values.get(name, 0)
        r = round(v / scale) if scale is not None else round(v)
        lo, hi = _RANGES[code]
        out.append(min(hi, max(lo, r)))
    return tuple(out)


def encode_values(type_byte: int, values: Mapping[str, float]) -> bytes:
    """Bytes of one output packet from engineering values."""
    return encode_packet(type_byte, raw_from_values(type_byte, values))


_RANGES = {"B": (0, 255), "H": (0, 65535), "h": (-32768, 32767),
           "i": (-(2**31), 2**31 - 1)}


def _codes(fmt: str) -> str:
    return fmt.lstrip("<")


# -- sans-IO decoder ---------------------------------------------------------------------


@dataclass
class WitDecoder(FrameBuffer):
    """Bytes in, frames out: the sliding-window framer (docs/devices/wtgahrs1.md, "Framer rule").

    After a bad header or checksum exactly one byte is dropped and the scan restarts, so
    a good packet right behind garbage is never stepped over. The buffer never holds more
    than one packet's worth of unconsumed bytes between calls.
    """

    frames: int = 0
    by_type: Counter[int] = field(default_factory=Counter)
    bad_checksums: int = 0

    def feed(self, data: bytes) -> list[WitFrame]:
        """Consume ``data``; return every complete valid packet in it, in order."""
        buf = self._buf
        buf += data
        out: list[WitFrame] = []
        i = 0
        n = len(buf)
        while n - i >= 2:
            if buf[i] != HEADER:
                j = buf.find(HEADER, i + 1)
                j = n if j < 0 else j
                self.skipped_bytes += j - i
                i = j
                continue
            t = buf[i + 1]
            if t not in VALID_TYPES:
                self.skipped_bytes += 1
                i += 1
                continue
            if n - i < PACKET_LEN:
                break
            if sum(buf[i : i + 10]) & 0xFF != buf[i + 10]:
                self.bad_checksums += 1
                self.skipped_bytes += 1
                i += 1
                continue
            raw = LAYOUTS[t].struct.unpack_from(buf, i + 2)
            out.append(WitFrame(t, raw, self._offset + i))
            self.frames += 1
            self.by_type[t] += 1
            i += PACKET_LEN
        if i:
            del buf[:i]
            self._offset += i
        if len(buf) > PACKET_LEN - 1 and buf[0] != HEADER:  # defensive bound
            self.skipped_bytes += len(buf)
            self._offset += len(buf)
            buf.clear()
        return out

    def stats(self) -> dict[str, Any]:
        """Counters in the contract's decode-stats form."""
        return {
            "frames": self.frames,
            "errors": {"bad_checksum": self.bad_checksums} if self.bad_checksums else {},
            "skipped_bytes": self.skipped_bytes,
            "frames_by_type": {f"0x{t:02X}": n for t, n in sorted(self.by_type.items())},
        }


# -- configuration (host → device) --------------------------------------------------------

REG_SAVE, REG_CALSW, REG_RSW, REG_RRATE, REG_BAUD = 0x00, 0x01, 0x02, 0x03, 0x04
REG_READ, REG_KEY = 0x27, 0x69
KEY_UNLOCK = 0xB588
UNLOCK_WINDOW_S = 10.0
#: ≥100 ms after unlock and between commands satisfies every source
#: (docs/devices/wtgahrs1.md, "Configuration sequence").
COMMAND_GAP_S = 0.1

RATE_CODES: Mapping[float, int] = {
    0.2: 0x01, 0.5: 0x02, 1.0: 0x03, 2.0: 0x04, 5.0: 0x05, 10.0: 0x06, 20.0: 0x07,
    50.0: 0x08, 100.0: 0x09, 125.0: 0x0A, 200.0: 0x0B,
}
RATE_BY_CODE: Mapping[int, float] = {v: k for k, v in RATE_CODES.items()}
RATE_SINGLE_SHOT, RATE_STOP = 0x0C, 0x0D
BAUD_CODES: Mapping[int, int] = {
    4800: 0x01, 9600: 0x02, 19200: 0x03, 38400: 0x04, 57600: 0x05, 115200: 0x06,
    230400: 0x07, 460800: 0x08, 921600: 0x09,
}
BAUD_BY_CODE: Mapping[int, int] = {v: k for k, v in BAUD_CODES.items()}
#: Probe order of docs/devices/wtgahrs1.md, "Baud probing": the two common defaults first.
PROBE_ORDER: tuple[int, ...] = (9600, 115200, 230400, 57600, 38400, 19200, 4800, 460800, 921600)


def config_frame(register: int, value: int) -> bytes:
    """``FF AA reg valueL valueH`` (built as bytes, never from a str)."""
    if not 0 <= register <= 0xFF or not 0 <= value <= 0xFFFF:
        raise ValueError(f"register 0x{register:X} / value 0x{value:X} out of range")
    return CONFIG_HEADER + bytes((register, value & 0xFF, value >> 8))


def unlock() -> bytes:
    """Unlock writes (KEY = 0xB588); the device re-locks after 10 s."""
    return config_frame(REG_KEY, KEY_UNLOCK)


def save() -> bytes:
    """Store settings in flash."""
    return config_frame(REG_SAVE, 0x0000)


def reboot() -> bytes:
    """Software reset."""
    return config_frame(REG_SAVE, 0x00FF)


def factory_defaults() -> bytes:
    """Restore factory settings."""
    return config_frame(REG_SAVE, 0x0001)


def set_output_content(rsw: int) -> bytes:
    """Enable the packet types whose RSW bits are set (bit n → type 0x50 + n)."""
    return config_frame(REG_RSW, rsw)


def set_output_rate(rate_hz: float) -> bytes:
    """Set the output rate; only the device's discrete rates exist."""
    try:
        return config_frame(REG_RRATE, RATE_CODES[float(rate_hz)])
    except KeyError:
        allowed = ", ".join(f"{r:g}" for r in RATE_CODES)
        raise ValueError(f"output rate {rate_hz!r} Hz not supported; allowed: {allowed}") from None


def set_baud(baud: int) -> bytes:
    """Change the UART baud; the device switches at once."""
    try:
        return config_frame(REG_BAUD, BAUD_CODES[int(baud)])
    except KeyError:
        allowed = ", ".join(str(b) for b in BAUD_CODES)
        raise ValueError(f"baud {baud!r} not supported; allowed: {allowed}") from None


def read_register(address: int) -> bytes:
    """Ask for registers address..address+3; the reply is one 0x5F packet."""
    return config_frame(REG_READ, address)


def calibrate(mode: int) -> bytes:
    """Start (or with mode 0, end) a calibration."""
    return config_frame(REG_CALSW, mode)


def rsw_types(rsw: int) -> tuple[int, ...]:
    """Packet types enabled by an RSW mask, in output order."""
    return tuple(0x50 + b for b in range(11) if rsw >> b & 1)


def rsw_from_types(types: Iterable[int]) -> int:
    """RSW mask enabling ``types``."""
    mask = 0
    for t in types:
        if not 0x50 <= t <= 0x5A:
            raise ValueError(f"packet type 0x{t:02X} is not controlled by RSW")
        mask |= 1 << (t - 0x50)
    return mask


def min_baud(n_types: int, rate_hz: float) -> int:
    """Smallest baud that carries ``n_types`` packets at ``rate_hz`` (8N1: 10 bits/byte)."""
    return math.ceil(PACKET_LEN * 10 * n_types * rate_hz)


@dataclass(frozen=True, slots=True)
class ConfigStep:
    """A frame to send, then how long to wait before the next one."""

    frame: bytes
    wait_s: float
    what: str


def plan_configuration(
    commands: Iterable[tuple[bytes, str]],
    *,
    gap_s: float = COMMAND_GAP_S,
    window_s: float = UNLOCK_WINDOW_S,
    save_at_end: bool = True,
) -> list[ConfigStep]:
    """The paced sequence: unlock, commands ≥ ``gap_s`` apart, save.

    The device re-locks ``window_s`` after an unlock, so a long list gets a fresh
    unlock before the window (less a safety margin of two gaps) would run out
    (docs/devices/wtgahrs1.md, "Configuration sequence").
    """
    steps = [ConfigStep(unlock(), gap_s, "unlock")]
    since_unlock = gap_s
    budget = window_s - 2 * gap_s
    for frame, what in commands:
        if since_unlock + gap_s > budget:
            steps.append(ConfigStep(unlock(), gap_s, "unlock"))
            since_unlock = gap_s
        steps.append(ConfigStep(frame, gap_s, what))
        since_unlock += gap_s
    if save_at_end:
        if since_unlock + gap_s > budget:
            steps.append(ConfigStep(unlock(), gap_s, "unlock"))
        steps.append(ConfigStep(save(), gap_s, "save"))
    return steps


@dataclass(frozen=True, slots=True)
class ConfigFrame:
    """A configuration frame as the device sees it."""

    register: int
    value: int


@dataclass
class ConfigDecoder:
    """The device side of configuration: bytes in, ``FF AA`` frames out (the emulator's)."""

    frames: int = 0
    skipped_bytes: int = 0
    _buf: bytearray = field(default_factory=bytearray)

    def feed(self, data: bytes) -> list[ConfigFrame]:
        """Consume host bytes; return complete frames (resync on ``FF AA``)."""
        buf = self._buf
        buf += data
        out: list[ConfigFrame] = []
        while True:
            j = buf.find(CONFIG_HEADER)
            if j < 0:
                keep = 1 if buf[-1:] == b"\xff" else 0
                self.skipped_bytes += len(buf) - keep
                del buf[: len(buf) - keep]
                return out
            if j:
                self.skipped_bytes += j
                del buf[:j]
            if len(buf) < 5:
                return out
            out.append(ConfigFrame(buf[2], buf[3] | buf[4] << 8))
            self.frames += 1
            del buf[:5]


# -- baud probing ------------------------------------------------------------------------


def probe_order(configured: int | None) -> tuple[int, ...]:
    """Bauds to try: the configured one, then the order of docs/devices/wtgahrs1.md,
    "Baud probing"."""
    order = [configured] if configured else []
    order += [b for b in PROBE_ORDER if b != configured]
    return tuple(order)


def probe_listen_s(rate_hz: float | None) -> float:
    """How long to listen at one baud: max(0.3 s, 3 output periods)."""
    return 0.3 if not rate_hz else max(0.3, 3.0 / rate_hz)


@dataclass
class BaudJudge:
    """Acceptance rule: ≥ 3 valid packets of ≥ 2 types, or a 0x5F reply.

    One packet is no proof: at a wrong baud random bytes pass the 8-bit checksum 1 time
    in 256 (docs/devices/wtgahrs1.md, "Baud probing").
    """

    packets: int = 0
    types: set[int] = field(default_factory=set)
    register_reply: bool = False

    def add(self, frames: Iterable[WitFrame]) -> bool:
        """Count ``frames``; True once the baud is proven."""
        for f in frames:
            if f.type_byte == 0x5F:
                self.register_reply = True
            self.packets += 1
            self.types.add(f.type_byte)
        return self.accepted

    @property
    def accepted(self) -> bool:
        """True once the rule is met."""
        return self.register_reply or (self.packets >= 3 and len(self.types) >= 2)


# -- output cycles → records --------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Cycle:
    """One output period's packets (one of each enabled type), stamped by its first packet."""

    frames: Mapping[int, WitFrame]
    t_ns: int | None


@dataclass
class CycleAssembler:
    """Groups packets into output cycles: a type already in the group starts a new one.

    This keeps working after an RSW change (docs/devices/wtgahrs1.md, "Output cycle").
    Register replies (0x5F) are not part of a cycle and are handed back separately by
    :meth:`add`.
    """

    _frames: dict[int, WitFrame] = field(default_factory=dict)
    _t_ns: int | None = None

    def add(self, frame: WitFrame, t_ns: int | None) -> Cycle | None:
        """Add ``frame`` (arrived at ``t_ns``); return the cycle it completed, if any."""
        done = None
        if frame.type_byte in self._frames:
            done = self.flush()
        if not self._frames:
            self._t_ns = t_ns
        self._frames[frame.type_byte] = frame
        return done

    def flush(self) -> Cycle | None:
        """Close the open group (on idle, on close, at end of input)."""
        if not self._frames:
            return None
        cycle = Cycle(self._frames, self._t_ns)
        self._frames = {}
        self._t_ns = None
        return cycle

    @property
    def pending(self) -> bool:
        """True while a group is open."""
        return bool(self._frames)

SpeedUnit = Literal["km/h", "m/s"]


@dataclass(frozen=True, slots=True)
class RecordOptions:
    """How packets become records: the unverified speed unit and the GPS error model."""

    # datasheet unit; UNVERIFIED (docs/devices/wtgahrs1.md, "Ground speed: unit unverified")
    ground_speed_unit: str = "km/h"
    uere_m: float = 2.5  # user-equivalent range error for the HDOP-based covariance
    frame_id: str = "gps"


def _location_fix(t_ns: int | None, lat: float, lon: float, alt: float,
                  hdop: float | None, vdop: float | None, uere_m: float,
                  frame_id: str) -> dict[str, Any]:
    t = t_ns or 0
    cov = [0.0] * 9
    cov_type = 0
    if hdop is not None and hdop > 0:
        h2 = (hdop * uere_m) ** 2
        v2 = ((vdop if vdop else 2 * hdop) * uere_m) ** 2
        cov[0], cov[4], cov[8] = h2, h2, v2
        cov_type = 1  # APPROXIMATED
    return {
        "timestamp": {"sec": t // 1_000_000_000, "nsec": t % 1_000_000_000},
        "frame_id": frame_id,
        "latitude": lat,
        "longitude": lon,
        "altitude": alt,
        "position_covariance": cov,
        "position_covariance_type": cov_type,
    }


def cycle_records(cycle: Cycle, options: RecordOptions = RecordOptions()) -> list[Record]:
    """The sungate records of one output cycle, all stamped with the cycle's time."""
    f = cycle.frames
    t = cycle.t_ns
    recs: list[Record] = []

    def add(topic: str, data: dict[str, Any]) -> None:
        recs.append(Record(topic, t, data, t))

    if 0x50 in f:
        v = f[0x50].values()
        # Zone unknown (docs/devices/wtgahrs1.md, "0x50 time: zone unknown"): ISO 8601
        # without designator, never "Z".
        add("/gps/time", {
            "utc": f"{2000 + v['yy']:04d}-{v['mo']:02d}-{v['dd']:02d}T"
                   f"{v['hh']:02d}:{v['mi']:02d}:{v['ss']:02d}.{v['ms']:03d}",
            "source": "wtgahrs1", "zone_known": False,
        })
    if 0x51 in f:
        v = f[0x51].values()
        add("/imu/accel", {"x_m_s2": v["ax_g"] * G, "y_m_s2": v["ay_g"] * G,
                           "z_m_s2": v["az_g"] * G})
        add("/imu/temperature", {"celsius": v["temp_c"]})
    if 0x52 in f:
        v = f[0x52].values()
        add("/imu/gyro", {"x_rad_s": math.radians(v["wx_dps"]),
                          "y_rad_s": math.radians(v["wy_dps"]),
                          "z_rad_s": math.radians(v["wz_dps"])})
    if 0x53 in f:
        v = f[0x53].values()
        add("/imu/attitude", {"roll_deg": v["roll_deg"], "pitch_deg": v["pitch_deg"],
                              "yaw_deg": v["yaw_deg"]})
    if 0x54 in f:
        v = f[0x54].values()
        add("/imu/mag", {"x": v["hx"], "y": v["hy"], "z": v["hz"]})
    if 0x55 in f:
        add("/imu/ports", dict(f[0x55].values()))
    if 0x56 in f:
        v = f[0x56].values()
        add("/baro", {"pressure_pa": float(v["pressure_pa"]), "height_m": v["height_m"]})
    if 0x59 in f:
        v = f[0x59].values()
        add("/imu/quaternion", {"w": v["q0"], "x": v["q1"], "y": v["q2"], "z": v["q3"]})
    sats = dop = None
    if 0x5A in f:
        dop = f[0x5A].values()
        sats = int(dop["satellites"])
        add("/gps/status", {"satellites": sats, "pdop": dop["pdop"], "hdop": dop["hdop"],
                            "vdop": dop["vdop"], "fix_quality": None})
    gps = f[0x58].values() if 0x58 in f else None
    if gps is not None:
        speed = gps["ground_speed_kmh"]
        speed_m_s = speed / 3.6 if options.ground_speed_unit == "km/h" else speed
        add("/gps/velocity", {"speed_m_s": speed_m_s, "course_deg": gps["gps_yaw_deg"]})
    if 0x57 in f:
        lon_raw, lat_raw = f[0x57].raw
        no_fix = (lon_raw == 0 and lat_raw == 0) or sats == 0
        if not no_fix:
            ll = f[0x57].values()
            add("/gps/fix", _location_fix(
                t, ll["lat_deg"], ll["lon_deg"],
                gps["gps_height_m"] if gps is not None else 0.0,
                dop["hdop"] if dop else None, dop["vdop"] if dop else None,
                options.uere_m, options.frame_id))
    return recs


def decode_capture(data: bytes, options: RecordOptions = RecordOptions()) -> tuple[
        list[Record], dict[str, Any]]:
    """Decode a raw capture (``sungate decode wtgahrs1``): records without time, stats."""
    dec = WitDecoder()
    asm = CycleAssembler()
    records: list[Record] = []
    for frame in dec.feed(data):
        if frame.type_byte == 0x5F:
            continue
        cycle = asm.add(frame, None)
        if cycle is not None:
            records += cycle_records(cycle, options)
    tail = asm.flush()
    if tail is not None:
        records += cycle_records(tail, options)
    dec.flush()
    return records, dec.stats()


# -- driver ------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Wtgahrs1Config:
    """The WitMotion WTGAHRS1 GPS/IMU on a serial port.

    ``rsw``/``rate_hz`` describe the expected output; with ``configure`` they are written
    to the device (unlock, set, save, read back) at every connect.
    """

    enabled: bool = True  # read the WTGAHRS1
    port: str = "/dev/ttyUSB0"  # serial port
    baud: int = 115200  # baud to open at
    probe: bool = True  # probe other bauds when this one yields nothing
    configure: bool = False  # write rsw and rate_hz to the device at connect
    rsw: int = 0x07DE  # output content (0x51–0x54, 0x56–0x5A)
    rate_hz: float = 10.0  # output rate (0.2, 0.5, 1, 2, 5, 10, 20, 50, 100, 125, 200)
    set_baud: int | None = None  # switch the device to this baud after connecting
    ground_speed_unit: SpeedUnit = "km/h"  # unit of the 0x58 speed field
    uere_m: float = 2.5  # range error behind the HDOP-based position covariance
    raw: bool = False  # also log the raw bytes on /raw/wtgahrs1 for re-decoding

    def check(self, where: str = "devices.wtgahrs1", source: str = "") -> None:
        """Bauds and rates the device has codes for; RSW within its 11 bits."""
        at = f"{source}: {where}" if source else where
        check_choices(self, at)
        for key, baud in (("baud", self.baud), ("set_baud", self.set_baud)):
            if baud is not None and baud not in BAUD_CODES:
                raise ConfigError(f"{at}.{key} = {baud}; allowed: "
                                  f"{', '.join(map(str, BAUD_CODES))}")
        if self.rate_hz not in RATE_CODES:
            raise ConfigError(f"{at}.rate_hz = {self.rate_hz:g}; allowed: "
                              f"{', '.join(f'{r:g}' for r in RATE_CODES)}")
        if not 0 <= self.rsw <= 0x07FF:
            raise ConfigError(f"{at}.rsw = {self.rsw:#x}; allowed: 0x0000..0x07FF")


@dataclass(frozen=True, slots=True)
class Wtgahrs1Settings:
    """What the driver should make the device do; None leaves a setting as found."""

    rsw: int | None = None
    rate_hz: float | None = None
    baud: int | None = None  # switch the device to this baud after connecting
    probe: bool = True
    save: bool = True




class Wtgahrs1Driver(SerialDriver):
    """WTGAHRS1 over pyserial: probe the baud, configure, publish one record set per cycle."""

    def __init__(
        self,
        port: str,
        baud: int,
        publish: Callable[[Record], None],
        clock: Clock,
        *,
        settings: Wtgahrs1Settings = Wtgahrs1Settings(),
        options: RecordOptions = RecordOptions(),
        expected_rate_hz: float = 10.0,
        name: str = "wtgahrs1",
        **kwargs: Any,
    ) -> None:
        super().__init__(name, port, baud, publish, clock, **kwargs)
        self.settings = settings
        self.options = options
        self.expected_rate_hz = settings.rate_hz or expected_rate_hz
        self.decoder = WitDecoder()
        self.cycles = CycleAssembler()
        self.registers: dict[int, int] = {}
        self._read_address = 0x00
        self._last_valid_ns: int | None = None
        self._noise_bytes = 0
        self._in_setup = False

    @classmethod
    def from_config(cls, cfg: Wtgahrs1Config, publish: Callable[[Record], None],
                    clock: Clock, *, source: str = "") -> Wtgahrs1Driver:
        """The driver of a ``[devices.wtgahrs1]`` table; with ``configure`` it writes
        ``rsw``/``rate_hz`` to the device at every connect."""
        setup = Wtgahrs1Settings(rsw=cfg.rsw if cfg.configure else None,
                                 rate_hz=cfg.rate_hz if cfg.configure else None,
                                 baud=cfg.set_baud, probe=cfg.probe)
        return cls(cfg.port, cfg.baud, publish, clock, settings=setup,
                   options=RecordOptions(ground_speed_unit=cfg.ground_speed_unit,
                                         uere_m=cfg.uere_m),
                   expected_rate_hz=cfg.rate_hz, raw=cfg.raw)

    # hooks
    def on_open(self) -> None:
        """Find the baud if needed, then apply the configured settings."""
        self.decoder = WitDecoder()
        self._in_setup = True
        try:
            if self.settings.probe and not self._listen_ok(self.baud):
                self._probe()
            if self.settings.rsw is not None or self.settings.rate_hz is not None \
                    or (self.settings.baud and self.settings.baud != self.baud):
                self.configure()
        finally:
            self._in_setup = False
        self._last_valid_ns = self.clock.now_ns()

    def on_bytes(self, data: bytes, t_ns: int) -> None:
        """Frame, group and publish."""
        before_bad, before_skip = self.decoder.bad_checksums, self.decoder.skipped_bytes
        frames = self.decoder.feed(data)
        c = self.counters
        if self.decoder.bad_checksums > before_bad:
            c.error("bad_checksum", self.decoder.bad_checksums - before_bad)
        c.skipped_bytes += self.decoder.skipped_bytes - before_skip
        for frame in frames:
            c.frames += 1
            if frame.type_byte == 0x5F:
                self._register_reply(frame)
                continue
            cycle = self.cycles.add(frame, t_ns)
            if cycle is not None:
                self._emit(cycle)
        if frames:
            self._last_valid_ns = t_ns
            self._noise_bytes = 0
            self.counters.unstall()
        else:
            self._noise_bytes += len(data)
            if self._noise_bytes > 256 and self._since_valid_s(t_ns) > self.stall_s \
                    and self.settings.probe and not self._in_setup:
                # Bytes but no packets for a while: the baud changed under us (vendor tool,
                # factory reset). Find it again instead of logging noise forever.
                log.warning("%s: %d bytes without a valid packet; probing the baud again",
                            self.name, self._noise_bytes)
                self.counters.error("lost_sync")
                self._noise_bytes = 0
                self._last_valid_ns = t_ns
                self._in_setup = True
                try:
                    self._probe()
                finally:
                    self._in_setup = False

    def on_idle(self, t_ns: int) -> None:
        """A quiet line closes the open cycle (so the last cycle before a stall is kept)."""
        if self.cycles.pending:
            cycle = self.cycles.flush()
            if cycle is not None:
                self._emit(cycle)
        silent_s = self._since_valid_s(t_ns)
        if silent_s > self.stall_s:
            self.counters.stall(f"no valid packet on {self.port} at {self.baud} baud "
                                f"for {silent_s:.0f} s")

    @property
    def stall_s(self) -> float:
        """Silence longer than this is a stall (:func:`drivers.serial_link.stall_after_s`)."""
        return stall_after_s(self.expected_rate_hz, self.clock)

    def _since_valid_s(self, t_ns: int) -> float:
        if self._last_valid_ns is None:
            self._last_valid_ns = t_ns
        return (t_ns - self._last_valid_ns) / 1e9

    def on_close(self, t_ns: int) -> None:
        """Publish what was assembled before the link went away."""
        self.on_idle(t_ns)
        self.decoder.flush()

    # configuration
    def configure(self) -> None:
        """Apply :attr:`settings` with the paced sequence, then verify by reading back."""
        s = self.settings
        commands: list[tuple[bytes, str]] = []
        if s.rsw is not None:
            commands.append((set_output_content(s.rsw), f"rsw=0x{s.rsw:04X}"))
        if s.rate_hz is not None:
            commands.append((set_output_rate(s.rate_hz), f"rate={s.rate_hz:g}Hz"))
        if commands:
            self._run_steps(plan_configuration(commands, save_at_end=s.save))
        if s.baud and s.baud != self.baud:
            # The device switches at once: a save at the old baud would never arrive.
            self._run_steps([ConfigStep(unlock(), COMMAND_GAP_S, "unlock"),
                             ConfigStep(set_baud(s.baud), COMMAND_GAP_S, f"baud={s.baud}")])
            self.reopen(s.baud)
            if s.save:
                self._run_steps([ConfigStep(unlock(), COMMAND_GAP_S, "unlock"),
                                 ConfigStep(save(), COMMAND_GAP_S, "save")])
        verified = self.verify()
        self.counters.extra["config_verified"] = verified
        if s.rate_hz:
            self.expected_rate_hz = s.rate_hz

    def verify(self, timeout_s: float = 1.0) -> bool:
        """Read RSW/RRATE/BAUD back (registers 0x02–0x05) and compare with the settings."""
        self.registers.clear()
        self.request_registers(REG_RSW)
        self._pump(timeout_s, until=lambda: REG_RSW in self.registers)
        if REG_RSW not in self.registers:
            log.warning("%s: no register reply; configuration unverified", self.name)
            self.counters.error("config_unverified")
            return False
        s = self.settings
        ok = True
        if s.rsw is not None and self.registers[REG_RSW] != s.rsw:
            ok = False
        if s.rate_hz is not None and RATE_BY_CODE.get(self.registers[REG_RRATE]) != s.rate_hz:
            ok = False
        if not ok:
            log.warning("%s: read-back differs from settings: %s", self.name,
                        {hex(k): hex(v) for k, v in self.registers.items()})
            self.counters.error("config_mismatch")
        return ok

    def _run_steps(self, steps: Iterable[ConfigStep]) -> None:
        for step in steps:
            log.debug("%s: send %s (%s)", self.name, step.what, step.frame.hex(" "))
            self.write(step.frame)
            self._pump(step.wait_s)

    def _pump(self, seconds: float, until: Callable[[], bool] | None = None) -> None:
        """Keep reading (and publishing) for ``seconds`` of clock time while configuring."""
        end = self.clock.monotonic_ns() + int(seconds * 1e9)
        while not self.stopping and self.clock.monotonic_ns() < end:
            data = self.read_once()
            if data:
                self.on_bytes(data, self.clock.now_ns())
            if until is not None and until():
                return

    def _listen_ok(self, baud: int) -> bool:
        """Flush, ask for a register, listen: does ``baud`` carry valid packets?"""
        judge = BaudJudge()
        dec = WitDecoder()
        assert self.link is not None
        self.link.reset_input_buffer()
        self.request_registers(0x00)
        end = self.clock.monotonic_ns() + int(probe_listen_s(self.expected_rate_hz) * 1e9)
        while not self.stopping and self.clock.monotonic_ns() < end:
            if judge.add(dec.feed(self.read_once())):
                return True
        return judge.accepted

    def _probe(self) -> None:
        tried = self.baud  # on_open has just listened at the configured baud
        for baud in (b for b in probe_order(None) if b != tried):
            if self.stopping:
                return
            self.reopen(baud)
            if self._listen_ok(baud):
                log.info("%s: found the device at %d baud", self.name, baud)
                self.counters.extra["probed_baud"] = baud
                return
        self.counters.error("probe_failed")
        raise LINK_ERRORS[1](f"{self.port}: no WIT packets at any baud")

    def request_registers(self, address: int) -> None:
        """Ask for registers address..address+3 (the reply is matched by type, not order)."""
        self._read_address = address
        self.write(read_register(address))

    def _register_reply(self, frame: WitFrame) -> None:
        # The reply names no address: it answers the last request we sent.
        for i, v in enumerate(frame.raw):
            self.registers[self._read_address + i] = v

    def _emit(self, cycle: Cycle) -> None:
        for rec in cycle_records(cycle, self.options):
            self.publish(rec)
            self.counters.records += 1
