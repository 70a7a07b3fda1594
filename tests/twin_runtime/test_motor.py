"""Hub motor: eq. 4 dead band, eq. 5 power/current, eq. 6 map interpolation and re-fit."""

from __future__ import annotations

import math

import numpy as np
import pytest

from twin_runtime.motor import (
    EfficiencyMap,
    LossModel,
    Motor,
    default_map,
    fit_efficiency_map,
    throttle_from_torque,
    torque_from_throttle,
)


def test_eq4_dead_band_and_line() -> None:
    assert torque_from_throttle(0.0) == 0.0
    assert torque_from_throttle(0.0199) == 0.0
    assert torque_from_throttle(0.02) == pytest.approx(1.6)
    assert torque_from_throttle(0.5) == pytest.approx(40.0)
    assert torque_from_throttle(1.3) == pytest.approx(80.0)  # β clipped to 1
    assert throttle_from_torque(40.0) == pytest.approx(0.5)
    assert throttle_from_torque(1.0) == 0.0  # inside the dead band


def test_eq5_power_and_current_with_constant_map() -> None:
    flat = EfficiencyMap.from_arrays([0, 80], [0, 130], [[0.9, 0.9], [0.9, 0.9]])
    pt = Motor(efficiency_map=flat).operate(45.5, 39.7, 100.0)
    assert pt.p_out_w == pytest.approx(45.5 * 39.7)
    assert pt.p_in_w == pytest.approx(45.5 * 39.7 / 0.9)
    assert pt.current_a == pytest.approx(pt.p_in_w / 100.0)
    # braking: no regeneration by default (the paper models none), with it P_in = P_out·η
    assert Motor(efficiency_map=flat).operate(-20.0, 30.0, 100.0).p_in_w == 0.0
    assert Motor(efficiency_map=flat, regen=True).operate(-20.0, 30.0, 100.0).p_in_w == \
        pytest.approx(-20 * 30 * 0.9)


def test_bilinear_interpolation_hand_case() -> None:
    m = EfficiencyMap.from_arrays([0, 10], [0, 100], [[0.5, 0.7], [0.9, 0.95]])
    assert m(0, 0) == pytest.approx(0.5)
    assert m(10, 100) == pytest.approx(0.95)
    # centre: mean of the four corners
    assert m(5, 50) == pytest.approx((0.5 + 0.7 + 0.9 + 0.95) / 4)
    # (2.5, 25): 0.75·(0.75·0.5 + 0.25·0.7) + 0.25·(0.75·0.9 + 0.25·0.95)
    assert m(2.5, 25) == pytest.approx(0.75 * 0.55 + 0.25 * 0.9125)
    assert m(50, 1000) == pytest.approx(0.95)  # clamped to the edge


def test_map_validation() -> None:
    with pytest.raises(ValueError, match="ascending"):
        EfficiencyMap.from_arrays([0, 0], [0, 1], [[0.5, 0.5], [0.5, 0.5]])
    with pytest.raises(ValueError, match=r"\(0, 1\]"):
        EfficiencyMap.from_arrays([0, 1], [0, 1], [[0.5, 1.5], [0.5, 0.5]])


def test_loss_model_matches_csiro_sheet() -> None:
    """C.7: 0.0757 Ω, K_t 0.39 Nm/A per phase: 43.9 W copper at 16.2 Nm, 2.6 W + 2.1 W."""
    csiro = LossModel(kt_nm_a=0.39, p0_w=0.0)
    loss = csiro.loss_w(16.2, 111.0)
    assert loss == pytest.approx(43.6 + 2.6 + 2.1, abs=0.5)
    assert csiro.efficiency(16.2, 111.0) == pytest.approx(0.974, abs=0.002)


def test_fit_recovers_map_and_floors_empty_bins() -> None:
    rng = np.random.default_rng(0)
    truth = LossModel(r_phase_ohm=0.1, kt_nm_a=0.5, p0_w=20.0)
    t = rng.uniform(5, 60, 4000)
    w = rng.uniform(10, 60, 4000)
    p_in = np.array([tt * ww / truth.efficiency(tt, ww) for tt, ww in zip(t, w, strict=True)])
    m = fit_efficiency_map(t, w, p_in * (1 + 0.005 * rng.standard_normal(4000)), floor=0.6)
    for tt, ww in [(20.0, 30.0), (40.0, 50.0)]:
        assert m(tt, ww) == pytest.approx(truth.efficiency(tt, ww), abs=0.02)
    # nodes with no data keep the prior (default map), never below the floor
    prior = default_map()
    assert m(80.0, 130.0) == pytest.approx(max(0.6, prior(80.0, 130.0)))
    assert min(min(r) for r in m.eta) >= 0.6


def test_default_map_is_physical() -> None:
    m = default_map()
    assert 0.9 < m(45.5, 39.7) < 0.99
    assert m(2.0, 5.0) < m(40.0, 40.0)  # poor at tiny power
    assert math.isfinite(Motor().input_power_w(45.5, 39.7))
