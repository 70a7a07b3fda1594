"""TwinConfig: defaults are the paper's car; from_mapping names bad keys."""

from __future__ import annotations

import pytest

from twin_runtime.config import TwinConfig


def test_defaults_are_reference_car() -> None:
    c = TwinConfig()
    assert (c.mass_kg, c.cd, c.frontal_area_m2, c.wheel_radius_m) == (600.0, 0.16, 1.45, 0.28)
    assert c.cda_m2 == pytest.approx(0.232)
    assert (c.pv_area_m2, c.battery_kwh, c.lux_per_w_m2, c.step_s) == (5.0, 20.0, 110.0, 1.0)


def test_from_mapping_ok_and_int_to_float() -> None:
    c = TwinConfig.from_mapping({"mass_kg": 850, "adapt_lux": False, "initial_soc": 0.7})
    assert c.mass_kg == 850.0 and isinstance(c.mass_kg, float)
    assert c.adapt_lux is False and c.initial_soc == 0.7


def test_from_mapping_names_unknown_and_mistyped_keys() -> None:
    with pytest.raises(ValueError, match=r"unknown key.*masss_kg"):
        TwinConfig.from_mapping({"masss_kg": 600})
    with pytest.raises(ValueError, match=r"wrong type.*mass_kg"):
        TwinConfig.from_mapping({"mass_kg": "heavy"})
    with pytest.raises(ValueError, match=r"wrong type.*adapt_lux"):
        TwinConfig.from_mapping({"adapt_lux": 1})
    with pytest.raises(ValueError, match="bad value for mass_kg"):
        TwinConfig.from_mapping({"mass_kg": -1})
    with pytest.raises(ValueError, match="clipped_irradiance"):
        TwinConfig.from_mapping({"clipped_irradiance": "guess"})


def test_the_pack_as_built_from_a_car_file() -> None:
    c = TwinConfig.from_mapping({"battery_series_cells": 30, "battery_capacity_ah": 29,
                                 "battery_cell": "ncr18650pf"})
    assert c.battery_series_cells == 30 and isinstance(c.battery_series_cells, int)
    assert c.battery_capacity_ah == 29.0 and c.pack_nominal_v == pytest.approx(108.0)
    assert TwinConfig().pack_nominal_v == 96.0  # unknown build: the configured guess
    for bad in ({"battery_series_cells": 30.5}, {"battery_cell": "lfp-unknown"},
                {"battery_capacity_ah": -1.0}, {"battery_series_cells": 0}):
        with pytest.raises(ValueError, match="battery_"):
            TwinConfig.from_mapping(bad)
