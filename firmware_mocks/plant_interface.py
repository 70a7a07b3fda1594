"""The narrow interface between the vehicle plant and the device emulators.

An emulator asks its plant for the state at a simulation time and turns it into its
device's wire bytes. Every emulator reads the same plant, so all instruments tell one
consistent story. :class:`firmware_mocks.plant.VehiclePlant` implements it (the simulated
car of a scenario); :class:`firmware_mocks.trajectory.TrackTrajectory` is a closed-form
stand-in for unit tests.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol


@dataclass(frozen=True, slots=True)
class KinematicState:
    """What the navigation instruments (IMU, barometer, GPS) observe at ``t_s``.

    Body axes: x forward, y left, z up. The accelerometer measures specific force, so a
    car at rest reads +g on z. Heading is degrees clockwise from true north.
    """

    t_s: float
    utc_ns: int
    latitude_deg: float
    longitude_deg: float
    altitude_m: float
    speed_m_s: float
    course_deg: float
    accel_m_s2: tuple[float, float, float]
    gyro_rad_s: tuple[float, float, float]
    roll_deg: float
    pitch_deg: float
    yaw_deg: float
    pressure_pa: float
    temperature_c: float
    satellites: int = 12
    hdop: float = 0.8
    pdop: float = 1.3
    vdop: float = 1.0
    gps_fix: bool = True


@dataclass(frozen=True, slots=True)
class PowerState:
    """The electrical bus as the DAQ's voltage and current sensors see it.

    ``bus_current_a`` is the load drawn from the bus (motor controller + auxiliaries),
    what the bus current sensor measures; ``pv_current_a`` is what the array (through
    its MPPT) feeds into the bus. The battery supplies the difference.
    """

    t_s: float
    bus_voltage_v: float
    bus_current_a: float
    pv_current_a: float
    pv_voltage_v: float
    aux_power_w: float
    soc: float

    @property
    def battery_current_a(self) -> float:
        """Battery discharge current (negative while the array charges it)."""
        return self.bus_current_a - self.pv_current_a


@dataclass(frozen=True, slots=True)
class MotorState:
    """The hub motor and its controller, as the controller reports them on CAN."""

    t_s: float
    rpm: float
    vehicle_speed_m_s: float
    torque_nm: float
    throttle: float  # 0..1, the driver's pedal
    bus_voltage_v: float  # at the controller's input
    bus_current_a: float  # controller input current (motoring positive)
    phase_current_a: float  # RMS
    motor_temp_c: float
    heatsink_temp_c: float
    dsp_temp_c: float
    odometer_m: float
    bus_ah: float  # charge drawn by the controller since start
    limit_flags: int = 0
    error_flags: int = 0


@dataclass(frozen=True, slots=True)
class EnvironmentState:
    """Weather and tyres, as the light, temperature, wind and pressure sensors see them."""

    t_s: float
    irradiance_w_m2: float
    illuminance_lux: float
    ambient_temp_c: float
    array_temp_c: float
    wind_speed_m_s: float
    tire_pressure_bar: tuple[tuple[str, float], ...] = (
        ("fl", 2.5), ("fr", 2.5), ("rl", 2.5), ("rr", 2.5))


class Plant(Protocol):
    """A source of vehicle truth, sampled by the emulators at any simulation time.

    Each emulator asks only for the part its device observes; all parts at one ``t_s``
    describe the same car.
    """

    def kinematics(self, t_s: float) -> KinematicState:
        """The navigation state at ``t_s`` seconds after the start of the run."""
        ...

    def power(self, t_s: float) -> PowerState:
        """The electrical bus at ``t_s``."""
        ...

    def motor(self, t_s: float) -> MotorState:
        """The motor and controller at ``t_s``."""
        ...

    def environment(self, t_s: float) -> EnvironmentState:
        """Weather and tyres at ``t_s``."""
        ...
