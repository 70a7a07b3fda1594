"""An emulated Mitsuba M2096D motor controller: silent until polled, on 29-bit ids.

It answers the request frame (``0x08F89540``, one byte: bit 0 → Frame0, bit 1 → Frame1,
bit 2 → Frame2) and RTRs on the response ids (some teams poll that way), with values from
the plant. Frames are encoded with a DBC: the project's own (written from the layout in
docs/devices/can.md) by default, or any team DBC with the same message names, e.g. UBC's
Brightside DBC. Layout facts: docs/devices/can.md, "Mitsuba M2096D (unverified)" (team
DBCs; unverified).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from cantools.database.can import Database, Message

from drivers.can_dbc import builtin_dbc_path, load_dbc
from drivers.can_frame import CanFrame
from firmware_mocks.can_node import CanNodeEmulator
from firmware_mocks.plant_interface import MotorState, Plant

log = logging.getLogger(__name__)

REQUEST_ID = 0x08F89540
FRAME_NAMES = ("Mitsuba_Frame0", "Mitsuba_Frame1", "Mitsuba_Frame2")


def clamp_to_signal(msg: Message, values: dict[str, Any]) -> dict[str, Any]:
    """Every signal of ``msg`` (missing ones 0), clamped to what its bits can carry."""
    out: dict[str, Any] = {}
    for sig in msg.signals:
        v = float(values.get(sig.name, 0))
        if sig.is_float:
            out[sig.name] = v
            continue
        raw_max = (1 << (sig.length - (1 if sig.is_signed else 0))) - 1
        raw_min = -(raw_max + 1) if sig.is_signed else 0
        lo = raw_min * sig.scale + sig.offset
        hi = raw_max * sig.scale + sig.offset
        lo, hi = min(lo, hi), max(lo, hi)
        v = min(hi, max(lo, v))
        out[sig.name] = round((v - sig.offset) / sig.scale) * sig.scale + sig.offset
    return out


class MitsubaDevice:
    """The controller without I/O: request frames in, status frames out."""

    def __init__(self, db: Database | None = None, request_id: int = REQUEST_ID) -> None:
        self.db = db or load_dbc(builtin_dbc_path("mitsuba"))
        self.request_id = request_id
        self.frames = [self.db.get_message_by_name(n) for n in FRAME_NAMES]
        self.requests = 0

    def values(self, index: int, m: MotorState) -> dict[str, Any]:
        """Engineering values of Frame ``index`` for the plant's motor state."""
        if index == 0:
            return {"BatteryVoltage": m.bus_voltage_v, "BatteryCurrent": abs(m.bus_current_a),
                    "BatteryCurrentDirection": 1 if m.bus_current_a < 0 else 0,
                    "MotorCurrentPeakAverage": abs(m.phase_current_a),
                    "FETTemperature": m.heatsink_temp_c, "MotorRotatingSpeed": abs(m.rpm),
                    "PWMDuty": 100.0 * min(1.0, max(0.0, m.throttle)), "LeadAngle": 0.0}
        if index == 1:
            return {"PowerMode": 1, "MotorControlMode": 0,
                    "AcceleratorPosition": 100.0 * min(1.0, max(0.0, m.throttle)),
                    "RegenerationVRPosition": 0.0, "DigitSWPosition": 0,
                    "OutputTargetValue": abs(m.phase_current_a),
                    "DriveActionStatus": 2 if m.rpm == 0 else 1, "RegenerationStatus": 0}
        return {"ErrorBits": m.error_flags & 0xFFFF_FFFF, "OverHeatLevel": 0}

    def frame(self, index: int, m: MotorState) -> CanFrame:
        """Frame ``index`` (0, 1, 2) as a wire frame."""
        msg = self.frames[index]
        data = msg.encode(clamp_to_signal(msg, self.values(index, m)), strict=False)
        return CanFrame(msg.frame_id, data, extended=True)

    def handle(self, frame: CanFrame, t_s: float, plant: Plant) -> list[CanFrame]:
        """The reply to a request frame or to an RTR on a response id."""
        if not frame.extended or frame.error:
            return []
        if frame.arbitration_id == self.request_id and not frame.remote and frame.data:
            self.requests += 1
            m = plant.motor(t_s)
            return [self.frame(i, m) for i in range(3) if frame.data[0] >> i & 1]
        if frame.remote:
            for i, msg in enumerate(self.frames):
                if msg.frame_id == frame.arbitration_id:
                    return [self.frame(i, plant.motor(t_s))]
        return []


class MitsubaEmulator(CanNodeEmulator):
    """The Mitsuba device model on a python-can bus."""

    name = "mitsuba"

    def __init__(self, plant: Plant, clock: Any, *, dbc: str | Path | None = None,
                 device: MitsubaDevice | None = None, **kwargs: Any) -> None:
        super().__init__(plant, clock, **kwargs)
        self.device = device or MitsubaDevice(load_dbc(dbc) if dbc else None)

    def on_frame(self, frame: CanFrame, t_s: float) -> list[CanFrame]:
        """Requests."""
        return self.device.handle(frame, t_s, self.plant)
