"""Road load (A.5) and cornering (C.2) against hand-computed cases."""

from __future__ import annotations

import math

import pytest

from twin_runtime.load import (
    G_M_S2,
    RoadLoadParams,
    aero_force_n,
    aero_force_oval_n,
    cornering_force_n,
    curvature_from_points,
    grade_force_n,
    grade_from_altitude,
    road_load,
    rolling_force_n,
)

V40 = 40 / 3.6


def test_aero_b1_value() -> None:
    """B.1: ½·1.2·0.232·11.11² = 17.2 N."""
    assert aero_force_n(V40, 0.0, 0.232) == pytest.approx(17.18, abs=0.01)
    assert aero_force_n(V40, 2.0, 0.232) == pytest.approx(0.5 * 1.2 * 0.232 * (V40 + 2) ** 2)
    assert aero_force_n(1.0, -3.0, 0.232) < 0  # a strong tailwind pushes
    # any wind direction over a lap: v² + w²/2
    assert aero_force_oval_n(V40, 4.0, 0.232) == pytest.approx(
        0.5 * 1.2 * 0.232 * (V40**2 + 8.0))


def test_rolling_grade_and_cornering() -> None:
    assert rolling_force_n(600, 0.025) == pytest.approx(0.025 * 600 * G_M_S2)
    th = math.atan(0.01)
    assert rolling_force_n(600, 0.025, th) == pytest.approx(0.025 * 600 * G_M_S2 * math.cos(th))
    assert grade_force_n(600, th) == pytest.approx(600 * G_M_S2 * math.sin(th))
    # C.2: 40 km/h on R = 36.8 m, a_lat = 3.35 m/s², F = m·a²/(10·g) ≈ 69 N
    f = cornering_force_n(600, V40, V40 / 36.8, 10.0)
    a_lat = V40 * V40 / 36.8
    assert a_lat == pytest.approx(3.354, abs=0.001)
    assert f == pytest.approx(600 * 3.354**2 / (10 * G_M_S2), rel=1e-3)
    assert f == pytest.approx(68.8, abs=0.3)


def test_curvature_and_grade_from_gps() -> None:
    r = 50.0
    pts = [(r * math.cos(a), r * math.sin(a)) for a in (0.0, 0.3, 0.7)]
    assert curvature_from_points(*pts) == pytest.approx(1 / r)
    assert curvature_from_points((0, 0), (1, 0), (2, 0)) == 0.0
    assert grade_from_altitude(1.0, 100.0) == pytest.approx(math.atan(0.01))
    assert grade_from_altitude(1.0, 0.0) == 0.0


def test_breakdown_sums_terms() -> None:
    p = RoadLoadParams(mass_kg=600, cda_m2=0.232, crr=0.02, rotating_mass_factor=1.05,
                       stray_n=5.0)
    b = road_load(p, V40, accel_m_s2=0.1, grade_rad=0.0, wind_m_s=0.0,
                  yaw_rate_rad_s=V40 / 36.8)
    assert b.accel_n == pytest.approx(1.05 * 600 * 0.1)
    assert b.total_n == pytest.approx(b.aero_n + b.roll_n + b.grade_n + b.accel_n + 5.0
                                      + b.corner_n)
    still = road_load(p, 0.0)
    assert still.total_n == 0.0  # a car at rest on the flat needs no force
