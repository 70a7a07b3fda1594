"""CAN frames → sungate records through a cantools DBC: rebasing, decoding, typed motor state.

:class:`MotorDecoder` is sans-IO: frames in, records out (``/can/raw`` for every frame,
``/motor/<message>`` for each decoded one, ``/motor/state`` with units when the state's
trigger message arrives). It is shared by the live driver, ``sungate decode can`` and
the benchmarks. The built-in DBCs (``drivers/dbc/``) were written from the facts in
docs/devices/can.md ("Built-in DBCs"); a WaveSculptor22 at another base address is matched
by rebasing its 32-id window (docs/devices/can.md, "WaveSculptor22: identifiers and base
address").
"""

from __future__ import annotations

import logging
import math
import re
import struct
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, cast

import cantools
from cantools.database.can import Database, Message
from cantools.database.conversion import IdentityConversion

from drivers.can_frame import CanFrame, error_kinds
from gateway.core.errors import ConfigError
from gateway.core.record import Record

log = logging.getLogger(__name__)

WINDOW = 0x20  # one device: 32 ids (offsets 0x00..0x1F)
WS22_MC_BASE = 0x400
WS22_DC_BASE = 0x500
CONTROLLERS = ("wavesculptor22", "mitsuba")
BUILTIN_DBC: Mapping[str, str] = {"wavesculptor22": "wavesculptor22.dbc",
                                  "mitsuba": "mitsuba_m2096d.dbc"}

MOTOR_STATE_FIELDS = ("speed_rpm", "speed_m_s", "bus_voltage_v", "bus_current_a",
                      "phase_current_a", "motor_temp_c", "heatsink_temp_c", "dsp_temp_c",
                      "odometer_m", "bus_ah", "limit_flags", "error_flags")
_INT_FIELDS = frozenset({"limit_flags", "error_flags"})

#: The default signal for each motor-state field, per controller. The WaveSculptor22
#: names are those of the built-in DBC and of the karlding community DBC alike.
PRESETS: Mapping[str, Mapping[str, str]] = {
    "wavesculptor22": {
        "speed_rpm": "VelocityMeasurement.MotorVelocity",
        "speed_m_s": "VelocityMeasurement.VehicleVelocity",
        "bus_voltage_v": "BusMeasurement.BusVoltage",
        "bus_current_a": "BusMeasurement.BusCurrent",
        "phase_current_a": "PhaseCurrentMeasurement.PhaseCurrentB",
        "motor_temp_c": "HeatsinkMotorTempMeasurement.MotorTemp",
        "heatsink_temp_c": "HeatsinkMotorTempMeasurement.HeatsinkTemp",
        "dsp_temp_c": "DspBoardTempMeasurement.DspBoardTemp",
        "odometer_m": "OdometerBusAhMeasurement.Odometer",
        "bus_ah": "OdometerBusAhMeasurement.DCBusAh",
        "limit_flags": "Status.LimitFlags",
        "error_flags": "Status.ErrorFlags",
        "bus_current_sign": "",
        "trigger": "VelocityMeasurement",
    },
    "mitsuba": {
        "speed_rpm": "Mitsuba_Frame0.MotorRotatingSpeed",
        "bus_voltage_v": "Mitsuba_Frame0.BatteryVoltage",
        "bus_current_a": "Mitsuba_Frame0.BatteryCurrent",
        "bus_current_sign": "Mitsuba_Frame0.BatteryCurrentDirection",
        "phase_current_a": "Mitsuba_Frame0.MotorCurrentPeakAverage",
        "heatsink_temp_c": "Mitsuba_Frame0.FETTemperature",
        "error_flags": "Mitsuba_Frame2.ErrorBits",
        "trigger": "Mitsuba_Frame0",
    },
}

#: WS22 limit-flag bits (docs/devices/can.md, "WaveSculptor22: status flags"), for readable
#: logs and the emulator.
WS22_LIMIT_BITS: Mapping[str, int] = {
    "output_voltage_pwm": 0, "motor_current": 1, "velocity": 2, "bus_current": 3,
    "bus_voltage_upper": 4, "bus_voltage_lower": 5, "temperature": 6,
}
WS22_ERROR_BITS: Mapping[str, int] = {
    "hardware_over_current": 0, "software_over_current": 1, "dc_bus_over_voltage": 2,
    "bad_hall_sequence": 3, "watchdog_reset": 4, "config_read_error": 5, "rail_15v_uvlo": 6,
    "desaturation_fault": 7, "motor_over_speed": 8,
}


# -- DBC files and id windows ------------------------------------------------------------


def builtin_dbc_path(controller: str) -> Path:
    """Path of the DBC shipped for ``controller``."""
    try:
        name = BUILTIN_DBC[controller]
    except KeyError:
        raise ConfigError(f"no built-in DBC for controller {controller!r}; "
                          f"allowed: {', '.join(BUILTIN_DBC)}") from None
    return Path(str(resources.files("drivers").joinpath("dbc", name)))


def load_dbc(path: str | Path) -> Database:
    """Load a DBC with cantools; a missing or invalid file is a ConfigError naming it."""
    p = Path(path)
    try:
        db = cantools.database.load_file(str(p), database_format="dbc")
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read DBC: {exc.strerror or exc}") from None
    except Exception as exc:  # cantools raises its own parse errors and ValueErrors
        raise ConfigError(f"{p}: not a loadable DBC: {exc}") from None
    if not isinstance(db, Database):
        raise ConfigError(f"{p}: not a CAN database")
    return db


def dbc_base(db: Database) -> int | None:
    """The 32-id window of a foreign DBC's lowest standard id (karlding: 0x80)."""
    ids = [m.frame_id for m in db.messages if not m.is_extended_frame]
    return min(ids) & ~(WINDOW - 1) if ids else None


@dataclass(frozen=True, slots=True)
class IdMap:
    """Where the DBC's 32-id windows sit on the wire: ``(dbc_base, wire_base)`` pairs.

    Standard ids inside a moved wire window are rebased into the DBC window; ids inside
    a moved DBC window that are not in the wire window would be false matches and are
    treated as unknown. Everything else (extended ids too) is matched as it is.
    """

    windows: tuple[tuple[int, int], ...] = ()

    def to_dbc(self, ident: int, extended: bool) -> int | None:
        """The DBC id of a wire id, or None when the id is shadowed by a rebase."""
        if extended:
            return ident
        for dbc, wire in self.windows:
            if wire <= ident < wire + WINDOW:
                return dbc + (ident - wire)
        for dbc, wire in self.windows:
            if dbc != wire and dbc <= ident < dbc + WINDOW:
                return None
        return ident

    def to_wire(self, ident: int, extended: bool) -> int:
        """The wire id of a DBC id (for sending polls and commands)."""
        if not extended:
            for dbc, wire in self.windows:
                if dbc <= ident < dbc + WINDOW:
                    return wire + (ident - dbc)
        return ident


def check_base(value: int, what: str) -> None:
    """A WaveSculptor base address is a multiple of 32 below the bootloader's 0x7E0."""
    if not 0 <= value < 0x7E0 or value % WINDOW:
        raise ValueError(f"{what} = {value:#x}; must be a multiple of 0x20 in 0x000..0x7C0")


def id_map_for(controller: str, db: Database, *, builtin: bool, base_address: int | None,
               dc_base_address: int | None = None) -> IdMap:
    """The id map for a controller's DBC at the configured bases.

    Built-in WaveSculptor22 DBC: MC window 0x400 and DC window 0x500 move to the bases.
    Any other DBC: its own ids, unless ``base_address`` moves its lowest window there.
    """
    windows: list[tuple[int, int]] = []
    if builtin and controller == "wavesculptor22":
        windows.append((WS22_MC_BASE, WS22_MC_BASE if base_address is None else base_address))
        windows.append((WS22_DC_BASE, WS22_DC_BASE if dc_base_address is None
                        else dc_base_address))
    elif base_address is not None:
        base = dbc_base(db)
        if base is not None:
            windows.append((base, base_address))
    return IdMap(tuple(windows))


# -- signal mapping ----------------------------------------------------------------------

_REF = re.compile(r"^\s*(-)?\s*([A-Za-z_][\w]*)\.([A-Za-z_][\w]*)\s*(?:\*\s*([-+0-9.eE]+))?\s*$")


@dataclass(frozen=True, slots=True)
class SignalRef:
    """``Message.Signal`` times ``scale`` (a leading ``-`` negates)."""

    message: str
    signal: str
    scale: float = 1.0

    @classmethod
    def parse(cls, text: str) -> SignalRef:
        """Parse ``[-]Message.Signal[*scale]``."""
        m = _REF.match(text)
        if m is None:
            raise ValueError(f"{text!r} is not Message.Signal[*scale]")
        scale = float(m.group(4)) if m.group(4) else 1.0
        return cls(m.group(2), m.group(3), -scale if m.group(1) else scale)


@dataclass(frozen=True, slots=True)
class SignalMap:
    """Which DBC signal feeds each ``/motor/state`` field, and when a state is published."""

    fields: Mapping[str, SignalRef]
    trigger: str | None
    bus_current_sign: SignalRef | None = None
    wheel_radius_m: float = 0.0

    @classmethod
    def build(cls, controller: str, db: Database, overrides: Mapping[str, str],
              *, wheel_radius_m: float = 0.0, key_prefix: str = "signals") -> SignalMap:
        """The controller's preset with ``overrides`` applied (``""`` keeps the preset,
        ``"none"`` unmaps). Preset entries absent from a foreign DBC are dropped; an
        override that names a missing message or signal raises ValueError naming the key.
        """
        preset = dict(PRESETS.get(controller, {}))
        chosen: dict[str, tuple[str, bool]] = {k: (v, False) for k, v in preset.items()}
        for key, value in overrides.items():
            if value:
                chosen[key] = (value, True)
        refs: dict[str, SignalRef] = {}
        sign: SignalRef | None = None
        trigger: str | None = None
        names = {m.name: m for m in db.messages}
        for key, (text, explicit) in chosen.items():
            if not text or text == "none":
                continue
            if key == "trigger":
                if text in names:
                    trigger = text
                elif explicit:
                    raise ValueError(f"{key_prefix}.trigger = {text!r}: no such message in the "
                                     f"DBC")
                continue
            try:
                ref = SignalRef.parse(text)
            except ValueError as exc:
                raise ValueError(f"{key_prefix}.{key}: {exc}") from None
            msg = names.get(ref.message)
            problem = None
            if msg is None:
                problem = f"no message {ref.message!r} in the DBC"
            elif ref.signal not in {s.name for s in msg.signals}:
                problem = f"message {ref.message} has no signal {ref.signal!r}"
            if problem:
                if explicit:
                    raise ValueError(f"{key_prefix}.{key} = {text!r}: {problem}")
                log.debug("preset %s.%s dropped: %s", controller, key, problem)
                continue
            if key == "bus_current_sign":
                sign = ref
            elif key in MOTOR_STATE_FIELDS:
                refs[key] = ref
            else:
                raise ValueError(f"unknown key {key_prefix}.{key}; allowed: "
                                 f"{', '.join((*MOTOR_STATE_FIELDS, 'bus_current_sign'))}")
        if trigger is None and "speed_rpm" in refs:
            trigger = refs["speed_rpm"].message
        return cls(refs, trigger, sign, wheel_radius_m)


# -- decoding ----------------------------------------------------------------------------

SignalValues = dict[str, int | float]
_INT_CODES = {8: "b", 16: "h", 32: "i", 64: "q"}
_FLOAT_CODES = {32: "f", 64: "d"}


def struct_decoder(message: Message) -> Callable[[bytes], SignalValues] | None:
    """A ``struct`` decoder equal to ``message.decode(data, decode_choices=False)`` for a
    message of whole-byte little-endian integer/float signals without scaling (every
    WaveSculptor22 broadcast); None for anything else (cantools decodes those).

    ``data`` must hold at least ``message.length`` bytes; excess bytes are ignored, as
    cantools does.
    """
    if message.is_multiplexed() or not message.signals:
        return None
    fields: list[tuple[int, str, str, int]] = []  # (first byte, struct code, name, size)
    for sig in message.signals:
        if sig.byte_order != "little_endian" or sig.start % 8 \
                or type(sig.conversion) is not IdentityConversion:
            return None
        if sig.is_float:
            code = _FLOAT_CODES.get(sig.length)
        else:
            code = _INT_CODES.get(sig.length)
            if code is not None and not sig.is_signed:
                code = code.upper()
        if code is None:
            return None
        fields.append((sig.start // 8, code, sig.name, sig.length // 8))
    by_position = sorted(fields)
    fmt, position = "<", 0
    for first, code, _name, size in by_position:
        if first < position:
            return None  # overlapping signals
        fmt += "x" * (first - position) + code
        position = first + size
    if position > message.length:
        return None
    unpack = struct.Struct(fmt).unpack_from
    names = tuple(name for _, _, name, _ in fields)  # cantools' key order: the DBC's
    positions = tuple(name for _, _, name, _ in by_position)
    order = tuple(positions.index(name) for name in names)
    if len(names) == 2:  # every WS22 broadcast: a literal dict is 3x faster than zip
        (a, b), (i, j) = names, order
        return lambda data: {a: (v := unpack(data))[i], b: v[j]}
    if names == positions:
        return lambda data: dict(zip(names, unpack(data), strict=True))
    return lambda data: dict(zip(names, map(unpack(data).__getitem__, order), strict=True))



@dataclass(slots=True)
class _Entry:
    """What the decoder knows about one DBC message, prepared once."""

    message: Message
    topic: str
    length: int
    state: tuple[tuple[str, str, float], ...]  # (field, signal, scale)
    sign_signal: str | None
    trigger: bool
    fast: Callable[[bytes], SignalValues] | None = None  # struct_decoder(message)


@dataclass
class DecodeCounters:
    """What a decoder saw: frames, decoded frames, errors by kind, unknown ids."""

    frames: int = 0
    decoded: int = 0
    errors: Counter[str] = field(default_factory=Counter)
    unknown_ids: Counter[int] = field(default_factory=Counter)

    def stats(self) -> dict[str, Any]:
        """The decode-stats form (``sungate decode can``)."""
        return {
            "frames": self.frames,
            "errors": dict(self.errors),
            "skipped_bytes": 0,
            "decoded": self.decoded,
            "unknown_ids": {f"0x{k & 0x1FFF_FFFF:X}{'x' if k >> 29 else ''}": n
                            for k, n in sorted(self.unknown_ids.items())},
        }


class MotorDecoder:
    """Frames → records with one DBC; keeps the latest motor state between frames."""

    def __init__(self, db: Database, *, id_map: IdMap = IdMap(),
                 signal_map: SignalMap | None = None, channel: str = "",
                 publish_raw: bool = True) -> None:
        self.db = db
        self.id_map = id_map
        self.signal_map = signal_map
        self.channel = channel
        self.publish_raw = publish_raw
        self.counters = DecodeCounters()
        self.state: dict[str, float | int | None] = dict.fromkeys(MOTOR_STATE_FIELDS)
        self._entries: dict[int, _Entry | None] = {}
        self._by_dbc_key: dict[int, _Entry] = {}
        self._sign = 0
        self._build(signal_map)

    def _build(self, smap: SignalMap | None) -> None:
        for msg in self.db.messages:
            state = []
            sign = None
            trigger = False
            if smap is not None:
                state = [(f, r.signal, r.scale) for f, r in smap.fields.items()
                         if r.message == msg.name]
                if smap.bus_current_sign is not None and \
                        smap.bus_current_sign.message == msg.name:
                    sign = smap.bus_current_sign.signal
                trigger = smap.trigger == msg.name
            key = msg.frame_id | (1 << 29) if msg.is_extended_frame else msg.frame_id
            self._by_dbc_key[key] = _Entry(msg, "/motor/" + msg.name, msg.length,
                                           tuple(state), sign, trigger, struct_decoder(msg))

    def _entry(self, frame: CanFrame) -> _Entry | None:
        key = frame.key
        try:
            return self._entries[key]
        except KeyError:
            pass
        dbc_id = self.id_map.to_dbc(frame.arbitration_id, frame.extended)
        entry = None
        if dbc_id is not None:
            entry = self._by_dbc_key.get(dbc_id | (1 << 29) if frame.extended else dbc_id)
        if len(self._entries) < 4096:  # bounded: random ids must not grow it forever
            self._entries[key] = entry
        return entry

    def message_for(self, frame: CanFrame) -> Message | None:
        """The DBC message a wire frame maps to (None for unknown ids)."""
        entry = self._entry(frame)
        return entry.message if entry else None

    def raw_record(self, frame: CanFrame, t_ns: int | None, recv_ns: int | None) -> Record:
        """The ``/can/raw`` record of a frame."""
        return Record("/can/raw", t_ns, {
            "id": frame.arbitration_id, "extended": frame.extended, "dlc": frame.dlc,
            "data_hex": frame.data.hex(), "channel": self.channel,
            "remote": frame.remote, "error": frame.error}, recv_ns)

    def decode(self, frame: CanFrame, t_ns: int | None, recv_ns: int | None = None
               ) -> list[Record]:
        """Every record for one frame: raw, decoded message, and the state it completes."""
        c = self.counters
        c.frames += 1
        out = [self.raw_record(frame, t_ns, recv_ns)] if self.publish_raw else []
        if frame.error:
            c.errors["error_frame"] += 1
            for kind in error_kinds(frame):
                if kind not in ("bus_error", "unspecified"):
                    c.errors[kind] += 1
            return out
        if frame.remote:
            return out
        entry = self._entry(frame)
        if entry is None:
            c.unknown_ids[frame.key] += 1
            return out
        if len(frame.data) < entry.length:
            c.errors["short_frame"] += 1
            return out
        try:
            fast = entry.fast
            values = fast(frame.data) if fast is not None else cast(
                SignalValues, entry.message.decode(frame.data, decode_choices=False))
        except Exception:  # a DBC quirk (e.g. a bad multiplexer value) must not stop us
            c.errors["undecodable"] += 1
            return out
        c.decoded += 1
        out.append(Record(entry.topic, t_ns, values, recv_ns))
        if entry.state or entry.sign_signal:
            self._update_state(entry, values)
        if entry.trigger:
            out.append(Record("/motor/state", t_ns, self.state_record(), recv_ns))
        return out

    def _update_state(self, entry: _Entry, values: Mapping[str, Any]) -> None:
        st = self.state
        for name, signal, scale in entry.state:
            v = values.get(signal)
            if v is None:
                continue
            if name in _INT_FIELDS:
                st[name] = int(v)
                continue
            v = float(v) * scale
            if not math.isfinite(v):
                self.counters.errors["non_finite"] += 1
                st[name] = None
                continue
            st[name] = v
        if entry.sign_signal is not None:
            self._sign = 1 if values.get(entry.sign_signal) else 0

    def state_record(self) -> dict[str, Any]:
        """The current ``/motor/state`` data (None for fields not seen yet or unmapped)."""
        st = dict(self.state)
        current, rpm = st.get("bus_current_a"), st.get("speed_rpm")
        if self._sign and current is not None:
            st["bus_current_a"] = -abs(current)
        smap = self.signal_map
        if smap is not None and smap.wheel_radius_m > 0 and "speed_m_s" not in smap.fields \
                and rpm is not None:
            st["speed_m_s"] = rpm * 2 * math.pi * smap.wheel_radius_m / 60
        return st
