"""Seeded random scenarios for the twin's validation sweep (issue #18, docs/TWIN.md).

Each draw is a CONTRACT scenario file (TOML text) from wide ranges of car, surface, track,
weather and driver — mass 350–900 kg, C_rr 0.005–0.035, 20–70 km/h, 10–30 s to speed,
wind 0–8 m/s, 0–40 °C, 200–1000 W/m², 300–2000 m laps with 25–150 m bends, shade and
cloud events, 30–250 W of auxiliaries — so the twin is judged on cars it was not tuned on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from firmware_mocks.scenario import Scenario, parse_scenario

G = 9.80665
RHO_KG_M3 = 1.2
#: The bus current sensor's range (KXK-36, 0–50 A): a draw whose cruise would need more is
#: redrawn, because the reference car's DAQ could not measure it (the measurement, not the
#: twin, would be wrong there; docs/TWIN.md shows such a car separately).
BUS_CURRENT_MAX_A = 50.0
PACK_V_NOMINAL = 108.0  # the plant's 30 series cells × 3.6 V
CLIMB_MARGIN = 1.15  # rated torque over cruise + the steepest grade's torque
#: Bumped whenever a change of the generator changes the draws of a seed (cached sweeps
#: are then drawn again).
GENERATOR_VERSION = 2


@dataclass(frozen=True, slots=True)
class SweepRanges:
    """The ranges each scenario is drawn from (uniform unless noted)."""

    mass_kg: tuple[float, float] = (350.0, 900.0)
    crr: tuple[float, float] = (0.005, 0.035)
    target_speed_kmh: tuple[float, float] = (20.0, 70.0)
    accel_time_s: tuple[float, float] = (10.0, 30.0)
    wind_m_s: tuple[float, float] = (0.0, 8.0)
    temperature_c: tuple[float, float] = (0.0, 40.0)
    irradiance_w_m2: tuple[float, float] = (200.0, 1000.0)
    track_length_m: tuple[float, float] = (300.0, 2000.0)
    curve_radius_m: tuple[float, float] = (25.0, 150.0)
    aux_power_w: tuple[float, float] = (30.0, 250.0)
    battery_kwh: tuple[float, float] = (3.0, 20.0)
    initial_soc: tuple[float, float] = (0.3, 0.95)
    # cruise torque as a share of the motor's rated torque (near 1: near its rating)
    torque_use: tuple[float, float] = (0.45, 0.95)


def _u(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    return float(rng.uniform(*lo_hi))


def cruise_estimate(mass_kg: float, crr: float, speed_m_s: float, radius_m: float,
                    length_m: float, cda_m2: float, wheel_radius_m: float) -> tuple[float, float]:
    """(wheel torque Nm, drive power W) to cruise: rolling, aero, lap-averaged cornering
    (c_α/F_z = 10 /rad) — a generator's rough figure, not the twin's model."""
    bend_share = 2 * math.pi * radius_m / length_m
    a_lat = speed_m_s**2 / radius_m
    f = (crr * mass_kg * G + 0.5 * RHO_KG_M3 * cda_m2 * speed_m_s**2 + 8.0
         + bend_share * mass_kg * a_lat**2 / (10.0 * G))
    return f * wheel_radius_m, f * speed_m_s


def draw_scenario(rng: np.random.Generator, index: int, duration_s: float = 1800.0,
                  ranges: SweepRanges | None = None) -> dict[str, Any]:
    """One scenario as the tables of a scenario file (``[track]`` ... ``[run]``)."""
    r = ranges or SweepRanges()
    for _ in range(200):
        mass = _u(rng, r.mass_kg)
        crr = _u(rng, r.crr)
        v_kmh = _u(rng, r.target_speed_kmh)
        length = _u(rng, r.track_length_m)
        radius = min(_u(rng, r.curve_radius_m), 0.8 * length / (2 * math.pi))
        cd, area, wheel = 0.16, 1.45, 0.28
        torque, power = cruise_estimate(mass, crr, v_kmh / 3.6, radius, length, cd * area,
                                        wheel)
        aux = _u(rng, r.aux_power_w)
        # the 50 A bus sensor must be able to measure the cruise (motor losses ~15 %)
        if (power / 0.85 + aux) / PACK_V_NOMINAL < 0.85 * BUS_CURRENT_MAX_A:
            break
    use = _u(rng, r.torque_use)
    max_torque = max(60.0, 5.0 * math.ceil(torque / use / 5.0))
    wind = _u(rng, r.wind_m_s)
    duration = float(duration_s)
    shade: list[dict[str, float]] = []
    for _ in range(int(rng.integers(0, 3))):
        start = float(rng.uniform(0.0, 0.8 * length))
        shade.append({"start_m": round(start, 1),
                      "end_m": round(min(length, start + rng.uniform(20.0, 120.0)), 1),
                      "factor": round(float(rng.uniform(0.2, 0.6)), 2)})
    shade.sort(key=lambda z: z["start_m"])
    clouds: list[dict[str, float]] = []
    t = float(rng.uniform(20.0, 200.0))
    while t < duration - 30.0 and len(clouds) < 8:
        end = min(duration, t + float(rng.uniform(30.0, 240.0)))
        clouds.append({"start_s": round(t, 1), "end_s": round(end, 1),
                       "factor": round(float(rng.uniform(0.1, 0.7)), 2)})
        t = end + float(rng.uniform(60.0, 400.0))
    undulation = round(float(rng.uniform(0.0, 0.8)), 2)
    # the motor must also hold the car on the lap's steepest grade, with a margin: a car
    # that stalls at the foot of its first hill never drives (it stood at full torque,
    # drawing copper loss at zero speed, on the first sweep's draw 4)
    climb_nm = (mass * G * undulation * 2 * math.pi / length) * wheel
    max_torque = max(max_torque, 5.0 * math.ceil(CLIMB_MARGIN * (torque + climb_nm) / 5.0))
    return {
        "name": f"sweep-{index:03d}",
        "description": (f"random sweep draw {index}: {mass:.0f} kg, crr {crr:.4f}, "
                        f"{v_kmh:.0f} km/h, {length:.0f} m lap, {radius:.0f} m bends"),
        "track": {"length_m": round(length, 1), "curve_radius_m": round(radius, 1),
                  "undulation_m": undulation, "shade": shade},
        "vehicle": {"mass_kg": round(mass, 1), "crr": round(crr, 5),
                    "aux_power_w": round(aux, 1), "motor_max_torque_nm": max_torque,
                    "battery_kwh": round(_u(rng, r.battery_kwh), 1),
                    "initial_soc": round(_u(rng, r.initial_soc), 3)},
        "weather": {"temperature_c": round(_u(rng, r.temperature_c), 1),
                    "wind_m_s": round(wind, 2),
                    "wind_from_deg": round(float(rng.uniform(0.0, 360.0)), 1),
                    "wind_gust_m_s": round(float(rng.uniform(0.05, 0.3)) * wind, 2),
                    "irradiance_w_m2": round(_u(rng, r.irradiance_w_m2), 1),
                    "irradiance_wander": round(float(rng.uniform(0.01, 0.05)), 3),
                    "cloud": clouds},
        "driver": {"target_speed_kmh": round(v_kmh, 1),
                   "accel_time_s": round(_u(rng, r.accel_time_s), 1),
                   "bend_slowdown": round(float(rng.uniform(0.0, 0.05)), 3),
                   "speed_wander": round(float(rng.uniform(0.01, 0.03)), 3)},
        "run": {"duration_s": duration, "seed": int(rng.integers(1, 2**31))},
    }


def _toml_value(v: Any) -> str:
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    return repr(v)


def scenario_toml(tables: dict[str, Any]) -> str:
    """The TOML text of a scenario given as tables (what :func:`draw_scenario` returns)."""
    lines = [f"# {tables['description']}", f"name = {_toml_value(tables['name'])}",
             f"description = {_toml_value(tables['description'])}"]
    for section in ("track", "vehicle", "weather", "driver", "run", "plant"):
        table = tables.get(section)
        if not table:
            continue
        lines += ["", f"[{section}]"]
        lines += [f"{k} = {_toml_value(v)}" for k, v in table.items()]
    return "\n".join(lines) + "\n"


def bus_current_peak_a(scenario: Scenario, duration_s: float) -> float:
    """The largest 1-s mean of the plant's bus current over the run (its truth)."""
    from firmware_mocks.plant import VehiclePlant

    plant = VehiclePlant(scenario)
    i_bus = plant.series("i_bus", duration_s)
    w = round(plant.step_hz)
    n = len(i_bus) // w
    return float(i_bus[: n * w].reshape(n, w).mean(axis=1).max()) if n else 0.0


def sweep_scenarios(seed: int, count: int, duration_s: float = 1800.0,
                    check_current: bool = True) -> list[tuple[str, str]]:
    """``count`` (name, TOML text) pairs, the same for the same seed; each parses. With
    ``check_current`` a draw whose bus current would exceed 95 % of the 50 A sensor is
    drawn again (the plant simulated once: about a second per draw)."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(count):
        for _ in range(20):
            tables = draw_scenario(rng, k, duration_s)
            text = scenario_toml(tables)
            sc = parse_scenario(text, source=f"{tables['name']}.toml", name=tables["name"])
            if not check_current or bus_current_peak_a(sc, duration_s) < (
                    0.95 * BUS_CURRENT_MAX_A):
                break
        out.append((tables["name"], text))
    return out


def write_sweep(directory: Path, seed: int, count: int, duration_s: float = 1800.0
                ) -> list[Path]:
    """Write the sweep's scenario files into ``directory``; returns their paths."""
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, text in sweep_scenarios(seed, count, duration_s):
        p = directory / f"{name}.toml"
        p.write_text(text, encoding="utf-8")
        paths.append(p)
    return paths


def load_sweep_scenario(path: Path) -> Scenario:
    """A written sweep file, parsed (the same checks as ``sungate demo --scenario``)."""
    return parse_scenario(path.read_text(encoding="utf-8"), source=str(path), name=path.stem)
