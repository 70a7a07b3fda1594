"""The CAN motor controller's settings: the ``[devices.can]`` table of the car file, as the
driver uses it. One dataclass per table; each checks itself (:meth:`CanConfig.check`),
so the car file and a driver built in code are held to the same rules.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any, Literal

import can

from drivers.lawicel import PYTHON_CAN_BITRATES
from gateway.core.errors import ConfigError
from gateway.core.tables import ParamMap, check_choices

MITSUBA_REQUEST_ID = 0x08F89540  # the Mitsuba M2096D's request frame (29-bit)
DRIVE_TIMEOUT_S = 0.25  # the WaveSculptor22 coasts when no drive command came this long

Controller = Literal["wavesculptor22", "mitsuba"]
PollMode = Literal["none", "rtr", "mitsuba"]
ReceiveMode = Literal["burst", "notifier"]


@dataclass(frozen=True, slots=True)
class CanPollConfig:
    """Polling of controllers that answer on request (``[devices.can.poll]``).

    ``rtr``: an RTR on each of ``messages`` (comma-separated DBC names; "" = every periodic
    message of the controller's window) at ``rate_hz``. ``mitsuba``: the request frame
    ``request_id`` with bitmask ``request_mask`` at ``rate_hz``.
    """

    mode: PollMode = "none"  # rtr (WS22 RTR polls) or mitsuba (request bitmask frame)
    rate_hz: float = 5.0  # polls per second
    messages: str = ""  # rtr: comma-separated DBC message names ("" = every periodic one)
    request_id: int = MITSUBA_REQUEST_ID  # mitsuba: request frame id
    request_mask: int = 0x07  # mitsuba: request bitmask

    @property
    def message_names(self) -> tuple[str, ...]:
        """The DBC message names of ``messages``."""
        return tuple(m.strip() for m in self.messages.split(",") if m.strip())


@dataclass(frozen=True, slots=True)
class CanDriveConfig:
    """The drive-command sender for hardware-in-the-loop rigs (``[devices.can.drive]``,
    off by default).

    While enabled, ``MotorDriveCommand`` (``velocity_rpm``, ``current`` 0..1) and
    ``MotorPowerCommand`` (``bus_current`` 0..1, the limit) go out every ``period_s`` (at
    most half the controller's 250 ms timeout). Setpoints given by
    ``MotorCanDriver.set_drive`` expire after ``hold_s`` (0 = never); then nothing is
    sent and the controller coasts after 250 ms.
    """

    enabled: bool = False  # send drive commands (hardware-in-the-loop rigs only)
    # drive-command period (≤ 0.125: the WS22 coasts 250 ms after the last one)
    period_s: float = 0.1
    velocity_rpm: float = 0.0  # the setpoint rpm (±20000 = torque mode)
    current: float = 0.0  # the current setpoint as a fraction 0..1
    bus_current: float = 1.0  # the bus-current limit as a fraction 0..1
    # setpoints from MotorCanDriver.set_drive expire after this long (0 = never)
    hold_s: float = 0.0

    def check(self, prefix: str = "drive") -> None:
        """Refuse settings that would trip the 250 ms watchdog or leave 0..1."""
        if not 0 < self.period_s <= DRIVE_TIMEOUT_S / 2:
            raise ConfigError(f"{prefix}.period_s = {self.period_s}; must be in (0, "
                              f"{DRIVE_TIMEOUT_S / 2}] so one lost frame does not trip the "
                              f"controller's {DRIVE_TIMEOUT_S * 1000:.0f} ms timeout")
        for key in ("current", "bus_current"):
            value = getattr(self, key)
            if not 0.0 <= value <= 1.0:
                raise ConfigError(f"{prefix}.{key} = {value}; must be a fraction 0.0..1.0 "
                                  f"(never a percentage)")
        if not math.isfinite(self.velocity_rpm):
            raise ConfigError(f"{prefix}.velocity_rpm must be finite")
        if self.hold_s < 0:
            raise ConfigError(f"{prefix}.hold_s = {self.hold_s}; must be >= 0")


@dataclass(frozen=True, slots=True)
class CanSignalsConfig:
    """Which DBC signal (``Message.Signal[*scale]``) feeds each ``/motor/state`` field
    (``[devices.can.signals]``): "" = the controller's default, "none" = not mapped.
    ``bus_current_sign`` names a direction bit (1 = negative); ``trigger`` the message
    that publishes the state."""

    speed_rpm: str = ""  # the signal that feeds /motor/state speed_rpm
    speed_m_s: str = ""  # the signal that feeds /motor/state speed_m_s
    bus_voltage_v: str = ""  # the signal that feeds /motor/state bus_voltage_v
    bus_current_a: str = ""  # the signal that feeds /motor/state bus_current_a
    phase_current_a: str = ""  # the signal that feeds /motor/state phase_current_a
    motor_temp_c: str = ""  # the signal that feeds /motor/state motor_temp_c
    heatsink_temp_c: str = ""  # the signal that feeds /motor/state heatsink_temp_c
    dsp_temp_c: str = ""  # the signal that feeds /motor/state dsp_temp_c
    odometer_m: str = ""  # the signal that feeds /motor/state odometer_m
    bus_ah: str = ""  # the signal that feeds /motor/state bus_ah
    limit_flags: str = ""  # the signal that feeds /motor/state limit_flags
    error_flags: str = ""  # the signal that feeds /motor/state error_flags
    bus_current_sign: str = ""  # direction bit of bus_current_a (1 = negative)
    trigger: str = ""  # the message that publishes the state

    def overrides(self) -> dict[str, str]:
        """The fields given a signal (the rest keep the controller's preset)."""
        return {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name)}


@dataclass(frozen=True, slots=True)
class CanConfig:
    """The motor controller on CAN, through any python-can interface (``[devices.can]``).

    ``dbc`` "" uses the controller's built-in DBC; ``base_address`` is the WaveSculptor22
    base (default 0x400) or, with a DBC by path, where that DBC's lowest 32-id window sits
    on the wire (default: its own ids). ``tty_baudrate``, ``sleep_after_open_s``,
    ``status_poll_s`` (the ``F`` status poll), ``adapter_timestamps`` and ``rx_batch_s``
    apply to ``slcan`` adapters; ``options`` are passed to the python-can interface as
    they are (``[devices.can.options]``).
    """

    enabled: bool = True  # read the CAN motor controller
    # wavesculptor22 or mitsuba: the built-in DBC, default signal map and mock
    controller: Controller = "wavesculptor22"
    interface: str = "socketcan"  # any python-can interface name (slcan, pcan, kvaser, virtual, …)
    channel: str = "can0"  # interface channel (slcan: the serial port)
    bitrate: int | None = 500000  # CAN bit rate (WS22 default 500 k)
    dbc: str = ""  # a DBC file instead of the built-in one
    # the controller's base (a multiple of 0x20; unset: WS22 0x400); with dbc, where that DBC's
    # lowest 32-id window sits on the wire
    base_address: int | None = None
    dc_base_address: int = 0x500  # the WS22 driver-controls base (drive commands)
    wheel_radius_m: float = 0.0  # > 0: speed_m_s from rpm when the DBC has no vehicle speed
    tty_baudrate: int = 115200  # slcan: serial baud
    sleep_after_open_s: float = 2.0  # slcan: settle time after opening the port
    # slcan: poll the F status flags (bus errors, error passive) this often; 0 = off
    status_poll_s: float = 1.0
    stall_s: float = 2.0  # silence longer than this counts as a stall
    # Reception (docs/PERFORMANCE.md): "burst" is the driver's own receive thread, a burst
    # per wake-up; "notifier" python-can's Notifier, a callback per frame (three times the
    # CPU). After an idle frame the reader waits rx_linger_s to take the next ones together
    # (unset: 50 ms on virtual, 20 ms on socketcan, else 0; stamps keep the interface's
    # receive time). slcan: adapter_timestamps switches on the adapter's own receive
    # times (Z1), which let it batch reads (rx_batch_s; unset: automatic while frames are
    # stamped, 0: off).
    receive: ReceiveMode = "burst"
    # after an idle frame, wait this long (0..0.1 s) to take the next frames together; unset: 50 ms
    # on virtual, 20 ms on socketcan (stamps keep the interface's receive time), 0 otherwise
    rx_linger_s: float | None = None
    # slcan: batch reads over this period (0..0.1 s); unset: automatic while frames carry adapter
    # timestamps (sized to the tty buffer), 0: off
    rx_batch_s: float | None = None
    # slcan: switch on the adapter's own receive timestamps (Z1) and stamp frames with them
    adapter_timestamps: bool = True
    poll: CanPollConfig = field(default_factory=CanPollConfig)
    drive: CanDriveConfig = field(default_factory=CanDriveConfig)
    signals: CanSignalsConfig = field(default_factory=CanSignalsConfig)
    # options passed as they are to the python-can interface (e.g. receive_own_messages)
    options: ParamMap = field(default_factory=ParamMap)

    def bus_options(self) -> dict[str, Any]:
        """Keyword arguments for the python-can bus besides interface, channel, bitrate."""
        out: dict[str, Any] = {}
        if self.interface == "slcan":
            out = {"tty_baudrate": self.tty_baudrate,
                   "sleep_after_open": self.sleep_after_open_s,
                   "adapter_timestamps": self.adapter_timestamps}
            if self.rx_batch_s is not None:
                out["rx_batch_s"] = self.rx_batch_s
        out.update(self.options.as_dict())
        return out

    def check(self, where: str = "devices.can", source: str = "") -> None:
        """Refuse what the controller, the interface or the watchdog cannot take."""
        at = f"{source}: {where}" if source else where
        check_choices(self, at)
        if self.interface not in can.VALID_INTERFACES:
            raise ConfigError(f"{at}.interface = {self.interface!r}; allowed: "
                              f"{', '.join(sorted(can.VALID_INTERFACES))}")
        if self.bitrate is not None:
            if self.interface == "slcan" and self.bitrate not in PYTHON_CAN_BITRATES:
                raise ConfigError(f"{at}.bitrate = {self.bitrate}; slcan allows: "
                                  f"{', '.join(map(str, PYTHON_CAN_BITRATES))}")
            if not self.bitrate > 0:
                raise ConfigError(f"{at}.bitrate = {self.bitrate}; must be > 0")
        if self.controller == "wavesculptor22" and not self.dbc:
            for name, address in (("base_address", self.base_address),
                                  ("dc_base_address", self.dc_base_address)):
                if address is not None and (not 0 <= address < 0x7E0 or address % 0x20):
                    raise ConfigError(f"{at}.{name} = {address:#x}; must be a multiple of "
                                      f"0x20 in 0x000..0x7C0 (device id x 32)")
        for name, value in (("poll.rate_hz", self.poll.rate_hz),
                            ("status_poll_s", self.status_poll_s),
                            ("stall_s", self.stall_s),
                            ("sleep_after_open_s", self.sleep_after_open_s),
                            ("wheel_radius_m", self.wheel_radius_m)):
            positive = name in ("poll.rate_hz", "stall_s")
            if value < 0 or (positive and not value > 0):
                raise ConfigError(f"{at}.{name} = {value}; must be "
                                  f"{'> 0' if positive else '>= 0'}")
        for name, opt in (("rx_linger_s", self.rx_linger_s), ("rx_batch_s", self.rx_batch_s)):
            if opt is not None and not 0.0 <= opt <= 0.1:
                raise ConfigError(f"{at}.{name} = {opt}; must be 0 (off) .. 0.1 s")
        if not 0 <= self.poll.request_id <= 0x1FFF_FFFF or \
                not 0 <= self.poll.request_mask <= 0xFF:
            raise ConfigError(f"{at}.poll.request_id/request_mask out of range "
                              f"(29-bit id, 8-bit mask)")
        if self.drive.enabled and self.controller != "wavesculptor22":
            raise ConfigError(f"{at}.drive.enabled = true; only the wavesculptor22 takes "
                              f"drive commands over CAN")
        self.drive.check(f"{at}.drive")
