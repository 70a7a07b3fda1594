"""An emulated Tritium/Prohelion WaveSculptor22 motor controller, and its driver controls.

:class:`Ws22Device` is the sans-IO model: it broadcasts every documented message at its
documented period (the DBC's ``GenMsgCycleTime``: 200 ms and 1 s groups) with values from
the plant, answers RTR polls at once, obeys the drive/power/reset commands and goes to
neutral (no motor current) 250 ms after the last drive command. Frames are encoded with
the driver's own built-in DBC, rebased to the configured base addresses.
:class:`DriverControlsEmulator` stands in for the car's driver-controls board: it sends
the drive command every 100 ms from the plant's pedal (torque mode), as on the 2013
Team Arrow bus.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from cantools.database.can import Database, Message

from drivers.can_dbc import (
    WS22_DC_BASE,
    WS22_LIMIT_BITS,
    WS22_MC_BASE,
    IdMap,
    builtin_dbc_path,
    load_dbc,
)
from drivers.can_frame import CanFrame
from firmware_mocks.can_node import CanNodeEmulator
from firmware_mocks.plant_interface import MotorState, Plant, PowerState

log = logging.getLogger(__name__)

TRITIUM_ID = 0x00004003  # the manual's device identifier
# sent once after a reset (docs/devices/can.md, "WaveSculptor22: link layer")
BOOTLOADER_ID = 0x7F1
ACTMOT = int.from_bytes(b"ACTMOT", "little")
TORQUE_MODE_RPM = 20_000.0  # an unreachable velocity: the current loop limits
RESET_PAUSE_S = 0.1


def ws22_database() -> Database:
    """The built-in WaveSculptor22 DBC (the driver's codec)."""
    return load_dbc(builtin_dbc_path("wavesculptor22"))


def ws22_id_map(base: int = WS22_MC_BASE, dc_base: int = WS22_DC_BASE) -> IdMap:
    """DBC windows 0x400/0x500 moved to the controller's and driver controls' bases."""
    return IdMap(((WS22_MC_BASE, base), (WS22_DC_BASE, dc_base)))


@dataclass
class Ws22Device:
    """The controller's behaviour without I/O: schedule, commands, watchdog, values."""

    db: Database = field(default_factory=ws22_database)
    base: int = WS22_MC_BASE
    dc_base: int = WS22_DC_BASE
    serial_number: int = 9300
    require_drive: bool = True  # a real WS22 only drives while commanded
    max_bus_current_a: float = 100.0
    ke_v_per_rpm: float = 0.12  # back-EMF constant of the emulated hub motor
    phase_resistance_ohm: float = 0.05
    drive_velocity_rpm: float = 0.0
    drive_current: float = 0.0
    bus_current_limit: float = 1.0
    last_drive_s: float | None = None
    active_motor: int = 0
    resets: int = 0
    tx_errors: int = 0
    rx_errors: int = 0
    _odo_offset_m: float = 0.0
    _ah_offset: float = 0.0
    _pause_until_s: float = -1.0
    _next_due: dict[str, float] = field(default_factory=dict)
    _messages: dict[str, Message] = field(default_factory=dict)
    _periods: dict[str, float] = field(default_factory=dict)
    _by_wire: dict[int, Message] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.id_map = ws22_id_map(self.base, self.dc_base)
        for msg in self.db.messages:
            self._messages[msg.name] = msg
            if WS22_MC_BASE <= msg.frame_id < WS22_MC_BASE + 0x20:
                self._by_wire[self.id_map.to_wire(msg.frame_id, False)] = msg
                if msg.cycle_time and msg.senders == ["WaveSculptor22"]:
                    self._periods[msg.name] = msg.cycle_time / 1000.0
            elif WS22_DC_BASE <= msg.frame_id < WS22_DC_BASE + 0x20:
                self._by_wire[self.id_map.to_wire(msg.frame_id, False)] = msg

    @property
    def periods(self) -> Mapping[str, float]:
        """Broadcast message name → period in seconds."""
        return self._periods

    def neutral(self, t_s: float) -> bool:
        """True when no valid drive command arrived in the last 250 ms."""
        if not self.require_drive:
            return False
        return self.last_drive_s is None or t_s - self.last_drive_s > 0.25

    # -- output ----------------------------------------------------------------------
    def due(self, t_s: float, plant: Plant) -> list[CanFrame]:
        """The broadcasts due at ``t_s`` (phase kept; missed periods skipped, no burst)."""
        if t_s < self._pause_until_s:
            return []
        names = []
        for name, period in self._periods.items():
            nxt = self._next_due.get(name)
            if nxt is None or t_s >= nxt:
                names.append(name)
                base = t_s if nxt is None else nxt
                self._next_due[name] = max(base + period, t_s + period / 2)
        if not names:
            return []
        motor, power = plant.motor(t_s), plant.power(t_s)
        return [self.frame(n, t_s, motor, power) for n in names]

    def next_due_s(self) -> float:
        """When the next broadcast is due."""
        return min(self._next_due.values(), default=0.0)

    def values(self, name: str, t_s: float, m: MotorState, p: PowerState) -> dict[str, Any]:
        """The signal values of one message at ``t_s``."""
        neutral = self.neutral(t_s)
        bus_i = 0.0 if neutral else m.bus_current_a
        phase_i = 0.0 if neutral else m.phase_current_a
        iq = phase_i * math.sqrt(2)
        bemf = self.ke_v_per_rpm * m.rpm
        if name == "IDInfo":
            return {"TritiumID": TRITIUM_ID, "SerialNumber": self.serial_number}
        if name == "Status":
            return {"LimitFlags": self.limit_flags(t_s, m), "ErrorFlags": m.error_flags & 0xFFFF,
                    "ActiveMotor": self.active_motor, "TxErrorCount": min(255, self.tx_errors),
                    "RxErrorCount": min(255, self.rx_errors)}
        if name == "BusMeasurement":
            return {"BusVoltage": m.bus_voltage_v, "BusCurrent": bus_i}
        if name == "VelocityMeasurement":
            return {"MotorVelocity": m.rpm, "VehicleVelocity": m.vehicle_speed_m_s}
        if name == "PhaseCurrentMeasurement":
            return {"PhaseCurrentB": phase_i, "PhaseCurrentC": phase_i}
        if name == "MotorVoltageVectorMeasurement":
            return {"Vq": bemf + self.phase_resistance_ohm * iq, "Vd": 0.0}
        if name == "MotorCurrentVectorMeasurement":
            return {"Iq": iq, "Id": 0.0}
        if name == "MotorBackEMFMeasurementPrediction":
            return {"BEMFq": bemf, "BEMFd": 0.0}
        if name == "VoltageRail15VMeasurement":
            return {"ReservedSupply15V": 0.0, "Supply15V": 14.92}
        if name == "VoltageRail3V31V9Measurement":
            return {"Supply1V9": 1.855, "Supply3V3": 3.292}
        if name == "HeatsinkMotorTempMeasurement":
            return {"MotorTemp": m.motor_temp_c, "HeatsinkTemp": m.heatsink_temp_c}
        if name == "DspBoardTempMeasurement":
            return {"DspBoardTemp": m.dsp_temp_c, "ReservedDspBoardTemp": 0.0}
        if name == "OdometerBusAhMeasurement":
            return {"Odometer": m.odometer_m - self._odo_offset_m,
                    "DCBusAh": m.bus_ah - self._ah_offset}
        if name == "SlipSpeedMeasurement":
            return {"ReservedSlipSpeed": 0.0, "SlipSpeed": 0.0}
        msg = self._messages[name]
        return {s.name: 0 for s in msg.signals}  # reserved messages

    def limit_flags(self, t_s: float, m: MotorState) -> int:
        """The plant's flags plus the loop that limits the commanded output."""
        flags = m.limit_flags & 0xFFFF
        if self.neutral(t_s):
            return flags
        if abs(self.drive_velocity_rpm) >= TORQUE_MODE_RPM:
            flags |= 1 << WS22_LIMIT_BITS["motor_current"]
        elif abs(m.rpm) >= abs(self.drive_velocity_rpm) - 1.0:
            flags |= 1 << WS22_LIMIT_BITS["velocity"]
        if m.bus_current_a > self.bus_current_limit * self.max_bus_current_a:
            flags |= 1 << WS22_LIMIT_BITS["bus_current"]
        return flags

    def frame(self, name: str, t_s: float, m: MotorState, p: PowerState) -> CanFrame:
        """One message as a wire frame."""
        msg = self._messages[name]
        data = msg.encode(self.values(name, t_s, m, p), scaling=True, strict=False)
        return CanFrame(self.id_map.to_wire(msg.frame_id, False), data)

    # -- input -----------------------------------------------------------------------
    def handle(self, frame: CanFrame, t_s: float, plant: Plant) -> list[CanFrame]:
        """A frame from the bus: RTR poll → immediate reply; commands → new state."""
        if frame.extended or frame.error:
            return []
        msg = self._by_wire.get(frame.arbitration_id)
        if msg is None:
            return []
        if frame.remote:
            if msg.name in self._periods or msg.senders == ["WaveSculptor22"]:
                return [self.frame(msg.name, t_s, plant.motor(t_s), plant.power(t_s))]
            return []
        if len(frame.data) < msg.length:
            return []
        values = msg.decode(frame.data, decode_choices=False)
        if msg.name == "MotorDriveCommand":
            vel, cur = values["MotorVelocitySetpoint"], values["MotorCurrentSetpoint"]
            if math.isfinite(vel) and math.isfinite(cur) and 0.0 <= cur <= 1.0:
                self.drive_velocity_rpm, self.drive_current = vel, cur
                self.last_drive_s = t_s
        elif msg.name == "MotorPowerCommand":
            limit = values["BusCurrentLimit"]
            if math.isfinite(limit) and 0.0 <= limit <= 1.0:
                self.bus_current_limit = limit
        elif msg.name == "ResetCommand":
            return self.reset(t_s, plant)
        elif msg.name == "ActiveMotorChange" and values["ActiveMotorChangeText"] == ACTMOT \
                and 0 <= values["ActiveMotor"] <= 9:
            self.active_motor = int(values["ActiveMotor"])
        return []

    def reset(self, t_s: float, plant: Plant) -> list[CanFrame]:
        """Software reset: odometer and Ah restart, neutral, the bootloader speaks."""
        m = plant.motor(t_s)
        self._odo_offset_m, self._ah_offset = m.odometer_m, m.bus_ah
        self.last_drive_s = None
        self.resets += 1
        self._pause_until_s = t_s + RESET_PAUSE_S
        self._next_due.clear()
        log.info("ws22: reset at t=%.2f s", t_s)
        return [CanFrame(BOOTLOADER_ID, bytes(8))]


class Ws22Emulator(CanNodeEmulator):
    """The WaveSculptor22 device model on a python-can bus, fed by the plant."""

    name = "wavesculptor22"

    def __init__(self, plant: Plant, clock: Any, *, device: Ws22Device | None = None,
                 **kwargs: Any) -> None:
        super().__init__(plant, clock, **kwargs)
        self.device = device or Ws22Device()

    def produce(self, t_s: float) -> list[CanFrame]:
        """Broadcasts due now; the node's CAN error counters go into Status."""
        self.device.tx_errors, self.device.rx_errors = self.tx_errors, self.rx_errors
        return self.device.due(t_s, self.plant)

    def on_frame(self, frame: CanFrame, t_s: float) -> list[CanFrame]:
        """RTR polls and commands."""
        return self.device.handle(frame, t_s, self.plant)

    def next_due_s(self, t_s: float) -> float:
        """The next broadcast."""
        return self.device.next_due_s()


class DriverControlsEmulator(CanNodeEmulator):
    """The driver-controls board: drive + power commands every 100 ms, its ID every 1 s.

    Torque mode: velocity ±20000 rpm, current = the plant's pedal position
    (docs/devices/can.md, "WaveSculptor22: drive commands and watchdog").
    """

    name = "driver-controls"

    def __init__(self, plant: Plant, clock: Any, *, dc_base: int = WS22_DC_BASE,
                 db: Database | None = None, period_s: float = 0.1, **kwargs: Any) -> None:
        super().__init__(plant, clock, **kwargs)
        self.db = db or ws22_database()
        self.id_map = ws22_id_map(WS22_MC_BASE, dc_base)
        self.period_s = period_s
        self._drive = self.db.get_message_by_name("MotorDriveCommand")
        self._power = self.db.get_message_by_name("MotorPowerCommand")
        self._ident = self.db.get_message_by_name("DriverControlsIdentification")
        self._next_s = 0.0
        self._next_id_s = 0.0

    def produce(self, t_s: float) -> list[CanFrame]:
        """The commands due at ``t_s``."""
        out = []
        if t_s >= self._next_s:
            self._next_s = max(self._next_s + self.period_s, t_s + self.period_s / 2)
            m = self.plant.motor(t_s)
            pedal = min(1.0, max(0.0, m.throttle))
            vel = TORQUE_MODE_RPM if m.torque_nm >= 0 else -TORQUE_MODE_RPM
            out.append(self._frame(self._drive, {"MotorVelocitySetpoint": vel,
                                                 "MotorCurrentSetpoint": pedal}))
            out.append(self._frame(self._power, {"ReservedMotorPower": 0.0,
                                                 "BusCurrentLimit": 1.0}))
        if t_s >= self._next_id_s:
            self._next_id_s = max(self._next_id_s + 1.0, t_s + 0.5)
            out.append(self._frame(self._ident, {"DriverControlsID": 0x1F86,
                                                 "DriverControlsSerialNumber": 0x54303836}))
        return out

    def _frame(self, msg: Message, values: dict[str, Any]) -> CanFrame:
        return CanFrame(self.id_map.to_wire(msg.frame_id, False), msg.encode(values))

    def next_due_s(self, t_s: float) -> float:
        """The next command."""
        return min(self._next_s, self._next_id_s)
