"""Record streams for the twin's tests: the plant's own record generator when present,
else a small sampler of :class:`firmware_mocks.plant.VehiclePlant` (same topics and fields),
else a synthetic constant-speed stream."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np

from twin_runtime.config import TwinConfig

Record = tuple[str, int, dict]
LUX_CLIP = 65535.0


def config_for(scenario: object) -> TwinConfig:
    """The twin's config from what the team knows of its car (``Scenario.team_car``)."""
    return TwinConfig(**scenario.team_car())  # type: ignore[attr-defined]


def _sampled(plant: object, duration_s: float, seed: int) -> Iterator[Record]:
    """10 Hz bus/PV/IMU, 5 Hz GPS and motor, 1 Hz environment, with sensor noise."""
    rng = np.random.default_rng(seed)
    t0 = plant.start_utc_ns  # type: ignore[attr-defined]
    n = int(duration_s * 10)
    for k in range(n + 1):
        t_s = k / 10
        t_ns = t0 + k * 100_000_000
        pw = plant.power(t_s)  # type: ignore[attr-defined]
        u = pw.bus_voltage_v * (1 + 1e-3 * rng.standard_normal())
        i = pw.bus_current_a * (1 + 1e-3 * rng.standard_normal())
        yield "/power/bus", t_ns, {"voltage_v": u, "current_a": i, "power_w": u * i}
        ipv = pw.pv_current_a * (1 + 1e-3 * rng.standard_normal())
        yield "/power/pv", t_ns, {"current_a": ipv, "power_w": ipv * u}
        kin = plant.kinematics(t_s)  # type: ignore[attr-defined]
        ax, ay, az = kin.accel_m_s2
        yield "/imu/accel", t_ns, {"x_m_s2": ax + 0.02 * rng.standard_normal(),
                                   "y_m_s2": ay, "z_m_s2": az}
        yield "/imu/gyro", t_ns, {"x_rad_s": 0.0, "y_rad_s": 0.0,
                                  "z_rad_s": kin.gyro_rad_s[2] + 0.002 * rng.standard_normal()}
        yield "/imu/attitude", t_ns, {"roll_deg": kin.roll_deg, "pitch_deg": kin.pitch_deg,
                                      "yaw_deg": kin.yaw_deg}
        if k % 2 == 0:
            yield "/gps/velocity", t_ns, {"speed_m_s": max(0.0, kin.speed_m_s
                                                           + 0.05 * rng.standard_normal()),
                                          "course_deg": kin.course_deg}
            yield "/gps/fix", t_ns, {"latitude": kin.latitude_deg,
                                     "longitude": kin.longitude_deg,
                                     "altitude": kin.altitude_m}
            mo = plant.motor(t_s)  # type: ignore[attr-defined]
            yield "/motor/state", t_ns, {
                "speed_rpm": mo.rpm, "speed_m_s": mo.vehicle_speed_m_s,
                "bus_voltage_v": mo.bus_voltage_v, "bus_current_a": mo.bus_current_a,
                "phase_current_a": mo.phase_current_a, "motor_temp_c": mo.motor_temp_c}
        if k % 10 == 0:
            env = plant.environment(t_s)  # type: ignore[attr-defined]
            lux = min(LUX_CLIP, env.illuminance_lux * (1 + 0.01 * rng.standard_normal()))
            yield "/env/light", t_ns, {"lux": lux, "irradiance_w_m2": lux / 110.0}
            yield "/env/temperature", t_ns, {"celsius": env.ambient_temp_c}
            yield "/env/wind", t_ns, {"speed_m_s": env.wind_speed_m_s}


def scenario_records(name: str, duration_s: float, seed: int = 1
                     ) -> tuple[list[Record], object, object]:
    """(records, plant, scenario) for a built-in scenario; skips if the plant is absent."""
    import pytest

    try:
        from firmware_mocks.plant import VehiclePlant
        from firmware_mocks.scenario import load_scenario
    except ImportError as e:
        pytest.skip(f"vehicle plant not available: {e}")
    scenario = load_scenario(name)
    plant = VehiclePlant(scenario)
    try:
        from firmware_mocks.plant_records import plant_records
    except ImportError:
        return list(_sampled(plant, duration_s, seed)), plant, scenario
    return list(plant_records(plant, duration_s, seed=seed)), plant, scenario


def synthetic_records(duration_s: float, speed_m_s: float = 11.11, bus_power_w: float = 2100.0,
                      pv_power_w: float = 650.0, lux: float = 50000.0,
                      voltage_v: float = 100.0, rate_hz: int = 10) -> Iterator[Record]:
    """A constant-speed straight-line drive, every sensor steady."""
    t0 = 1_700_000_000_000_000_000
    dt_ns = 1_000_000_000 // rate_hz
    for k in range(int(duration_s * rate_hz) + 1):
        t = t0 + k * dt_ns
        yield "/power/bus", t, {"voltage_v": voltage_v, "current_a": bus_power_w / voltage_v,
                                "power_w": bus_power_w}
        yield "/power/pv", t, {"current_a": pv_power_w / voltage_v, "power_w": pv_power_w}
        yield "/gps/velocity", t, {"speed_m_s": speed_m_s, "course_deg": 0.0}
        if k % rate_hz == 0:
            yield "/env/light", t, {"lux": lux, "irradiance_w_m2": lux / 110}
            yield "/env/temperature", t, {"celsius": 22.0}
            yield "/env/wind", t, {"speed_m_s": 0.0}


def run_twin(records: list[Record], config: TwinConfig, model: object = None) -> object:
    """Replay records through a fresh twin and return it."""
    from twin_runtime.twin import Twin

    tw = Twin(config, model)  # type: ignore[arg-type]
    for topic, t_ns, data in records:
        tw.on_record(topic, t_ns, data)
    return tw


__all__ = ["config_for", "math", "run_twin", "scenario_records", "synthetic_records"]
