"""A simple built-in trajectory: constant speed laps of an athletic-track oval.

Two straights joined by two semicircles, mapped to latitude/longitude on a local tangent
plane around an origin. :class:`OvalTrack` is also the geometry of the vehicle plant
(:mod:`firmware_mocks.plant`); :class:`TrackTrajectory` stays as a simple, closed-form
:class:`~firmware_mocks.plant_interface.Plant` for emulator unit tests that want
constant values.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware_mocks.plant_interface import (
    EnvironmentState,
    KinematicState,
    MotorState,
    PowerState,
)

G = 9.80665
EARTH_RADIUS_M = 6_378_137.0


@dataclass(frozen=True, slots=True)
class OvalTrack:
    """Oval of ``length_m`` with bends of ``curve_radius_m``; straights along north."""

    length_m: float = 400.0
    curve_radius_m: float = 36.5
    origin_lat: float = 45.7500
    origin_lon: float = 126.6300

    @property
    def straight_m(self) -> float:
        """Length of one straight."""
        return (self.length_m - 2 * math.pi * self.curve_radius_m) / 2

    def pose(self, s_m: float) -> tuple[float, float, float, float]:
        """(east_m, north_m, heading_deg, curvature_1_m) at path distance ``s_m``.

        Counter-clockwise laps starting at the south end of the east straight.
        """
        r, ls = self.curve_radius_m, self.straight_m
        s = s_m % self.length_m
        arc = math.pi * r
        if s < ls:  # east straight, heading north
            return r, s - ls / 2, 0.0, 0.0
        s -= ls
        if s < arc:  # north bend, turning left
            a = s / r
            return r * math.cos(a), ls / 2 + r * math.sin(a), (-math.degrees(a)) % 360, 1 / r
        s -= arc
        if s < ls:  # west straight, heading south
            return -r, ls / 2 - s, 180.0, 0.0
        s -= ls
        a = s / r  # south bend
        return -r * math.cos(a), -ls / 2 - r * math.sin(a), (180 - math.degrees(a)) % 360, 1 / r

    def to_lat_lon(self, east_m: float, north_m: float) -> tuple[float, float]:
        """Local tangent plane → geodetic degrees (spherical, fine over a few km)."""
        lat = self.origin_lat + math.degrees(north_m / EARTH_RADIUS_M)
        lon = self.origin_lon + math.degrees(
            east_m / (EARTH_RADIUS_M * math.cos(math.radians(self.origin_lat)))
        )
        return lat, lon


@dataclass(frozen=True, slots=True)
class TrackTrajectory:
    """Constant-speed laps after a linear ramp up; a stand-in plant for the emulators."""

    track: OvalTrack = OvalTrack()
    speed_m_s: float = 40 / 3.6
    accel_time_s: float = 10.0
    start_utc_ns: int = 1_700_000_000_000_000_000
    altitude_m: float = 150.0
    temperature_c: float = 22.0
    # A rough stand-in for the vehicle plant's powertrain (the plant issue replaces it):
    # the paper's 600 kg test load, its 5 m² array and a 96 V bus.
    mass_kg: float = 600.0
    crr: float = 0.02
    cda_m2: float = 0.25
    wheel_radius_m: float = 0.28
    motor_efficiency: float = 0.88
    aux_power_w: float = 60.0
    bus_voltage_v: float = 96.0
    irradiance_w_m2: float = 800.0
    pv_area_m2: float = 5.0
    pv_efficiency: float = 0.163
    lux_per_w_m2: float = 120.0

    def distance_m(self, t_s: float) -> float:
        """Distance driven at ``t_s`` (ramp then cruise)."""
        if t_s <= 0:
            return 0.0
        ta = self.accel_time_s
        if t_s < ta:
            return 0.5 * self.speed_m_s / ta * t_s * t_s
        return 0.5 * self.speed_m_s * ta + self.speed_m_s * (t_s - ta)

    def speed_at(self, t_s: float) -> float:
        """Speed at ``t_s``."""
        if t_s <= 0:
            return 0.0
        return self.speed_m_s * min(1.0, t_s / self.accel_time_s)

    def kinematics(self, t_s: float) -> KinematicState:
        """The navigation state at ``t_s``."""
        v = self.speed_at(t_s)
        east, north, heading, kappa = self.track.pose(self.distance_m(t_s))
        lat, lon = self.track.to_lat_lon(east, north)
        along = self.speed_m_s / self.accel_time_s if 0 < t_s < self.accel_time_s else 0.0
        lateral = v * v * kappa  # left turn: centripetal towards +y
        yaw_rate = v * kappa  # rad/s, counter-clockwise positive about +z
        pressure = 101_325.0 * (1 - 2.25577e-5 * self.altitude_m) ** 5.25588
        return KinematicState(
            t_s=t_s,
            utc_ns=self.start_utc_ns + int(t_s * 1e9),
            latitude_deg=lat,
            longitude_deg=lon,
            altitude_m=self.altitude_m,
            speed_m_s=v,
            course_deg=heading,
            accel_m_s2=(along, lateral, G),
            gyro_rad_s=(0.0, 0.0, yaw_rate),
            roll_deg=0.0,
            pitch_deg=0.0,
            yaw_deg=((-heading + 180) % 360) - 180,  # IMU yaw: CCW-positive from north
            pressure_pa=pressure,
            temperature_c=self.temperature_c,
        )

    # -- powertrain stand-in ---------------------------------------------------------------
    def _tractive(self, t_s: float) -> tuple[float, float, float]:
        """(speed m/s, tractive force N, mechanical power W) at ``t_s``."""
        v = self.speed_at(t_s)
        accel = self.speed_m_s / self.accel_time_s if 0 < t_s < self.accel_time_s else 0.0
        force = self.mass_kg * (accel + self.crr * G) + 0.5 * 1.2 * self.cda_m2 * v * v
        if v == 0:
            force = 0.0
        return v, force, force * v

    def power(self, t_s: float) -> PowerState:
        """Bus voltage sags with the load; the array feeds a steady share."""
        _, _, p_mech = self._tractive(t_s)
        p_load = p_mech / self.motor_efficiency + self.aux_power_w
        p_pv = self.irradiance_w_m2 * self.pv_area_m2 * self.pv_efficiency
        v_bus = self.bus_voltage_v - 0.05 * (p_load - p_pv) / self.bus_voltage_v
        return PowerState(t_s=t_s, bus_voltage_v=v_bus, bus_current_a=p_load / v_bus,
                          pv_current_a=p_pv / v_bus, pv_voltage_v=v_bus,
                          aux_power_w=self.aux_power_w, soc=0.9)

    def motor(self, t_s: float) -> MotorState:
        """Hub motor: rpm from speed, torque from the tractive force."""
        v, force, p_mech = self._tractive(t_s)
        pw = self.power(t_s)
        i_mc = (p_mech / self.motor_efficiency) / pw.bus_voltage_v
        torque = force * self.wheel_radius_m
        return MotorState(
            t_s=t_s, rpm=v / (2 * math.pi * self.wheel_radius_m) * 60, vehicle_speed_m_s=v,
            torque_nm=torque, throttle=min(1.0, torque / 80.0), bus_voltage_v=pw.bus_voltage_v,
            bus_current_a=i_mc, phase_current_a=torque / 0.9, motor_temp_c=40.0,
            heatsink_temp_c=30.0, dsp_temp_c=35.0, odometer_m=self.distance_m(t_s),
            bus_ah=i_mc * t_s / 3600)

    def environment(self, t_s: float) -> EnvironmentState:
        """Steady sun, calm air."""
        return EnvironmentState(t_s=t_s, irradiance_w_m2=self.irradiance_w_m2,
                                illuminance_lux=self.irradiance_w_m2 * self.lux_per_w_m2,
                                ambient_temp_c=self.temperature_c,
                                array_temp_c=self.temperature_c + 20.0, wind_speed_m_s=0.3)
