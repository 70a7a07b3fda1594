"""Eq. 15 energy accounting: trapezoid integrals and the running errors."""

from __future__ import annotations

import pytest

from twin_runtime.energy import EnergyAccount, Integrator, error_pct


def test_trapezoid_exact_for_linear_power() -> None:
    it = Integrator()
    for k in range(0, 3601, 10):
        it.add(float(k), 1000.0 + k)  # ∫₀³⁶⁰⁰ (1000 + t) dt
    assert it.energy_j == pytest.approx(1000 * 3600 + 3600**2 / 2)
    assert it.kwh == pytest.approx((1000 * 3600 + 3600**2 / 2) / 3.6e6)


def test_out_of_order_samples_ignored_and_gaps_bridged() -> None:
    it = Integrator(max_gap_s=5.0)
    it.add(0.0, 100.0)
    it.add(1.0, 100.0)
    it.add(0.5, 1e9)  # late sample: ignored
    it.add(21.0, 300.0)  # gap: last value held over it
    assert it.energy_j == pytest.approx(100 + 100 * 20)


def test_error_pct_null_until_nontrivial() -> None:
    assert error_pct(0.0001, 0.0002) is None
    assert error_pct(1.05, 1.0) == pytest.approx(5.0)
    assert error_pct(0.95, 1.0) == pytest.approx(-5.0)


def test_account_fields_and_warmup() -> None:
    acct = EnergyAccount(warmup_s=100.0)
    for k in range(0, 301):
        t = float(k)
        acct.measured_consumed.add(t, 2000.0)
        acct.twin_consumed.add(t, 2000.0 if t < 100 else 2020.0)
        acct.measured_solar.add(t, 500.0)
        acct.twin_solar.add(t, 500.0)
        acct.tick(t)
    rec = acct.record()
    assert set(rec) == {"measured_consumed_kwh", "twin_consumed_kwh", "measured_solar_kwh",
                        "twin_solar_kwh", "consumed_error_pct", "solar_error_pct"}
    assert rec["solar_error_pct"] == pytest.approx(0.0)
    warm = acct.after_warmup()
    assert warm is not None
    assert warm["consumed_error_pct"] == pytest.approx(1.0, abs=1e-9)
    assert 0 < rec["consumed_error_pct"] < 1.0
