"""Battery: Coulomb counting (eq. 7–8) against exact integrals, 1RC ECM (eq. 9 + RC)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from twin_runtime.battery import (
    BatteryState,
    EcmParams,
    capacity_ah,
    coulomb_count,
    current_for_power,
    ecm_step,
    lowpass,
    simulate_ecm,
    soc_step,
    terminal_voltage,
)


def test_capacity_from_kwh() -> None:
    assert capacity_ah(20.0, 96.0) == pytest.approx(208.333, abs=1e-3)
    with pytest.raises(ValueError):
        capacity_ah(20.0, 0.0)


def test_coulomb_count_exact_for_linear_current() -> None:
    t = np.linspace(0, 3600, 37)
    i = 10.0 + 0.01 * t  # ∫ = 10·3600 + 0.005·3600² A·s
    soc = coulomb_count(t, i, 0.9, 100.0, efficiency=0.98)
    charge_ah = (10 * 3600 + 0.005 * 3600**2) / 3600
    assert soc[-1] == pytest.approx(0.9 - 0.98 * charge_ah / 100.0, abs=1e-12)


def test_coulomb_count_sine_converges() -> None:
    t = np.linspace(0, 1800, 18001)
    i = 20 + 5 * np.sin(2 * np.pi * t / 300)
    exact_ah = (20 * 1800 + 5 * 300 / (2 * np.pi) * (1 - np.cos(2 * np.pi * 1800 / 300))) / 3600
    soc = coulomb_count(t, i, 1.0, 50.0)
    assert soc[-1] == pytest.approx(1.0 - exact_ah / 50.0, abs=1e-7)


def test_soc_step_matches_counting() -> None:
    assert soc_step(0.5, 36.0, 100.0, 10.0) == pytest.approx(0.5 - 0.1)
    assert soc_step(0.5, -36.0, 100.0, 10.0) == pytest.approx(0.6)  # charging


def test_rc_branch_step_response() -> None:
    p = EcmParams(capacity_ah=100.0, r0_ohm=0.05, r1_ohm=0.03, tau1_s=60.0)
    st = BatteryState(0.8)
    for _ in range(120):
        st = ecm_step(p, st, 10.0, 1.0)
    assert st.u1_v == pytest.approx(0.03 * 10 * (1 - math.exp(-120 / 60)), rel=1e-12)
    v = terminal_voltage(p, st, 10.0)
    assert v == pytest.approx(p.ocv(st.soc) - 10 * 0.05 - st.u1_v)


def test_current_for_power_solves_eq9() -> None:
    p = EcmParams()
    st = BatteryState(0.7, 0.2)
    i = current_for_power(p, st, 2000.0)
    v = terminal_voltage(p, st, i)
    assert i * v == pytest.approx(2000.0, rel=1e-9)


def test_ocv_interpolation_and_pack_scaling() -> None:
    p = EcmParams.for_pack(20.0, 108.0)
    assert p.capacity_ah == pytest.approx(20000 / 108)
    assert p.ocv(0.5) == pytest.approx(3.74 * 108 / 3.6)
    assert p.ocv(0.55) == pytest.approx((3.74 + 3.82) / 2 * 108 / 3.6)
    assert p.ocv(-1) == p.ocv_v[0] and p.ocv(2) == p.ocv_v[-1]


def test_simulate_ecm_and_lowpass_agree() -> None:
    p = EcmParams(capacity_ah=5.0, r0_ohm=0.02, r1_ohm=0.01, tau1_s=20.0, r0_temp_coeff_per_k=0)
    t = np.arange(200.0)
    i = np.where(t < 100, 3.0, -1.0)
    v, soc = simulate_ecm(p, t, i, 0.9)
    u1 = p.r1_ohm * lowpass(t, i, p.tau1_s)
    expect = np.interp(soc, p.ocv_soc, p.ocv_v) - i * p.r0_ohm - u1
    assert np.allclose(v, expect, atol=1e-12)
