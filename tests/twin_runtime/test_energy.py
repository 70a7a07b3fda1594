"""Eq. 15 energy accounting: trapezoid integrals and the running errors."""

from __future__ import annotations

import pytest

from twin_runtime.energy import EnergyAccount, Integrator, error_pct


def test_trapezoid_exact_for_linear_power() -> None:
    it = Integrator(max_gap_s=60.0)
    for k in range(0, 3601, 10):
        it.add(float(k), 1000.0 + k)  # ∫₀³⁶⁰⁰ (1000 + t) dt
    assert it.energy_j == pytest.approx(1000 * 3600 + 3600**2 / 2)
    assert it.kwh == pytest.approx((1000 * 3600 + 3600**2 / 2) / 3.6e6)


def test_out_of_order_samples_ignored_and_gaps_left_out() -> None:
    it = Integrator(max_gap_s=5.0, min_gap_s=5.0)
    it.add(0.0, 100.0)
    it.add(1.0, 100.0)
    it.add(0.5, 1e9)  # late sample: ignored
    it.add(21.0, 300.0)  # a 20 s gap: nobody knows the power there, so it is not integrated
    it.add(22.0, 300.0)
    assert it.energy_j == pytest.approx(100 + 300)
    assert it.gap_s == pytest.approx(20.0)
    assert it.add(23.0, 300.0) == (22.0, 23.0) and it.add(22.5, 1.0) is None


def test_the_twin_leaves_out_what_the_measurement_did_not_cover() -> None:
    acct = EnergyAccount(warmup_s=0.0)
    for k in range(0, 101):
        t = float(k)
        if not 30 <= t <= 60:  # the bus sensor's records stop for 31 s
            acct.add_consumed(t, 2000.0)
        if k:
            acct.add_twin(t - 1.0, t, 2000.0, 0.0)
    measured, twin = acct.measured_consumed.energy_j, acct.twin_consumed.energy_j
    assert measured == pytest.approx(2000.0 * 68)  # 0..29 and 61..100
    assert twin == pytest.approx(measured)


@pytest.mark.parametrize("lag_s", [0.0, 0.5, 3.0, 40.0])
def test_late_records_are_matched_whichever_comes_first(lag_s: float) -> None:
    """A starved DAQ delivers its blocks seconds after the twin stepped over their time:
    the twin's side still covers what the measurement covers, no more, no less."""
    acct = EnergyAccount(warmup_s=0.0)
    bus = [(k / 10, 1500.0 + 5.0 * (k % 7)) for k in range(0, 2001) if not 600 <= k < 900]
    steps = [(float(k - 1), float(k), 1500.0 + 15.0) for k in range(1, 201)]
    events = sorted([(t + lag_s, 0, t, p) for t, p in bus] + [(t1, 1, t1, p) for _, t1, p
                                                              in steps])
    for _, kind, t, p in events:
        if kind == 0:
            acct.add_consumed(t, p)
        else:
            acct.add_twin(t - 1.0, t, p, 0.0)
    m = acct.measured_consumed
    assert m.gap_s == pytest.approx(30.1)
    covered_s = 200.0 - m.gap_s
    assert acct.twin_consumed.energy_j == pytest.approx(1515.0 * covered_s, rel=1e-9)
    assert acct.twin_consumed.unmatched_s == pytest.approx(0.0, abs=1e-9)


def test_the_gap_threshold_follows_the_sample_rate() -> None:
    fast, slow = Integrator(), Integrator()
    for k in range(100):
        fast.add(k / 10, 1.0)  # 10 Hz: a silence over 0.5 s is a gap
        slow.add(float(k), 1.0)  # 1 Hz: over 5 s
    assert fast.gap_threshold_s == pytest.approx(0.5)
    assert slow.gap_threshold_s == pytest.approx(5.0)
    fast.add(9.9 + 0.4, 1.0)
    slow.add(99.0 + 4.0, 1.0)
    assert fast.gap_s == 0.0 and slow.gap_s == 0.0
    fast.add(10.3 + 0.8, 1.0)
    slow.add(103.0 + 6.0, 1.0)
    assert fast.gap_s == pytest.approx(0.8) and slow.gap_s == pytest.approx(6.0)


def test_error_pct_null_until_nontrivial() -> None:
    assert error_pct(0.0001, 0.0002) is None
    assert error_pct(1.05, 1.0) == pytest.approx(5.0)
    assert error_pct(0.95, 1.0) == pytest.approx(-5.0)


def test_account_fields_and_warmup() -> None:
    acct = EnergyAccount(warmup_s=100.0)
    for k in range(0, 301):
        t = float(k)
        acct.add_consumed(t, 2000.0)
        acct.add_solar(t, 500.0)
        if k:
            acct.add_twin(t - 1.0, t, 2000.0 if t <= 100 else 2020.0, 500.0)
        acct.tick(t)
    rec = acct.record()
    assert set(rec) == {"measured_consumed_kwh", "twin_consumed_kwh", "measured_solar_kwh",
                        "twin_solar_kwh", "consumed_error_pct", "solar_error_pct"}
    assert rec["solar_error_pct"] == pytest.approx(0.0)
    warm = acct.after_warmup()
    assert warm is not None
    assert warm["consumed_error_pct"] == pytest.approx(1.0, abs=1e-9)
    assert 0 < rec["consumed_error_pct"] < 1.0
