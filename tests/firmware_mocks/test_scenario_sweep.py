"""The sweep's scenario generator: seeded, inside its ranges, valid scenario files."""

from __future__ import annotations

import math
from pathlib import Path

from firmware_mocks.scenario import parse_scenario
from firmware_mocks.scenario_sweep import (
    SweepRanges,
    bus_current_peak_a,
    load_sweep_scenario,
    sweep_scenarios,
    write_sweep,
)


def test_same_seed_same_files_and_every_draw_inside_its_ranges() -> None:
    a = sweep_scenarios(5, 12, 900.0, check_current=False)
    assert a == sweep_scenarios(5, 12, 900.0, check_current=False)
    assert a != sweep_scenarios(6, 12, 900.0, check_current=False)
    r = SweepRanges()
    for name, text in a:
        sc = parse_scenario(text, name=name)
        ve, we, tr, dr = sc.vehicle, sc.weather, sc.track, sc.driver
        assert r.mass_kg[0] <= ve.mass_kg <= r.mass_kg[1]
        assert r.crr[0] <= ve.crr <= r.crr[1]
        assert r.target_speed_kmh[0] <= dr.target_speed_kmh <= r.target_speed_kmh[1]
        assert r.accel_time_s[0] <= dr.accel_time_s <= r.accel_time_s[1]
        assert 0.0 <= we.wind_m_s <= 8.0 and 0.0 <= we.temperature_c <= 40.0
        assert 200.0 <= we.irradiance_w_m2 <= 1000.0
        assert 300.0 <= tr.length_m <= 2000.0
        assert tr.curve_radius_m <= 150.0 and 2 * math.pi * tr.curve_radius_m < tr.length_m
        assert 30.0 <= ve.aux_power_w <= 250.0
        assert all(z.end_m <= tr.length_m for z in tr.shade)
        assert all(c.end_s <= sc.run.duration_s for c in we.cloud)
        assert sc.run.duration_s == 900.0
        # the motor holds the car on the lap's steepest grade (else it never drives)
        grade = tr.undulation_m * 2 * math.pi / tr.length_m
        hold_n = ve.mass_kg * 9.80665 * (ve.crr + grade)
        assert ve.motor_max_torque_nm / ve.wheel_radius_m > 1.1 * hold_n, name
    assert any(parse_scenario(t).weather.cloud for _, t in a)
    assert any(parse_scenario(t).track.shade for _, t in a)


def test_written_files_load_like_demo_scenarios_and_stay_measurable(tmp_path: Path) -> None:
    paths = write_sweep(tmp_path, 18, 2, 300.0)
    assert [p.name for p in paths] == ["sweep-000.toml", "sweep-001.toml"]
    for p in paths:
        sc = load_sweep_scenario(p)
        assert sc.name == p.stem
        # the reference car's 50 A bus sensor can measure every drawn car
        assert bus_current_peak_a(sc, 300.0) < 47.5
