"""The DAQ board's settings: the ``[devices.daq]`` table of the car file, as the driver
uses it: backend, port or device, scan rate, timing, and the channel map with each
channel's sensor and calibration trim. It checks itself (:meth:`DaqConfig.check`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from drivers.daq import BACKENDS, sensors
from drivers.daq.records import DERIVED_FIELDS, ENGINEERING_TOPICS, EXTRA_FIELDS
from gateway.core import topics
from gateway.core.errors import ConfigError
from gateway.core.tables import TableMap


@dataclass(frozen=True, slots=True)
class DaqConfig:
    """The analog DAQ board: backend (``stream``, ``uldaq``, ``emulated``), port or device,
    scan rate, and the channel map with each channel's sensor and calibration trim.

    ``channels`` empty means the reference car's map (drivers/daq/reference_car.toml);
    any ``[devices.daq.channels.NAME]`` table replaces that whole map.
    """

    enabled: bool = True  # read the DAQ board
    backend: str = "stream"  # a name of drivers.daq.BACKENDS
    port: str = "/dev/ttyACM0"  # stream: the USB-CDC port
    device: str = ""  # uldaq: product name or unique id; "" = the first MCC device found
    rate_hz: float = 200.0  # scans per second requested (the actual rate is used)
    block_scans: int = 0  # 0 = about ten blocks a second
    publish_hz: float = 10.0  # engineering topics: means over rate/publish_hz scans
    # restart the scan after a counter gap (an overrun always restarts it)
    restart_on_gap: bool = True
    stall_s: float = 1.0  # no data for max(this, 5 blocks) is a stall: segment ends, scan restarts
    max_slew_ppm: float = 2000.0  # how fast published scan times may steer towards the fitted line
    reply_timeout_s: float = 1.0  # stream: a command unanswered this long means the link is broken
    raw: bool = False  # also log the raw bytes on /raw/daq (stream backend)
    read_timeout_s: float = 0.05  # the driver's longest wait for blocks in one read
    publish_volts: bool = True  # /daq/volts: every block's volts (the raw measurement)
    # the channel map, one [devices.daq.channels.NAME] table each: ai, range, mode, sensor and its
    # parameters, trim_gain, trim_offset, min, max, tolerance, topic, field, assumption (see the
    # README's "DAQ board and sensors"); empty: the reference car's map
    channels: TableMap = field(default_factory=TableMap)

    @property
    def max_slew(self) -> float:
        """``max_slew_ppm`` as a ratio (the sample-clock fit's bound)."""
        return self.max_slew_ppm * 1e-6

    def channel_map(self, source: str = "<built-in reference car>") -> sensors.ChannelMap:
        """The :class:`drivers.daq.sensors.ChannelMap` these settings describe."""
        if not self.channels.tables:
            return sensors.reference_channels()
        return sensors.parse_channels(self.channels.as_dict(),
                                      f"{source}: devices.daq.channels", source)

    def check(self, where: str = "devices.daq", source: str = "") -> None:
        """The backend by the registry, rates, and every channel's topic and field."""
        d, key, src = self, where, source or "<code>"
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
