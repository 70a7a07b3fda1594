"""Records straight from the plant: catalogue fields, order, rates, sensor clipping."""

from __future__ import annotations

import json
from collections import Counter

import pytest

from firmware_mocks.plant import VehiclePlant
from firmware_mocks.plant_records import DEFAULT_RATES_HZ, plant_records
from firmware_mocks.scenario import load_scenario, parse_scenario
from gateway.core.topics import lookup


@pytest.fixture(scope="module")
def records() -> list[tuple[str, int, dict]]:
    """Two simulated minutes of the paper's run."""
    plant = VehiclePlant(load_scenario("paper-track-40kmh"), start_utc_ns=10**18)
    return list(plant_records(plant, 120.0, seed=2))


def test_every_topic_has_its_catalogue_fields(records: list[tuple[str, int, dict]]) -> None:
    seen = Counter(r[0] for r in records)
    assert set(seen) == set(DEFAULT_RATES_HZ)
    for topic, rate in DEFAULT_RATES_HZ.items():
        assert seen[topic] == int(120 * rate)
    for topic, _t, data in records[:2000]:
        assert lookup(topic).missing_fields(data) == [], topic
        json.dumps(data)  # plain JSON values


def test_time_order_and_stamps(records: list[tuple[str, int, dict]]) -> None:
    stamps = [r[1] for r in records]
    assert stamps == sorted(stamps)
    assert stamps[0] == 10**18 and stamps[-1] < 10**18 + 120 * 10**9
    bus = [s for t, s, _d in records if t == "/power/bus"]
    assert bus[0] == 10**18 + 45_000_000  # the centre of the first 0.1-s window
    fix = next(d for t, _s, d in records if t == "/gps/fix")
    assert fix["frame_id"] == "gps" and len(fix["position_covariance"]) == 9


def test_sensors_clip_like_the_hardware(records: list[tuple[str, int, dict]]) -> None:
    light = [d for t, _s, d in records if t == "/env/light"]
    assert max(d["lux"] for d in light) == 65_535.0  # saturated in the sun
    for d in light:
        assert d["irradiance_w_m2"] == pytest.approx(d["lux"] / 120)
        assert (d["lux"] == 65_535.0) <= (d["out_of_range"] == ["lux", "irradiance_w_m2"])
    assert any(d["out_of_range"] == [] for d in light)  # in the shade and under cloud
    for t, _s, d in records:
        if t in ("/power/bus", "/power/pv"):
            assert 0.0 <= d["current_a"] <= 50.0
    bus = [d for t, _s, d in records if t == "/power/bus"]
    # Power is U·I per step, then averaged (as the DAQ driver does): ≈ mean U × mean I.
    assert all(d["power_w"] == pytest.approx(d["voltage_v"] * d["current_a"], rel=0.01,
                                             abs=1.0) for d in bus)
    assert all(d["out_of_range"] == [] for d in bus)


def test_records_integrate_to_the_plant_totals() -> None:
    plant = VehiclePlant(parse_scenario("[run]\nduration_s = 300\n"))
    rates = {"/power/bus": 10.0, "/power/pv": 10.0}
    recs = list(plant_records(plant, 300.0, rates=rates))
    consumed = sum(d["power_w"] for t, _s, d in recs if t == "/power/bus") * 0.1 / 3.6e6
    solar = sum(d["power_w"] for t, _s, d in recs if t == "/power/pv") * 0.1 / 3.6e6
    totals = plant.totals(300.0)
    assert consumed == pytest.approx(totals.consumed_kwh, rel=0.01)
    assert solar == pytest.approx(totals.solar_kwh, rel=0.01)


def test_seeded_and_checked() -> None:
    s = parse_scenario("[run]\nduration_s = 5\n")
    a = list(plant_records(VehiclePlant(s), 5.0, seed=1))
    b = list(plant_records(VehiclePlant(s), 5.0, seed=1))
    c = list(plant_records(VehiclePlant(s), 5.0, seed=2))
    assert a == b and a != c
    with pytest.raises(ValueError, match="/nope"):
        plant_records(VehiclePlant(s), 5.0, rates={"/nope": 1.0})
