"""The vehicle plant: physics balances, conservation, determinism, and the paper's run."""

from __future__ import annotations

import math
import threading
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_mocks.plant import G, VehiclePlant, cloud_factor
from firmware_mocks.plant_interface import Plant
from firmware_mocks.scenario import CloudEvent, Scenario, load_scenario, parse_scenario

PAPER_CONSUMED_KWH = 1.063
PAPER_SOLAR_KWH = 0.325


@pytest.fixture(scope="module")
def paper() -> VehiclePlant:
    """The built-in paper scenario, run once for the whole module."""
    plant = VehiclePlant(load_scenario("paper-track-40kmh"))
    plant.run()
    return plant


def _steady(text: str = "") -> Scenario:
    """Calm, no driver wander, no clouds, flat: for balances checked by hand."""
    return parse_scenario(
        "[track]\nundulation_m = 0.0\n"
        "[weather]\nwind_m_s = 0.0\nwind_gust_m_s = 0.0\nirradiance_wander = 0.0\n"
        "[driver]\nspeed_wander = 0.0\nbend_slowdown = 0.0\n[run]\nduration_s = 300\n" + text)


def test_the_plant_is_a_plant() -> None:
    plant: Plant = VehiclePlant(Scenario())
    assert plant.kinematics(1.0).t_s == 1.0


def test_paper_run_reproduces_the_measured_energy(paper: VehiclePlant) -> None:
    t = paper.totals(1800.0)
    assert t.consumed_kwh == pytest.approx(PAPER_CONSUMED_KWH, rel=0.03)
    assert t.solar_kwh == pytest.approx(PAPER_SOLAR_KWH, rel=0.03)
    # The built-in's seed is a typical draw, so the match is far inside ±3 %.
    assert t.consumed_kwh == pytest.approx(PAPER_CONSUMED_KWH, rel=0.01)
    assert t.solar_kwh == pytest.approx(PAPER_SOLAR_KWH, rel=0.01)
    assert 45 < t.laps < 51  # ~20 km at a little under 40 km/h
    # the paper's energies imply a 3.7 % net swing: (1.063 − 0.325) kWh of 20 kWh
    assert 0.02 < 0.85 - t.soc < 0.05


@pytest.mark.slow  # a whole simulated run or many cut points
@pytest.mark.parametrize("seed", [5, 9])
def test_paper_energy_does_not_hinge_on_the_seed(seed: int) -> None:
    s = load_scenario("paper-track-40kmh")
    t = VehiclePlant(replace(s, run=replace(s.run, seed=seed))).run()
    assert t.consumed_kwh == pytest.approx(PAPER_CONSUMED_KWH, rel=0.03)
    assert t.solar_kwh == pytest.approx(PAPER_SOLAR_KWH, rel=0.03)


def test_speed_holds_40_kmh_with_a_few_percent_of_wander(paper: VehiclePlant) -> None:
    v = paper.series("v")[int(120 * paper.step_hz):] * 3.6
    assert 38.0 < v.mean() < 40.5
    assert 0.01 < v.std() / v.mean() < 0.06  # paper's Fig. 13
    kappa = paper.series("kappa")[int(120 * paper.step_hz):]
    assert v[kappa > 0].mean() < v[kappa == 0].mean()  # slower in the bends


def test_force_balance_at_constant_speed() -> None:
    s = _steady()
    p = VehiclePlant(s)
    p.run()
    ve, pl = s.vehicle, s.plant
    k = np.arange(int(150 * p.step_hz), int(300 * p.step_hz))
    v, a, tq, kappa = (p.series(n)[k] for n in ("v", "a", "torque", "kappa"))
    f_aero = 0.5 * p.rho * ve.cd * ve.frontal_area_m2 * v * v
    f_roll = ve.crr * ve.mass_kg * G
    f_stray = pl.stray_force_n + pl.stray_force_n_per_m_s * v
    f_corner = ve.mass_kg * (v * v * kappa) ** 2 / (pl.cornering_stiffness_per_rad * G)
    f_res = f_aero + f_roll + f_stray + f_corner
    f_trac = tq / ve.wheel_radius_m - pl.rotating_mass_factor * ve.mass_kg * a
    np.testing.assert_allclose(f_trac, f_res, rtol=1e-9)  # Newton, step by step
    # Over whole laps at a held 40 km/h the speed returns, so wheel force = resistance.
    assert np.mean(v) == pytest.approx(40 / 3.6, rel=0.01)
    assert np.mean(tq / ve.wheel_radius_m) == pytest.approx(np.mean(f_res), rel=0.01)
    straight = kappa == 0
    # On a straight at 40 km/h: ~17 N aero + 94 N rolling + 9 N stray, no cornering.
    assert np.mean(f_res[straight]) == pytest.approx(
        17.2 + 0.016 * 600 * G + 6 + 0.3 * 11.1, rel=0.03)
    assert np.mean(f_corner[~straight]) == pytest.approx(
        600 * (11.11 ** 2 / 36.8) ** 2 / (10 * G), rel=0.05)  # docs/PLANT.md §2.2: ~70 N
    assert np.all(f_corner[straight] == 0)


def test_bus_and_battery_energy_are_conserved(paper: VehiclePlant) -> None:
    dt = paper.dt
    n = int(1800 * paper.step_hz)
    v_bus = paper.series("v_bus")[:n]
    consumed = float(np.sum(v_bus * paper.series("i_bus")[:n]) * dt) / 3.6e6
    solar = float(np.sum(v_bus * paper.series("i_pv")[:n]) * dt) / 3.6e6
    battery = float(np.sum(v_bus * paper.series("i_batt")[:n]) * dt) / 3.6e6
    t = paper.totals(1800.0)
    assert consumed == pytest.approx(t.consumed_kwh, rel=1e-9)
    assert solar == pytest.approx(t.solar_kwh, rel=1e-9)
    assert battery + solar == pytest.approx(consumed, rel=1e-9)
    assert t.battery_kwh + t.solar_kwh == pytest.approx(t.consumed_kwh, rel=1e-12)
    assert t.motor_controller_kwh + t.aux_kwh == pytest.approx(t.consumed_kwh, rel=1e-9)
    # The chemical store: ∫OCV dQ from the SOC swing = terminal energy + internal losses.
    chem = paper.pack.chemical_energy_j(0.85, t.soc) / 3.6e6
    assert chem == pytest.approx(t.battery_chemical_kwh, rel=2e-3)
    assert t.battery_chemical_kwh == pytest.approx(t.battery_kwh + t.battery_loss_kwh,
                                                   rel=1e-9)
    assert 0 < t.battery_loss_kwh < 0.02 * t.battery_kwh
    # Each bus sample: battery current is load minus array.
    pw = paper.power(900.0)
    assert pw.battery_current_a == pytest.approx(
        float(paper.series("i_batt")[int(900 * paper.step_hz)]), rel=1e-9)


def test_bus_stays_inside_the_sensor_ranges(paper: VehiclePlant) -> None:
    v_bus, i_bus = paper.series("v_bus"), paper.series("i_bus")
    assert v_bus.min() > 90 and v_bus.max() < 150  # KSD-4U 0–150 V
    assert i_bus.min() > 0 and i_bus.max() < 50  # KXK-36 0–50 A
    lux = paper.series("irr") * paper.scenario.plant.lux_per_w_m2
    assert (lux > 65_535).mean() > 0.1  # the light sensor saturates in sun (A.10)
    assert 8_000 < lux[lux > 0].min() < 12_000 and 95_000 < lux.max() < 105_000


def test_motor_follows_the_throttle_law(paper: VehiclePlant) -> None:
    beta, tq = paper.series("beta"), paper.series("torque")
    on = beta >= 0.02
    np.testing.assert_allclose(tq[on], 80 * beta[on])
    assert np.all(tq[~on] == 0) and np.all(tq <= 80) and np.all(beta <= 1)
    m = paper.motor(600.0)
    assert m.rpm == pytest.approx(m.vehicle_speed_m_s / (2 * math.pi * 0.28) * 60)
    assert m.torque_nm == pytest.approx(80 * m.throttle, rel=1e-9)
    assert m.bus_current_a < paper.power(600.0).bus_current_a  # aux rides on the bus too
    assert 20 < m.motor_temp_c < 120


def test_torque_limit_bounds_a_hurried_start() -> None:
    p = VehiclePlant(parse_scenario("[driver]\naccel_time_s = 1\n[run]\nduration_s = 30\n"))
    p.run()
    tq = p.series("torque")[: int(20 * p.step_hz)]
    assert tq.max() == pytest.approx(80.0)
    v = p.series("v")
    assert v[int(10 * p.step_hz)] < 40 / 3.6  # 80 Nm cannot reach 40 km/h in 10 s


def test_same_seed_same_run_whatever_the_query_order() -> None:
    s = parse_scenario("[run]\nduration_s = 60\nseed = 4\n")
    a, b = VehiclePlant(s), VehiclePlant(s)
    a.run()
    rng = np.random.default_rng(0)
    for t in rng.uniform(0, 70, 200):
        assert b.power(float(t)) == a.power(float(t))
        assert b.kinematics(float(t)) == a.kinematics(float(t))
    c = VehiclePlant(replace(s, run=replace(s.run, seed=5)))
    assert c.power(50.0) != a.power(50.0)


def test_threads_see_one_consistent_story() -> None:
    s = parse_scenario("[run]\nduration_s = 30\n")
    ref = VehiclePlant(s)
    ref.run(40)
    shared = VehiclePlant(s)
    bad: list[float] = []

    def reader(offset: float) -> None:
        for k in range(400):
            t = offset + k * 0.1
            if shared.motor(t) != ref.motor(t) or shared.environment(t) != ref.environment(t):
                bad.append(t)

    threads = [threading.Thread(target=reader, args=(x,)) for x in (0.0, 0.03, 0.07)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert not bad


def test_past_and_beyond_the_run() -> None:
    p = VehiclePlant(parse_scenario("[run]\nduration_s = 10\n"))
    late = p.kinematics(100.0)  # keeps cruising after run.duration_s
    assert late.speed_m_s > 10
    assert p.kinematics(-1.0).speed_m_s == 0.0
    assert p.kinematics(2.0) == p.kinematics(2.0)
    assert p.totals(100.0).distance_m > p.totals(10.0).distance_m > 0


def test_shade_dips_once_per_lap_on_the_bend() -> None:
    p = VehiclePlant(_steady())
    p.run(300)
    s, irr, i_pv = p.series("s"), p.series("irr"), p.series("i_pv")
    shaded = irr < 0.5 * irr.max()
    starts = np.flatnonzero(shaded[1:] & ~shaded[:-1]) + 1
    laps = s[-1] / 400
    assert abs(len(starts) - int(laps)) <= 1
    at = np.mod(s[starts], 400.0)
    assert np.all((at > 149) & (at < 160))  # shade [150, 190] m, 2 m penumbra
    assert np.all(p.track.curvature[p.track.index(s[starts])] > 0)  # in a bend
    assert i_pv[shaded].mean() < 0.4 * i_pv[~shaded].mean()


def test_clouds_dim_the_sun_and_fade_the_shade() -> None:
    s = _steady("")
    s = replace(s, weather=replace(s.weather, cloud=(CloudEvent(100.0, 200.0, 0.2),)))
    p = VehiclePlant(s)
    p.run(300)
    k = int(150 * p.step_hz)
    in_open = p.track.shade[p.track.index(p.series("s"))] == 1.0
    irr = p.series("irr")
    assert irr[k:k + 500][in_open[k:k + 500]].mean() == pytest.approx(0.2 * 890, rel=0.01)
    assert irr[int(250 * p.step_hz)] == pytest.approx(890, rel=0.01) or not in_open[
        int(250 * p.step_hz)]
    f = cloud_factor(np.array([0.0, 100.0, 102.5, 150.0, 200.0]), s.weather.cloud)
    np.testing.assert_allclose(f, [1.0, 1.0, 0.6, 0.2, 1.0])


def test_kinematics_agree_with_the_track(paper: VehiclePlant) -> None:
    k = paper.kinematics(700.0)
    m = paper.motor(700.0)
    e = paper.environment(700.0)
    assert k.speed_m_s == m.vehicle_speed_m_s
    kappa = float(paper.series("kappa")[int(700 * paper.step_hz)])
    assert k.gyro_rad_s[2] == pytest.approx(k.speed_m_s * kappa)
    assert k.accel_m_s2[1] == pytest.approx(k.speed_m_s ** 2 * kappa)
    assert abs(k.pitch_deg) < 0.3 and abs(k.accel_m_s2[2] - G) < 0.01
    assert e.illuminance_lux == pytest.approx(e.irradiance_w_m2 * 107)
    # Positions lie within the oval's bounding box around the origin (lat/lon).
    lats, lons = [], []
    for t in np.arange(600.0, 640.0, 0.5):
        kk = paper.kinematics(float(t))
        lats.append(kk.latitude_deg)
        lons.append(kk.longitude_deg)
    north = (np.array(lats) - 45.75) * math.pi / 180 * 6_378_137.0
    east = (np.array(lons) - 126.63) * math.pi / 180 * 6_378_137.0 * math.cos(
        math.radians(45.75))
    assert np.all(np.abs(east) <= 36.8 + 0.01)
    assert np.all(np.abs(north) <= (400 - 2 * math.pi * 36.8) / 2 + 36.8 + 0.01)


@pytest.mark.slow  # a whole simulated run or many cut points
def test_other_scenarios_differ_plausibly(paper: VehiclePlant) -> None:
    base = paper.totals(1800.0)
    heavy = VehiclePlant(load_scenario("heavy-wide-track")).run()
    windy = VehiclePlant(load_scenario("cloudy-windy")).run()
    assert heavy.mean_speed_m_s > base.mean_speed_m_s * 1.25
    assert heavy.consumed_kwh > base.consumed_kwh * 1.1
    assert heavy.solar_kwh > base.solar_kwh * 1.3  # clearer sky
    assert windy.solar_kwh < base.solar_kwh * 0.85  # broken cloud
    assert windy.mean_speed_m_s < base.mean_speed_m_s
    for t in (heavy, windy):
        assert t.battery_kwh + t.solar_kwh == pytest.approx(t.consumed_kwh, rel=1e-12)


@settings(max_examples=15, deadline=None)
@given(st.floats(300, 900), st.floats(0.004, 0.025), st.floats(20, 60), st.floats(0, 1100),
       st.integers(0, 10**6))
def test_any_car_balances_its_energy(mass: float, crr: float, kmh: float, irr: float,
                                     seed: int) -> None:
    s = parse_scenario(f"[vehicle]\nmass_kg = {mass}\ncrr = {crr}\n"
                       f"[weather]\nirradiance_w_m2 = {irr}\n"
                       f"[driver]\ntarget_speed_kmh = {kmh}\naccel_time_s = 20\n"
                       f"[run]\nduration_s = 40\nseed = {seed}\n")
    p = VehiclePlant(s)
    t = p.run()
    assert t.battery_kwh + t.solar_kwh == pytest.approx(t.consumed_kwh, rel=1e-9)
    chem = p.pack.chemical_energy_j(s.vehicle.initial_soc, t.soc) / 3.6e6
    assert chem == pytest.approx(t.battery_chemical_kwh, rel=5e-3, abs=1e-6)
    assert t.battery_loss_kwh >= 0
    wheel = float(np.sum(p.series("torque", 40.0)[:-1] * p.series("v", 40.0)[:-1]) * p.dt
                  ) / s.vehicle.wheel_radius_m / 3.6e6
    assert 0 < wheel < t.motor_controller_kwh  # the drive loses energy, never makes it


def test_history_is_bounded_for_endless_runs() -> None:
    s = parse_scenario("[run]\nduration_s = 30\n")
    full, short = VehiclePlant(s), VehiclePlant(s, history_s=60)
    full.run(400)
    for t in np.arange(0.0, 400.0, 0.5):  # an emulator's mostly increasing queries
        assert short.power(float(t)) == full.power(float(t))
    assert short.kinematics(390.0) == full.kinematics(390.0)
    assert short.totals(399.0) == full.totals(399.0)
    assert len(short.series("v")) <= 62 * short.step_hz + short.chunk  # kept: ~60 s
    # Older than the kept past: the oldest kept step.
    assert short.motor(10.0).odometer_m == short.motor(0.0).odometer_m > 0
