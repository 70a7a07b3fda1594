"""Car configuration: one TOML file, parsed into dataclasses; the reference car is built in.

Errors name the file, the key and the allowed values. Every key has the reference car's
default (the paper's Sun Shuttle III on emulated devices), so ``sungate demo`` and
``sungate run --mock`` need no file at all.
"""

from __future__ import annotations

import dataclasses
import hashlib
import re
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gateway.core.errors import ConfigError

ID_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")


@dataclass(frozen=True, slots=True)
class VehicleConfig:
    """Which car this is."""

    id: str = "sun-shuttle-3"


@dataclass(frozen=True, slots=True)
class LoggingConfig:
    """Where and how the MCAP log is written."""

    data_dir: str = "data"
    flush_interval_s: float = 1.0
    segment_max_mb: float = 64.0
    segment_max_s: float = 600.0
    fsync: str = "every_flush"  # every_flush | interval | never
    fsync_interval_s: float = 1.0  # with fsync = "interval"
    compression: str = "zstd"
    budget_mb: float = 8192.0  # the vehicle's log; confirmed segments go first beyond it
    floor_free_mb: float = 256.0  # below this much free disk, new data is refused
    recover_on_start: bool = True  # seal torn segments of earlier runs at start
    log_lines: bool = True  # gateway log lines on /gateway/log (foxglove.Log)


@dataclass(frozen=True, slots=True)
class Wtgahrs1Config:
    """The WitMotion WTGAHRS1 GPS/IMU on a serial port.

    ``rsw``/``rate_hz`` describe the expected output; with ``configure`` they are written
    to the device (unlock, set, save, read back) at every connect.
    """

    enabled: bool = True
    port: str = "/dev/ttyUSB0"
    baud: int = 115200
    probe: bool = True
    configure: bool = False
    rsw: int = 0x07DE
    rate_hz: float = 10.0
    set_baud: int | None = None
    ground_speed_unit: str = "km/h"
    uere_m: float = 2.5
    raw: bool = False  # also log the raw bytes on /raw/wtgahrs1 for re-decoding


@dataclass(frozen=True, slots=True)
class NmeaConfig:
    """A GPS receiver streaming NMEA 0183 on its own serial port."""

    enabled: bool = True
    port: str = "/dev/ttyUSB1"
    baud: int = 38400  # 5 Hz with all seven sentences needs > 9600 baud
    strict_checksum: bool = True
    rate_hz: float = 5.0
    raw: bool = False  # also log the raw bytes on /raw/nmea for re-decoding


@dataclass(frozen=True, slots=True)
class CanPollConfig:
    """Polling of controllers that answer on request: ``rtr`` (WaveSculptor22 RTRs on
    ``messages``, comma-separated DBC names, "" = every periodic one) or ``mitsuba``
    (the request frame ``request_id`` with bitmask ``request_mask``), at ``rate_hz``."""

    mode: str = "none"
    rate_hz: float = 5.0
    messages: str = ""
    request_id: int = 0x08F89540
    request_mask: int = 0x07


@dataclass(frozen=True, slots=True)
class CanDriveConfig:
    """The drive-command sender for hardware-in-the-loop rigs (off by default).

    ``velocity_rpm`` and ``current`` (0..1) go out every ``period_s`` (at most half the
    controller's 250 ms timeout); ``bus_current`` is the power command's limit (0..1).
    """

    enabled: bool = False
    period_s: float = 0.1
    velocity_rpm: float = 0.0
    current: float = 0.0
    bus_current: float = 1.0


@dataclass(frozen=True, slots=True)
class CanSignalsConfig:
    """Which DBC signal (``Message.Signal[*scale]``) feeds each ``/motor/state`` field:
    "" = the controller's default, "none" = not mapped. ``bus_current_sign`` names a
    direction bit (1 = negative); ``trigger`` the message that publishes the state."""

    speed_rpm: str = ""
    speed_m_s: str = ""
    bus_voltage_v: str = ""
    bus_current_a: str = ""
    phase_current_a: str = ""
    motor_temp_c: str = ""
    heatsink_temp_c: str = ""
    dsp_temp_c: str = ""
    odometer_m: str = ""
    bus_ah: str = ""
    limit_flags: str = ""
    error_flags: str = ""
    bus_current_sign: str = ""
    trigger: str = ""


@dataclass(frozen=True, slots=True)
class CanConfig:
    """The motor controller on CAN, through any python-can interface.

    ``dbc`` "" uses the controller's built-in DBC; ``base_address`` is the WaveSculptor22
    base (default 0x400) or, with a DBC by path, where that DBC's lowest 32-id window sits
    on the wire (default: its own ids). ``tty_baudrate``, ``sleep_after_open_s`` and
    ``status_poll_s`` (the ``F`` status poll) apply to ``slcan`` adapters.
    """

    enabled: bool = True
    controller: str = "wavesculptor22"
    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int = 500000
    dbc: str = ""
    base_address: int | None = None
    dc_base_address: int = 0x500
    wheel_radius_m: float = 0.0
    tty_baudrate: int = 115200
    sleep_after_open_s: float = 2.0
    status_poll_s: float = 1.0
    stall_s: float = 2.0
    # Reception (docs/PERFORMANCE.md): "burst" is the driver's own receive thread, a burst
    # per wake-up; "notifier" python-can's Notifier, a callback per frame (three times the
    # CPU). After an idle frame the reader waits rx_linger_s to take the next ones together
    # (unset: 50 ms on virtual, 20 ms on socketcan, else 0; stamps keep the interface's
    # receive time). slcan: adapter_timestamps switches on the adapter's own receive
    # times (Z1), which let it batch reads (rx_batch_s; unset: automatic while frames are
    # stamped, 0: off).
    receive: str = "burst"
    rx_linger_s: float | None = None
    rx_batch_s: float | None = None
    adapter_timestamps: bool = True
    poll: CanPollConfig = field(default_factory=CanPollConfig)
    drive: CanDriveConfig = field(default_factory=CanDriveConfig)
    signals: CanSignalsConfig = field(default_factory=CanSignalsConfig)


@dataclass(frozen=True, slots=True)
class TableMap:
    """Named sub-tables whose keys depend on a kind (the DAQ's channels, by sensor): kept
    as written, in order, and validated by their owner."""

    tables: tuple[tuple[str, tuple[tuple[str, Any], ...]], ...] = ()

    def as_dict(self) -> dict[str, dict[str, Any]]:
        """``{name: {key: value}}``."""
        return {name: dict(items) for name, items in self.tables}

    @classmethod
    def parse(cls, value: Any, key: str, source: str) -> TableMap:
        """From the TOML table ``[key]`` whose entries are tables."""
        if not isinstance(value, dict) or not all(isinstance(v, dict) for v in value.values()):
            raise ConfigError(f"{source}: [{key}] must hold one table per name, e.g. "
                              f"[{key}.bus_voltage]")
        return cls(tuple((n, tuple(t.items())) for n, t in value.items()))


@dataclass(frozen=True, slots=True)
class ParamMap:
    """A flat table of named values (the twin's car parameters): kept as written and
    validated by their owner, which knows the names."""

    items: tuple[tuple[str, Any], ...] = ()

    def as_dict(self) -> dict[str, Any]:
        """``{name: value}``."""
        return dict(self.items)

    @classmethod
    def parse(cls, value: Any, key: str, source: str) -> ParamMap:
        """From the TOML table ``[key]`` of scalar values."""
        if not isinstance(value, dict) or any(isinstance(v, (dict, list)) for v in
                                              value.values()):
            raise ConfigError(f"{source}: [{key}] must hold plain values, e.g. mass_kg = 600")
        return cls(tuple(value.items()))


@dataclass(frozen=True, slots=True)
class DaqConfig:
    """The analog DAQ board: backend (``stream``, ``uldaq``, ``emulated``), port or device,
    scan rate, and the channel map with each channel's sensor and calibration trim.

    ``channels`` empty means the reference car's map (drivers/daq/reference_car.toml);
    any ``[devices.daq.channels.NAME]`` table replaces that whole map.
    """

    enabled: bool = True
    backend: str = "stream"
    port: str = "/dev/ttyACM0"
    device: str = ""  # uldaq: product name or unique id; "" = the first MCC device found
    rate_hz: float = 200.0
    block_scans: int = 0  # 0 = about ten blocks a second
    publish_hz: float = 10.0  # engineering topics: means over rate/publish_hz scans
    restart_on_gap: bool = True
    stall_s: float = 1.0
    max_slew_ppm: float = 2000.0
    reply_timeout_s: float = 1.0
    raw: bool = False  # also log the raw bytes on /raw/daq (stream backend)
    channels: TableMap = field(default_factory=TableMap)

    def channel_map(self, source: str = "<built-in reference car>") -> Any:
        """The :class:`drivers.daq.sensors.ChannelMap` these settings describe."""
        from drivers.daq import sensors

        if not self.channels.tables:
            return sensors.reference_channels()
        return sensors.parse_channels(self.channels.as_dict(),
                                      f"{source}: devices.daq.channels", source)


@dataclass(frozen=True, slots=True)
class DevicesConfig:
    """Every device the gateway reads."""

    wtgahrs1: Wtgahrs1Config = field(default_factory=Wtgahrs1Config)
    nmea: NmeaConfig = field(default_factory=NmeaConfig)
    can: CanConfig = field(default_factory=CanConfig)
    daq: DaqConfig = field(default_factory=DaqConfig)


@dataclass(frozen=True, slots=True)
class HealthConfig:
    """How often ``/gateway/health`` is published."""

    interval_s: float = 1.0


@dataclass(frozen=True, slots=True)
class UplinkConfig:
    """The cloud receiver the log is shipped to (docs/protocols/uplink.md); off when
    ``host`` is empty. ``cafile`` pins the cloud's CA and implies TLS; plaintext is
    allowed only to a loopback address."""

    host: str = ""
    port: int = 7700
    token: str = ""
    cafile: str = ""
    tls: bool = False
    server_hostname: str = ""
    client_cert: str = ""  # optional mTLS: PEM chain naming the vehicle
    client_key: str = ""
    heartbeat_s: float = 20.0
    window_bytes: int = 4 << 20
    rate_bytes_s: float = 0.0  # optional bandwidth cap (0: none)
    drain_timeout_s: float = 30.0
    compression: str = "zstd"  # transport compression offered in HELLO ("none": off)
    compression_level: int = 16  # zstd level of the live stream, 1..19
    recode: bool = True  # send the log's zstd chunks as their content (APPEND_CODED)


@dataclass(frozen=True, slots=True)
class MockConfig:
    """The emulated devices used by ``--mock`` and ``sungate demo``."""

    seed: int = 1
    wtgahrs1_factory_baud: int = 115200
    daq_noise_v: float = 0.0003  # emulated DAQ: Gaussian noise per sample
    daq_clock_error_ppm: float = 25.0  # emulated DAQ: its sample clock runs this fast
    nmea_talker: str = "GN"


@dataclass(frozen=True, slots=True)
class TwinSection:
    """The digital twin on the gateway (twin_runtime): on by default. ``model`` is a file
    from ``sungate twin fit`` (empty: the built-in model); ``[twin.car]`` holds the car as
    its team knows it (mass_kg, cd, ...; see docs/TWIN.md), never the plant's truth."""

    enabled: bool = True
    model: str = ""
    car: ParamMap = field(default_factory=ParamMap)


@dataclass(frozen=True, slots=True)
class CarConfig:
    """A whole car: identity, devices, logging."""

    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    devices: DevicesConfig = field(default_factory=DevicesConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    health: HealthConfig = field(default_factory=HealthConfig)
    mock: MockConfig = field(default_factory=MockConfig)
    uplink: UplinkConfig = field(default_factory=UplinkConfig)
    twin: TwinSection = field(default_factory=TwinSection)
    source: str = "<built-in reference car>"
    text: str = ""

    @property
    def config_hash(self) -> str:
        """sha256 of the file text (of the built-in default when no file was given)."""
        return hashlib.sha256((self.text or self.source).encode()).hexdigest()


_CHOICES: dict[tuple[str, str], tuple[object, ...]] = {
    ("wtgahrs1", "ground_speed_unit"): ("km/h", "m/s"),
    ("logging", "compression"): ("zstd", "lz4", "none"),
    ("uplink", "compression"): ("zstd", "none"),
    ("can", "controller"): ("wavesculptor22", "mitsuba"),
    ("can", "receive"): ("burst", "notifier"),
    ("poll", "mode"): ("none", "rtr", "mitsuba"),
    ("logging", "fsync"): ("every_flush", "interval", "never"),
}


def _build(cls: type, data: Any, where: str, source: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: [{where}] must be a table, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name not in ("source", "text")}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(
            f"{source}: unknown key {where + '.' if where else ''}{unknown[0]}; "
            f"allowed: {', '.join(sorted(fields))}"
        )
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        typ = hints[name]
        key = f"{where}.{name}" if where else name
        if typ in (TableMap, ParamMap):  # shapes known only to their owner
            kwargs[name] = typ.parse(value, key, source)
            continue
        if dataclasses.is_dataclass(typ):
            kwargs[name] = _build(typ, value, key, source)
            continue
        kwargs[name] = _coerce(typ, value, key, source)
        choices = _CHOICES.get((where.rsplit(".", 1)[-1], name))
        if choices and kwargs[name] not in choices:
            raise ConfigError(f"{source}: {key} = {value!r}; allowed: "
                              f"{', '.join(map(str, choices))}")
    return cls(**kwargs)


def _coerce(typ: Any, value: Any, key: str, source: str) -> Any:
    args = typing.get_args(typ)
    if typing.get_origin(typ) in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        return _coerce(inner[0], value, key, source)
    if typ is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if typ in (int, float, str, bool) and type(value) is typ:
        return value
    raise ConfigError(f"{source}: {key} must be {typ.__name__}, got {value!r}")


def _validate(cfg: CarConfig) -> CarConfig:
    src = cfg.source
    if not ID_PATTERN.fullmatch(cfg.vehicle.id):
        raise ConfigError(f"{src}: vehicle.id = {cfg.vehicle.id!r}; must match "
                          f"{ID_PATTERN.pattern}")
    from drivers import wtgahrs1 as wit  # the device's own tables say what is allowed

    w = cfg.devices.wtgahrs1
    for key, baud in (("baud", w.baud), ("set_baud", w.set_baud)):
        if baud is not None and baud not in wit.BAUD_CODES:
            raise ConfigError(f"{src}: devices.wtgahrs1.{key} = {baud}; allowed: "
                              f"{', '.join(map(str, wit.BAUD_CODES))}")
    if w.rate_hz not in wit.RATE_CODES:
        raise ConfigError(f"{src}: devices.wtgahrs1.rate_hz = {w.rate_hz:g}; allowed: "
                          f"{', '.join(f'{r:g}' for r in wit.RATE_CODES)}")
    if not 0 <= w.rsw <= 0x07FF:
        raise ConfigError(f"{src}: devices.wtgahrs1.rsw = {w.rsw:#x}; allowed: 0x0000..0x07FF")
    for key, value in (("logging.flush_interval_s", cfg.logging.flush_interval_s),
                       ("logging.segment_max_mb", cfg.logging.segment_max_mb),
                       ("logging.segment_max_s", cfg.logging.segment_max_s),
                       ("logging.fsync_interval_s", cfg.logging.fsync_interval_s),
                       ("logging.budget_mb", cfg.logging.budget_mb),
                       ("health.interval_s", cfg.health.interval_s),
                       ("devices.nmea.rate_hz", cfg.devices.nmea.rate_hz)):
        if not value > 0:
            raise ConfigError(f"{src}: {key} = {value}; must be > 0")
    _validate_can(cfg.devices.can, src)
    _validate_uplink(cfg.uplink, src)
    _validate_daq(cfg.devices.daq, src)
    return cfg


def _validate_uplink(u: UplinkConfig, src: str) -> None:
    """``[uplink]``: port, timers and window in range."""
    if not 0 < u.port < 65536:
        raise ConfigError(f"{src}: uplink.port = {u.port}; must be 1..65535")
    if not 1 <= u.heartbeat_s <= 3600:
        raise ConfigError(f"{src}: uplink.heartbeat_s = {u.heartbeat_s}; must be 1..3600")
    if u.window_bytes < 1024:
        raise ConfigError(f"{src}: uplink.window_bytes = {u.window_bytes}; must be >= 1024")
    if u.rate_bytes_s < 0:
        raise ConfigError(f"{src}: uplink.rate_bytes_s = {u.rate_bytes_s}; must be >= 0")
    if u.drain_timeout_s < 0:
        raise ConfigError(f"{src}: uplink.drain_timeout_s = {u.drain_timeout_s}; must be >= 0")
    if not 1 <= u.compression_level <= 19:
        raise ConfigError(f"{src}: uplink.compression_level = {u.compression_level}; "
                          "must be 1..19")


def _validate_can(c: CanConfig, src: str) -> None:
    """``[devices.can]``: interface, bit rate, base addresses, polling, drive command."""
    import can as python_can

    key = "devices.can"
    if c.interface not in python_can.VALID_INTERFACES:
        raise ConfigError(f"{src}: {key}.interface = {c.interface!r}; allowed: "
                          f"{', '.join(sorted(python_can.VALID_INTERFACES))}")
    from drivers import lawicel

    if c.interface == "slcan" and c.bitrate not in lawicel.PYTHON_CAN_BITRATES:
        raise ConfigError(f"{src}: {key}.bitrate = {c.bitrate}; slcan allows: "
                          f"{', '.join(map(str, lawicel.PYTHON_CAN_BITRATES))}")
    if not c.bitrate > 0:
        raise ConfigError(f"{src}: {key}.bitrate = {c.bitrate}; must be > 0")
    if c.controller == "wavesculptor22" and not c.dbc:
        for name, value in (("base_address", c.base_address),
                            ("dc_base_address", c.dc_base_address)):
            if value is not None and (not 0 <= value < 0x7E0 or value % 0x20):
                raise ConfigError(f"{src}: {key}.{name} = {value:#x}; must be a multiple of "
                                  f"0x20 in 0x000..0x7C0 (device id x 32)")
    for name, value in (("poll.rate_hz", c.poll.rate_hz), ("status_poll_s", c.status_poll_s),
                        ("stall_s", c.stall_s), ("sleep_after_open_s", c.sleep_after_open_s),
                        ("wheel_radius_m", c.wheel_radius_m)):
        if value < 0 or (name in ("poll.rate_hz", "stall_s") and not value > 0):
            raise ConfigError(f"{src}: {key}.{name} = {value}; must be "
                              f"{'> 0' if name in ('poll.rate_hz', 'stall_s') else '>= 0'}")
    for name, value in (("rx_linger_s", c.rx_linger_s), ("rx_batch_s", c.rx_batch_s)):
        if value is not None and not 0.0 <= value <= 0.1:
            raise ConfigError(f"{src}: {key}.{name} = {value}; must be 0 (off) .. 0.1 s")
    if not 0 <= c.poll.request_id <= 0x1FFF_FFFF or not 0 <= c.poll.request_mask <= 0xFF:
        raise ConfigError(f"{src}: {key}.poll.request_id/request_mask out of range "
                          f"(29-bit id, 8-bit mask)")
    if c.drive.enabled and c.controller != "wavesculptor22":
        raise ConfigError(f"{src}: {key}.drive.enabled = true; only the wavesculptor22 takes "
                          f"drive commands over CAN")
    d = c.drive
    if not 0 < d.period_s <= 0.125:
        raise ConfigError(f"{src}: {key}.drive.period_s = {d.period_s}; must be in (0, 0.125] "
                          f"so one lost frame does not trip the controller's 250 ms timeout")
    for name, value in (("current", d.current), ("bus_current", d.bus_current)):
        if not 0.0 <= value <= 1.0:
            raise ConfigError(f"{src}: {key}.drive.{name} = {value}; must be a fraction "
                              f"0.0..1.0 (never a percentage)")


def _validate_daq(d: DaqConfig, src: str) -> None:
    """``[devices.daq]``: the backend by the registry, rates, and every channel."""
    from drivers.daq import BACKENDS
    from drivers.daq.records import DERIVED_FIELDS, ENGINEERING_TOPICS, EXTRA_FIELDS
    from gateway.core import topics

    key = "devices.daq"
    if d.backend not in BACKENDS:
        raise ConfigError(f"{src}: {key}.backend = {d.backend!r}; allowed: "
                          f"{', '.join(BACKENDS)}")
    for name, value in (("rate_hz", d.rate_hz), ("publish_hz", d.publish_hz),
                        ("stall_s", d.stall_s), ("max_slew_ppm", d.max_slew_ppm),
                        ("reply_timeout_s", d.reply_timeout_s)):
        if not value > 0:
            raise ConfigError(f"{src}: {key}.{name} = {value}; must be > 0")
    if d.publish_hz > d.rate_hz:
        raise ConfigError(f"{src}: {key}.publish_hz = {d.publish_hz:g}; must not exceed "
                          f"rate_hz ({d.rate_hz:g})")
    if d.block_scans < 0:
        raise ConfigError(f"{src}: {key}.block_scans = {d.block_scans}; must be >= 0 "
                          f"(0 = automatic)")
    if d.backend == "stream" and d.enabled and not d.port:
        raise ConfigError(f"{src}: {key}.port is empty; the stream backend needs a port")
    for ch in d.channel_map(src).channels:
        if not ch.topic:
            continue
        where = f"{src}: {key}.channels.{ch.name}"
        if ch.topic not in ENGINEERING_TOPICS:
            raise ConfigError(f"{where}.topic = {ch.topic!r}; allowed: "
                              f"{', '.join(ENGINEERING_TOPICS)}")
        if ch.topic == "/tire/pressure":
            if not re.fullmatch(r"[a-z][a-z0-9_]{0,15}", ch.field) or ch.field in (
                    "segment", "out_of_range"):
                raise ConfigError(f"{where}.field = {ch.field!r}; a wheel name such as fl, "
                                  f"fr, rl, rr")
            continue
        allowed = [f for f in topics.lookup(ch.topic).fields if f not in DERIVED_FIELDS]
        allowed += EXTRA_FIELDS.get(ch.topic, [])
        if ch.field not in allowed:
            raise ConfigError(f"{where}.field = {ch.field!r}; allowed for {ch.topic}: "
                              f"{', '.join(allowed)}")


def parse(text: str, source: str = "<string>") -> CarConfig:
    """Parse TOML text into a validated :class:`CarConfig`."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    cfg = _build(CarConfig, data, "", source)
    return _validate(dataclasses.replace(cfg, source=source, text=text))


def load(path: str | Path | None) -> CarConfig:
    """Load a car file, or the built-in reference car when ``path`` is None."""
    if path is None:
        return default()
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read: {exc.strerror or exc}") from None
    return parse(text, str(p))


def default() -> CarConfig:
    """The reference car of the paper, on the default device paths."""
    return _validate(CarConfig())


def with_overrides(cfg: CarConfig, **changes: Any) -> CarConfig:
    """A copy with dotted-path values replaced, e.g. ``{"devices.nmea.port": "/dev/pts/3"}``."""
    out = cfg
    for dotted, value in changes.items():
        out = _replace_path(out, dotted.split("."), value)
    return _validate(out)


def _replace_path(obj: Any, parts: list[str], value: Any) -> Any:
    head, rest = parts[0], parts[1:]
    if not dataclasses.is_dataclass(obj) or head not in {f.name for f in dataclasses.fields(obj)}:
        raise ConfigError(f"no configuration key {'.'.join(parts)!r}")
    new = value if not rest else _replace_path(getattr(obj, head), rest, value)
    return dataclasses.replace(obj, **{head: new})
