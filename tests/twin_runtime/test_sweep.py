"""A reduced randomized sweep in-process (issue #18): random cars the twin was not tuned
on, the twin given only the team's figures, judged on the after-5-min energy and SOC.
The full sweep, as demo runs, is ``python bench/bench_sweep.py`` (docs/TWIN.md)."""

from __future__ import annotations

from functools import cache

import pytest

from firmware_mocks.plant import VehiclePlant
from firmware_mocks.plant_records import plant_records
from firmware_mocks.scenario import parse_scenario
from firmware_mocks.scenario_sweep import sweep_scenarios
from twin_runtime.config import TwinConfig
from twin_runtime.twin import Twin

DURATION_S = 1200.0
COUNT = 6


@cache
def _draws() -> list[tuple[str, str]]:
    """Drawn on first use, not at collection (each draw is checked on the plant)."""
    return sweep_scenarios(18, COUNT, DURATION_S)


@pytest.mark.slow  # six simulated 20-minute drives
@pytest.mark.parametrize("index", range(COUNT))
def test_random_car_within_target(index: int) -> None:
    name, text = _draws()[index]
    sc = parse_scenario(text, name=name)
    plant = VehiclePlant(sc)
    tw = Twin(TwinConfig(**sc.team_car()))
    for rec in plant_records(plant, DURATION_S, seed=1):
        tw.on_record(*rec)
    warm, whole, p = tw.energy_after_warmup(), tw.energy(), tw.params()
    assert warm is not None
    soc_err = (tw.state()["soc"] - plant.totals(DURATION_S).soc) * 100
    print(f"\n{name}: {sc.vehicle.mass_kg:.0f} kg crr {sc.vehicle.crr:.4f} "
          f"{sc.driver.target_speed_kmh:.0f} km/h: consumed {warm['consumed_error_pct']:+.2f} % "
          f"after 5 min, solar {whole['solar_error_pct']:+.2f} %, SOC {soc_err:+.2f} points; "
          f"F0 {p['road_load_n']:.0f} N k {p['torque_loss_w_nm2']:.3f} "
          f"c {p['cornering_factor']:.2f}")
    assert abs(warm["consumed_error_pct"]) <= 3.0
    assert abs(whole["solar_error_pct"]) <= 2.0 and abs(warm["solar_error_pct"]) <= 2.0
    assert abs(soc_err) <= 2.0
    assert p["soc_initial_source"] in ("rest_ocv", "loaded_ocv")
    # the learners moved, and say what they skipped
    assert p["learner_accepted"]["road_load"] > 0.5 * DURATION_S
    assert set(p["learner_rejected"]) == {"road_load", "lux", "battery_r", "aux"}
