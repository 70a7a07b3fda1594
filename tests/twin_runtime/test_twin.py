"""The shadow twin: records in, /twin/* out; hot-swap; accuracy on three scenarios."""

from __future__ import annotations

import itertools
import math

import pytest

from tests.twin_runtime.streams import config_for, run_twin, scenario_records, synthetic_records
from twin_runtime.config import TwinConfig
from twin_runtime.model import default_model
from twin_runtime.twin import Twin

ENERGY_FIELDS = {"measured_consumed_kwh", "twin_consumed_kwh", "measured_solar_kwh",
                 "twin_solar_kwh", "consumed_error_pct", "solar_error_pct"}
STATE_FIELDS = {"speed_m_s", "pv_power_w", "motor_power_w", "bus_current_a", "soc",
                "battery_voltage_v"}


def test_publishes_state_energy_params_at_1hz() -> None:
    tw = Twin()
    out = []
    for rec in synthetic_records(30.0):
        out.extend(tw.on_record(*rec))
    states = [r for r in out if r[0] == "/twin/state"]
    energies = [r for r in out if r[0] == "/twin/energy"]
    params = [r for r in out if r[0] == "/twin/params"]
    assert len(states) == len(energies) == 30
    assert all(b[1] - a[1] == 1_000_000_000 for a, b in itertools.pairwise(states))
    assert set(states[-1][2]) == STATE_FIELDS and set(energies[-1][2]) == ENERGY_FIELDS
    assert len(params) == 3  # every 10 s
    p = params[-1][2]
    for key in ("road_load_n", "lux_per_w_m2", "battery_r_ohm", "aux_power_w", "lux_clipped",
                "irradiance_source", "model_id"):
        assert key in p
    assert tw.input_topics >= {"/power/bus", "/power/pv", "/env/light", "/gps/velocity"}


def test_measured_energy_is_eq15_of_the_records() -> None:
    tw = Twin()
    for rec in synthetic_records(600.0, bus_power_w=2100.0, pv_power_w=650.0):
        tw.on_record(*rec)
    e = tw.energy()
    assert e["measured_consumed_kwh"] == pytest.approx(2100 * 600 / 3.6e6, rel=1e-9)
    assert e["measured_solar_kwh"] == pytest.approx(650 * 600 / 3.6e6, rel=1e-9)
    # adapted to a steady drive, the twin's prediction closes on the measurement
    assert abs(e["consumed_error_pct"]) < 2.0
    assert abs(e["solar_error_pct"]) < 2.0


def test_errors_null_until_nontrivial_and_bad_records_ignored() -> None:
    tw = Twin()
    out = tw.on_record("/power/bus", 0, {"voltage_v": 100.0, "current_a": 1.0, "power_w": 100.0})
    assert out == []
    tw.on_record("/gps/velocity", 500_000_000, {"speed_m_s": None, "course_deg": None})
    tw.on_record("/env/light", 600_000_000, {"lux": "bright"})
    tw.on_record("/unknown/topic", 700_000_000, {"x": 1})
    out = tw.on_record("/power/bus", 1_000_000_000, {"voltage_v": 100.0, "current_a": 1.0,
                                                     "power_w": 100.0})
    energy = next(d for t, _, d in out if t == "/twin/energy")
    assert energy["consumed_error_pct"] is None and energy["solar_error_pct"] is None


def test_clipped_lux_is_flagged_and_not_trusted() -> None:
    tw = Twin()
    for rec in synthetic_records(120.0, lux=65535.0, pv_power_w=800.0):
        tw.on_record(*rec)
    p = tw.params()
    assert p["lux_clipped"] is True and p["irradiance_source"] == "pv"
    assert p["lux_updates"] == 0  # the factor never learns from a saturated reading
    assert tw.state()["pv_power_w"] == pytest.approx(800.0, rel=0.02)
    hold = Twin(TwinConfig(clipped_irradiance="hold"))
    for rec in synthetic_records(60.0, lux=65535.0, pv_power_w=800.0):
        hold.on_record(*rec)
    assert hold.params()["irradiance_source"] == "hold"
    assert hold.params()["irradiance_w_m2"] == pytest.approx(65535.0 / 110.0)


def test_swap_model_keeps_state_and_integrals() -> None:
    recs = list(synthetic_records(120.0))
    tw = Twin()
    for rec in recs[: len(recs) // 2]:
        tw.on_record(*rec)
    before = tw.energy()
    soc = tw.state()["soc"]
    tw.swap_model(default_model().with_id("pushed-1"))
    assert tw.energy() == before and tw.state()["soc"] == soc
    for rec in recs[len(recs) // 2:]:
        tw.on_record(*rec)
    assert tw.params()["model_id"] == "pushed-1"
    assert tw.energy()["measured_consumed_kwh"] > before["measured_consumed_kwh"]


def test_long_gap_does_not_spin() -> None:
    tw = Twin()
    tw.on_record("/power/bus", 0, {"voltage_v": 100.0, "current_a": 10.0, "power_w": 1000.0})
    out = tw.on_record("/power/bus", 3600 * 10**9,
                       {"voltage_v": 100.0, "current_a": 10.0, "power_w": 1000.0})
    assert len([r for r in out if r[0] == "/twin/state"]) <= 61


SCENARIOS = [("paper-track-40kmh", 1800.0, 1.5), ("heavy-wide-track", 1200.0, 3.0),
             ("cloudy-windy", 1200.0, 3.0)]


@pytest.mark.slow  # a whole simulated run or many cut points
@pytest.mark.parametrize(("name", "duration_s", "limit_pct"), SCENARIOS)
def test_shadow_accuracy(name: str, duration_s: float, limit_pct: float) -> None:
    """Issue #8 targets: consumed ≤ 1.5 % (paper) / ≤ 3 % (unseen) after 5 min; solar ≤ 2 %."""
    records, plant, scenario = scenario_records(name, duration_s)
    tw = run_twin(records, config_for(scenario))
    e, warm = tw.energy(), tw.energy_after_warmup()
    assert warm is not None
    truth = plant.totals(duration_s)  # type: ignore[attr-defined]
    print(f"\n{name} ({duration_s:.0f} s): consumed measured {e['measured_consumed_kwh']:.4f} "
          f"twin {e['twin_consumed_kwh']:.4f} kWh, error {e['consumed_error_pct']:+.2f} % "
          f"(after 5 min {warm['consumed_error_pct']:+.2f} %); solar measured "
          f"{e['measured_solar_kwh']:.4f} twin {e['twin_solar_kwh']:.4f} kWh, error "
          f"{e['solar_error_pct']:+.2f} % (after 5 min {warm['solar_error_pct']:+.2f} %); "
          f"plant truth {truth.consumed_kwh:.4f}/{truth.solar_kwh:.4f} kWh")
    assert e["measured_consumed_kwh"] == pytest.approx(truth.consumed_kwh, rel=0.01)
    assert abs(warm["consumed_error_pct"]) <= limit_pct
    if name == "paper-track-40kmh":
        assert abs(e["consumed_error_pct"]) <= limit_pct
    assert abs(e["solar_error_pct"]) <= 2.0
    assert abs(warm["solar_error_pct"]) <= 2.0
    p = tw.params()
    assert all(math.isfinite(p[k]) for k in ("road_load_n", "lux_per_w_m2", "battery_r_ohm"))


def test_pack_rescaled_when_first_voltage_is_out_of_range() -> None:
    tw = Twin()
    for rec in synthetic_records(10.0, voltage_v=120.0):
        tw.on_record(*rec)
    assert tw.params()["pack_cells_assumed"] == round(120.0 / 3.95)
    assert 0.5 < tw.state()["soc"] < 0.95
    ok = Twin()
    for rec in synthetic_records(10.0, voltage_v=100.0):
        ok.on_record(*rec)
    assert ok.params()["pack_cells_assumed"] is None


@pytest.mark.slow  # a whole simulated run or many cut points
def test_gaps_in_the_accelerometer_stream_fall_back_to_the_speed_derivative() -> None:
    """An interval without an IMU sample takes dv/dt, not the last acceleration held over
    (which is a guess: a sped-up demo's WIT stream arrives in bunches with gaps of up to
    2.6 s, and holding took the 850 kg car's twin from +2.9 % to +13.7 %)."""
    records, _, scenario = scenario_records("heavy-wide-track", 900.0)
    t0 = records[0][1]
    gappy = [r for r in records
             if not (r[0] == "/imu/accel" and ((r[1] - t0) / 1e9) % 7.0 < 2.0)]
    cfg = config_for(scenario)
    full = run_twin(records, cfg).energy()["consumed_error_pct"]
    holed = run_twin(gappy, cfg).energy()["consumed_error_pct"]
    assert abs(holed - full) < 1.0, (full, holed)  # held accel: 1.4 points off


def test_params_count_what_each_learner_took_and_why_it_skipped_the_rest() -> None:
    tw = Twin(TwinConfig(learner_stale_s=30.0))
    for rec in synthetic_records(90.0, lux=65535.0):  # a saturated light sensor all along
        tw.on_record(*rec)
    p = tw.params()
    assert p["learner_accepted"]["road_load"] > 80  # steady cruise: the road load learns
    assert p["learner_accepted"]["lux"] == 0
    assert p["learner_rejected"]["lux"] == {"clipped": p["learner_rejected"]["lux"]["clipped"]}
    assert p["learner_rejected"]["lux"]["clipped"] > 80
    # no update for more than learner_stale_s of driving: a warning naming the reason
    assert any(w.startswith("lux: no update") and "clipped" in w for w in p["learner_warnings"])
    assert not any(w.startswith("road_load") for w in p["learner_warnings"])


def test_soc_from_the_pack_the_car_file_describes() -> None:
    """A 30-cell pack of 18650PF cells at 40 % SOC: the twin starts near 0.40 from the
    voltage, not at 0.9 from a 96 V guess (issue #18), and says how it got there."""
    from twin_runtime.battery import EcmParams

    pack = EcmParams.for_cells(30, 29.0, "ncr18650pf")
    v = pack.ocv(0.40) - 12.0 * 0.08
    cfg = TwinConfig(battery_kwh=3.0, battery_series_cells=30, battery_capacity_ah=29.0,
                     battery_cell="ncr18650pf")
    tw = Twin(cfg)
    # a current that never varies cannot tell R from E0: the start window runs to its
    # 60 s limit and then takes R from its priors
    for rec in synthetic_records(70.0, voltage_v=v, bus_power_w=12.0 * v + 650.0):
        tw.on_record(*rec)
    p = tw.params()
    assert p["battery_capacity_ah"] == 29.0
    assert p["soc_initial_source"] in ("rest_ocv", "loaded_ocv")
    assert p["soc_initial"] == pytest.approx(0.40, abs=0.03)
    assert tw.state()["soc"] == pytest.approx(0.40 - 12.0 * 70 / 3600 / 29.0, abs=0.03)
    # without the build the pack is a generic 96 V guess that reads 108 V as nearly full:
    # the 0.89 against a true 0.48
    guessed = Twin(TwinConfig(battery_kwh=3.0))
    for rec in synthetic_records(10.0, voltage_v=v):
        guessed.on_record(*rec)
    assert guessed.state()["soc"] > 0.8


def test_a_car_cruising_near_its_rated_torque_still_learns() -> None:
    """Issue #18: the old gate skipped every interval above 90 % of the rated torque, so a
    heavy car on a rough surface cruising there left its road load at the seed (13 updates
    in 30 min). Only a full-torque *ramp* is skipped now."""
    cfg = TwinConfig(motor_max_torque_nm=80.0)
    # 11.1 m/s on 0.28 m wheels at ~76 Nm: ~3.0 kW at the wheel, ~3.5 kW on the bus
    tw = run_twin(list(synthetic_records(120.0, bus_power_w=3500.0)), cfg)
    p = tw.params()
    assert p["learner_accepted"]["road_load"] > 100
    assert "torque_limit_ramp" not in p["learner_rejected"]["road_load"]
    seed_n = cfg.crr * cfg.mass_kg * 9.80665
    assert p["road_load_n"] > seed_n + 50.0  # it moved to explain the measured power
