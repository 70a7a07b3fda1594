"""The mock device stack: one plant, every emulator on its own pty, stable port paths."""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from firmware_mocks.faults import FaultSchedule
from firmware_mocks.plant_interface import Plant
from firmware_mocks.pty_link import PtyPort
from firmware_mocks.serial_emulator import SerialEmulator
from firmware_mocks.wtgahrs1 import FactorySettings, Wtgahrs1Device, Wtgahrs1Emulator
from gateway.core.clock import Clock

if TYPE_CHECKING:
    from drivers.daq.sensors import ChannelMap

log = logging.getLogger(__name__)

DEVICES = ("wtgahrs1", "nmea", "can", "daq")
# The past a live plant keeps for the emulators' queries: they ask for now or a moment
# ago, so ten minutes bound its memory (~14 MB) however long the stack runs.
LIVE_HISTORY_S = 600.0


@dataclass(frozen=True, slots=True)
class StackOptions:
    """Which emulators to run and how."""

    wtgahrs1: bool = True
    nmea: bool = True
    wtgahrs1_factory: FactorySettings = FactorySettings()
    nmea_rate_hz: float = 5.0
    nmea_baud: int = 38400
    nmea_talker: str = "GN"
    seed: int = 1
    faults: dict[str, FaultSchedule] = field(default_factory=dict)
    # The CAN motor controller behind an emulated slcan USB adapter (a pty).
    can: bool = True
    can_controller: str = "wavesculptor22"
    can_base_address: int = 0x400
    can_dc_base_address: int = 0x500
    can_driver_controls: bool = True  # off when the gateway itself sends drive commands
    can_dbc: str | None = None  # Mitsuba: a team DBC to encode with (default: built-in)
    # The analog DAQ board speaking the stream protocol (a pty), fed through the inverse
    # of the channel map's transfer functions (None: the reference car's map).
    daq: bool = True
    daq_channels: ChannelMap | None = None
    daq_noise_v: float = 0.0003
    daq_clock_error_ppm: float = 25.0
    # The vehicle plant's scenario: a built-in name or a TOML path (None: the paper's
    # track run, ``paper-track-40kmh``). Ignored when a plant is passed in.
    scenario: str | None = None


class MockStack:
    """Starts the emulators; :meth:`start` returns the device paths a gateway opens."""

    def __init__(self, clock: Clock, workdir: Path, options: StackOptions = StackOptions(),
                 plant: Plant | None = None) -> None:
        self.clock = clock
        self.workdir = Path(workdir)
        self.options = options
        if plant is None:
            from firmware_mocks.plant import VehiclePlant
            from firmware_mocks.scenario import load_scenario

            # Plant time 0 is the clock's time 0, which is what emulators pass as t_s.
            plant = VehiclePlant(load_scenario(options.scenario or "paper-track-40kmh"),
                                 start_utc_ns=clock.to_utc_ns(0), history_s=LIVE_HISTORY_S)
        self.plant: Plant = plant
        self.emulators: dict[str, SerialEmulator] = {}

    def start(self) -> dict[str, str]:
        """Plug every emulator in; return ``{device: path}``."""
        self.workdir.mkdir(parents=True, exist_ok=True)
        o = self.options
        for bad in set(o.faults) - set(DEVICES):
            raise ValueError(f"fault for unknown device {bad!r}; devices: {', '.join(DEVICES)}")
        if o.wtgahrs1:
            self.emulators["wtgahrs1"] = Wtgahrs1Emulator(
                self.plant, self.clock, PtyPort(self.workdir / "wtgahrs1"),
                device=Wtgahrs1Device(o.wtgahrs1_factory),
                faults=o.faults.get("wtgahrs1", FaultSchedule()), seed=o.seed)
        if o.nmea:
            from firmware_mocks.nmea_gps import NmeaGpsEmulator

            self.emulators["nmea"] = NmeaGpsEmulator(
                self.plant, self.clock, PtyPort(self.workdir / "nmea"),
                faults=o.faults.get("nmea", FaultSchedule()), seed=o.seed + 1,
                rate_hz=o.nmea_rate_hz, talker=o.nmea_talker,
                baud=o.nmea_baud)
        if o.can:
            from firmware_mocks.slcan_adapter import mock_can_bus

            self.emulators["can"] = mock_can_bus(
                self.plant, self.clock, PtyPort(self.workdir / "can"),
                controller=o.can_controller, base_address=o.can_base_address,
                dc_base_address=o.can_dc_base_address, driver_controls=o.can_driver_controls,
                dbc=o.can_dbc, faults=o.faults.get("can", FaultSchedule()), seed=o.seed + 2)
        if o.daq:
            from firmware_mocks.usb2000 import BoardSettings, Usb2000Emulator

            self.emulators["daq"] = Usb2000Emulator(
                self.plant, self.clock, PtyPort(self.workdir / "daq"), channels=o.daq_channels,
                settings=BoardSettings(noise_v=o.daq_noise_v,
                                       clock_error_ppm=o.daq_clock_error_ppm),
                faults=o.faults.get("daq", FaultSchedule()), seed=o.seed + 3)
        for emu in self.emulators.values():
            emu.start()
        return self.ports()

    def ports(self) -> dict[str, str]:
        """``{device: path}`` of the running emulators."""
        return {name: emu.port.path for name, emu in self.emulators.items()}

    def write_ports(self, path: Path) -> None:
        """Write the device paths as JSON (atomically: readers never see half a file)."""
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(self.ports(), indent=2) + "\n")
        tmp.replace(path)

    def stop(self) -> None:
        """Stop and unplug every emulator."""
        for emu in self.emulators.values():
            emu.stop()
        self.emulators.clear()
