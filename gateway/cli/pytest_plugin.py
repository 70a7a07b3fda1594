"""A pytest plugin: the car's devices, emulated on ptys, for other people's tests.

Installed with sungate (the ``pytest11`` entry point), so a project that tests its own
code against the car's devices needs only ``pip install sungate``::

    def test_my_logger_reads_the_gps(sungate_emulators):
        car = sungate_emulators(devices=["nmea"], speedup=5)
        fixes = my_code.read_nmea(car.ports["nmea"], seconds=2)
        assert abs(fixes[-1].speed - car.truth()["speed_m_s"]) < 1.0

Every emulator speaks the real wire protocol on a pseudo-terminal (open it with pyserial
like ``/dev/ttyUSB0``); the CAN motor controller sits behind an emulated slcan adapter on
a pty, and its python-can ``virtual`` channel is :attr:`EmulatedCar.can_channel` for code
in the test's own process. One vehicle plant feeds them all, so the devices agree with each
other and with :meth:`EmulatedCar.truth`. Everything started ends when the test ends
(passed, failed or interrupted); paths and channel names are unique per test, so the
plugin works under pytest-xdist.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from firmware_mocks.faults import Fault, FaultSchedule
from firmware_mocks.plant import VehiclePlant
from firmware_mocks.scenario import load_scenario
from firmware_mocks.stack import DEVICES, LIVE_HISTORY_S, MockStack, StackOptions
from firmware_mocks.wtgahrs1 import FactorySettings
from gateway.cli.captures import parse_replay
from gateway.cli.emulate import replay_emulators
from gateway.core.clock import Clock


def parse_fault(text: str) -> tuple[str, Fault]:
    """``DEVICE:KIND@START+DURATION[:RATE]`` (as ``sungate emulate --fault``)."""
    device, sep, spec = text.partition(":")
    if not sep or device not in DEVICES:
        raise ValueError(f"bad fault {text!r}: expected DEVICE:KIND@START+DURATION[:RATE] "
                         f"with DEVICE one of {', '.join(DEVICES)}")
    return device, Fault.parse(spec)


@dataclass
class EmulatedCar:
    """The emulated car of one :func:`sungate_emulators` call."""

    ports: dict[str, str]  # {device: pty path}: "wtgahrs1", "nmea", "can" (slcan), "daq"
    can_channel: str | None  # the python-can virtual channel of the CAN bus (in-process)
    clock: Clock  # the emulators' clock (sped up by ``speedup``)
    plant: VehiclePlant
    stack: MockStack = field(repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def truth(self) -> dict[str, Any]:
        """What the plant says now: simulated time, position, speed, attitude, and the
        energies since the start (what the devices report, without their noise)."""
        t_s = max(0.0, self.clock.elapsed_s())
        k = self.plant.kinematics(t_s)
        totals = self.plant.totals(t_s)
        return {"t_s": t_s, "latitude_deg": k.latitude_deg, "longitude_deg": k.longitude_deg,
                "altitude_m": k.altitude_m, "speed_m_s": k.speed_m_s,
                "course_deg": k.course_deg, "roll_deg": k.roll_deg, "pitch_deg": k.pitch_deg,
                "yaw_deg": k.yaw_deg, **dataclasses.asdict(totals)}

    def inject(self, fault: str | Fault, device: str | None = None) -> None:
        """A fault from now on: ``"nmea:stall@0+2"`` (START seconds from now), or a
        :class:`Fault` for ``device``. Kinds: corrupt, stall, unplug (and error_frames,
        bus_off on can; drop_blocks, bad_crc, overrun on daq)."""
        if isinstance(fault, str):
            device, fault = parse_fault(fault)
        if device not in self.stack.emulators:
            raise ValueError(f"no emulated {device!r} in this car; it has "
                             f"{', '.join(self.stack.emulators) or 'none'}")
        now = max(0.0, self.clock.elapsed_s())
        timed = dataclasses.replace(fault, start_s=now + fault.start_s)
        emulator = self.stack.emulators[device]
        with self._lock:
            for target in (emulator, *getattr(emulator, "nodes", ())):
                target.faults = FaultSchedule((*target.faults.faults, timed))

    def stop(self) -> None:
        """Unplug every emulator (also done when the test ends)."""
        self.stack.stop()


Factory = Callable[..., EmulatedCar]


def start_car(workdir: Path, *, devices: Iterable[str] = DEVICES, scenario: str | None = None,
              speedup: float = 1.0, faults: Sequence[str] = (), seed: int | None = None,
              wtgahrs1_baud: int = 115200, replay: Mapping[str, str | Path] | None = None,
              replay_speed: float = 1.0, loop: bool = False) -> EmulatedCar:
    """Start the plant and the chosen emulators on ptys under ``workdir``; the devices in
    ``replay`` ({device: capture}) play that capture instead (see ``sungate emulate
    --replay``)."""
    replays = [parse_replay(f"{device}={path}") for device, path in (replay or {}).items()]
    chosen = set(devices) - {device for device, _ in replays}
    unknown = chosen - set(DEVICES)
    if unknown:
        raise ValueError(f"unknown devices {sorted(unknown)}; devices: {', '.join(DEVICES)}")
    schedules: dict[str, list[Fault]] = {}
    for text in faults:
        device, fault = parse_fault(text)
        schedules.setdefault(device, []).append(fault)
    clock = Clock(speedup)
    sc = load_scenario(scenario or "paper-track-40kmh")
    if seed is not None:  # None: the scenario's own seed
        sc = dataclasses.replace(sc, run=dataclasses.replace(sc.run, seed=seed))
    seed = sc.run.seed
    plant = VehiclePlant(sc, start_utc_ns=clock.to_utc_ns(0), history_s=LIVE_HISTORY_S)
    options = StackOptions(
        wtgahrs1="wtgahrs1" in chosen, nmea="nmea" in chosen, can="can" in chosen,
        daq="daq" in chosen, seed=seed, wtgahrs1_factory=FactorySettings(baud=wtgahrs1_baud),
        faults={d: FaultSchedule(tuple(f)) for d, f in schedules.items()})
    stack = MockStack(clock, workdir, options, plant=plant)
    replayed = replay_emulators(replays, plant, clock, workdir, speed=replay_speed, loop=loop)
    stack.start()
    for device, emulator in replayed.items():  # the stack stops them with its own
        emulator.start()
        stack.emulators[device] = emulator
    can = stack.emulators.get("can")
    return EmulatedCar(stack.ports(), getattr(can, "channel", None), clock, plant, stack)


@pytest.fixture
def sungate_emulators(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Factory]:
    """A factory of emulated cars: ``sungate_emulators(devices=[...], scenario=...,
    speedup=1.0, faults=["nmea:corrupt@2+1:0.01"], seed=None, wtgahrs1_baud=115200,
    replay={"nmea": "my_drive.log"}, replay_speed=1.0, loop=False)`` returns an
    :class:`EmulatedCar` (``.ports``, ``.can_channel``, ``.truth()``, ``.inject()``). A
    replayed device plays its capture (a sungate log, a python-can log for can, or plain
    bytes) with the recorded timing. Every car started is stopped when the test ends."""
    cars: list[EmulatedCar] = []

    def start(**kwargs: Any) -> EmulatedCar:
        car = start_car(tmp_path_factory.mktemp("sungate-car"), **kwargs)
        cars.append(car)
        return car

    try:
        yield start
    finally:
        for car in cars:
            car.stop()
