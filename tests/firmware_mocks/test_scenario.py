"""Scenario files: built-ins, the CONTRACT keys and their defaults, every bad input."""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path

import pytest

from firmware_mocks.scenario import (
    CloudEvent,
    Scenario,
    ShadeZone,
    builtin_names,
    load_scenario,
    parse_scenario,
)
from gateway.core.errors import ConfigError

CONTRACT_KEYS = {
    "track": {"length_m", "curve_radius_m", "origin_lat", "origin_lon", "shade"},
    "vehicle": {"mass_kg", "cd", "frontal_area_m2", "crr", "wheel_radius_m", "aux_power_w",
                "motor_max_torque_nm", "pv_area_m2", "battery_kwh", "initial_soc"},
    "weather": {"temperature_c", "wind_m_s", "irradiance_w_m2", "cloud"},
    "driver": {"target_speed_kmh", "accel_time_s"},
    "run": {"duration_s", "seed"},
}


def test_builtins_load_and_describe_themselves() -> None:
    names = builtin_names()
    assert {"paper-track-40kmh", "heavy-wide-track", "cloudy-windy"} <= set(names)
    for name in names:
        s = load_scenario(name)
        assert s.name == name and s.description
        assert s.source == f"{name}.toml"


def test_paper_scenario_has_table_4_conditions() -> None:
    s = load_scenario("paper-track-40kmh")
    assert s.vehicle.mass_kg == 600 and s.driver.target_speed_kmh == 40
    assert s.run.duration_s == 1800 and s.track.length_m == 400
    assert s.weather.temperature_c == 22 and s.weather.wind_m_s < 0.5
    assert (s.vehicle.cd, s.vehicle.frontal_area_m2, s.vehicle.wheel_radius_m) == (
        0.16, 1.45, 0.28)
    assert len(s.track.shade) == 1 and s.weather.cloud
    assert all(isinstance(c, CloudEvent) for c in s.weather.cloud)
    assert isinstance(s.track.shade[0], ShadeZone)


def test_every_contract_key_exists_with_a_default() -> None:
    s = Scenario()
    for section, keys in CONTRACT_KEYS.items():
        names = {f.name for f in fields(getattr(s, section))}
        assert keys <= names, section


def test_empty_file_is_the_reference_car(tmp_path: Path) -> None:
    p = tmp_path / "empty.toml"
    p.write_text("")
    s = load_scenario(str(p))
    assert s.name == "empty" and s.vehicle == Scenario().vehicle


def test_lux_is_converted_with_the_true_daylight_ratio() -> None:
    s = parse_scenario("[weather]\nlux = 53500\n[plant]\nlux_per_w_m2 = 107\n")
    assert s.weather.irradiance_w_m2 == pytest.approx(500.0)
    assert parse_scenario("[weather]\nlux = 10700\n").weather.irradiance_w_m2 == \
        pytest.approx(100.0)


def test_integers_are_accepted_for_floats() -> None:
    s = parse_scenario("[vehicle]\nmass_kg = 700\n[run]\nseed = 3\n")
    assert s.vehicle.mass_kg == 700.0 and isinstance(s.vehicle.mass_kg, float)
    assert s.run.seed == 3


@pytest.mark.parametrize(("text", "needles"), [
    ("[engine]\nx = 1\n", ["bad.toml", "'engine'", "[vehicle]"]),
    ("colour = 'red'\n", ["bad.toml", "'colour'"]),
    ("[vehicle]\nmass = 600\n", ["bad.toml", "[vehicle]", "'mass'", "mass_kg"]),
    ("[vehicle]\nmass_kg = 'heavy'\n", ["bad.toml", "mass_kg", "must be a number", "50..5000"]),
    ("[vehicle]\nmass_kg = true\n", ["mass_kg", "must be a number"]),
    ("[vehicle]\nmass_kg = 10\n", ["bad.toml", "mass_kg", "out of range", "50..5000"]),
    ("[vehicle]\ninitial_soc = 1.5\n", ["initial_soc", "0..1"]),
    ("[vehicle]\ncrr = nan\n", ["crr", "out of range"]),
    ("[run]\nseed = 1.5\n", ["seed", "integer"]),
    ("[run]\nseed = -1\n", ["seed", "integer"]),
    ("[plant]\npv_strings = 0\n", ["pv_strings", "1..64"]),
    ("vehicle = 3\n", ["[vehicle] must be a table"]),
    ("description = 3\n", ["description must be a string"]),
    ("[weather]\ncloud = {start_s = 1}\n", ["cloud", "list of tables"]),
    ("[weather]\ncloud = [{start_s = 1, end_s = 2}]\n", ["cloud[0]", "factor"]),
    ("[weather]\ncloud = [{start_s = 1, end_s = 2, factor = 0.5, x = 1}]\n", ["cloud[0]"]),
    ("[weather]\ncloud = [{start_s = 5, end_s = 2, factor = 0.5}]\n",
     ["cloud[0]", "end_s", "after"]),
    ("[weather]\ncloud = [{start_s = 1, end_s = 2, factor = 1.5}]\n",
     ["cloud[0].factor", "0..1"]),
    ("[track]\nshade = [{start_m = 350, end_m = 450, factor = 0.3}]\n",
     ["shade[0].end_m", "beyond the lap", "400"]),
    ("[track]\ncurve_radius_m = 70\n", ["curve_radius_m", "no straight"]),
    ("[weather]\nlux = 50000\nirradiance_w_m2 = 500\n", ["irradiance_w_m2 or lux"]),
    ("[weather]\nlux = 190000\n", ["lux", "W/m²", "0..1400"]),
    ("[vehicle\n", ["bad.toml", "not valid TOML"]),
])
def test_bad_input_names_file_and_key(tmp_path: Path, text: str, needles: list[str]) -> None:
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_scenario(str(p))
    for needle in needles:
        assert needle in str(err.value), (needle, str(err.value))


def test_unknown_builtin_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"unknown scenario 'moon'.*paper-track-40kmh"):
        load_scenario("moon")
    with pytest.raises(ConfigError, match=r"nope\.toml"):
        load_scenario(str(tmp_path / "nope.toml"))
