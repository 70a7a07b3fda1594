"""SOC estimator: start from (rest or loaded) OCV, say when it cannot, Coulomb-count,
correct towards OCV only once the current has been low."""

from __future__ import annotations

import math
import random

import pytest

from twin_runtime.battery import EcmParams
from twin_runtime.soc import SocEstimator

PACK = EcmParams.for_cells(30, 29.0, "ncr18650pf")


def _start(est: SocEstimator, samples: list[tuple[float, float, float]]) -> None:
    for k, (v, i, speed) in enumerate(samples):
        est.sample(k * 0.1, v, i, speed)
    assert est.ready(10.0)
    est.finish_start()


def test_rest_voltage_gives_the_soc_of_the_ocv_curve() -> None:
    est = SocEstimator(PACK, series_cells=30)
    ocv = PACK.ocv(0.6)
    _start(est, [(ocv, 0.2, 0.0)] * 50)
    assert est.start is not None and est.start.source == "rest_ocv"
    assert est.soc == pytest.approx(0.6, abs=0.005)


def test_a_car_pulling_away_gets_its_ocv_from_the_ir_fit() -> None:
    r_true = 0.08  # not the prior: the fit finds it from the current's rise
    samples = [(PACK.ocv(0.45) - i * r_true, i, 0.3 * k) for k, i in
               enumerate(5.0 + 0.4 * k for k in range(50))]
    est = SocEstimator(PACK, series_cells=30)
    _start(est, samples)
    assert est.start is not None and est.start.source == "loaded_ocv"
    assert "not at rest" in est.start.detail
    assert est.soc == pytest.approx(0.45, abs=0.01)


def _pull_away(soc0: float, seconds: float, noise_v: float = 0.05
               ) -> list[tuple[float, float, float, float]]:
    """sweep-007's start at 10 Hz: a cold pack near full (R0 0.11, R1 0.074 Ω, τ1 40 s:
    not the twin's priors), relaxed at the first sample, 6.4 -> 7.8 A over the first 5 s,
    then a 20 s pull-away to 30 A and a 15 A cruise; the OCV falls with what is drawn."""
    rng = random.Random(7)
    r0, r1, tau, q_as = 0.11, 0.074, 40.0, 29.0 * 3600
    out, u1, soc = [], 0.0, soc0
    for k in range(int(seconds * 10) + 1):
        t = k * 0.1
        i = (6.4 + 1.4 * t / 5 if t < 5 else 7.8 + 22.2 * (t - 5) / 20 if t < 25 else 15.0)
        v = PACK.ocv(soc) - i * r0 - u1 + rng.gauss(0.0, noise_v)
        out.append((t, v, i, min(t, 25.0) * 0.4))
        a = math.exp(-0.1 / tau)
        u1 = a * u1 + (1 - a) * r1 * i
        soc -= i * 0.1 / q_as
    return out


def test_the_window_grows_until_the_fit_pins_the_soc() -> None:
    """A current that hardly varies over the first 5 s ties R0 to E0 (the fit ±1.3 points
    on sweep-007); the window grows through the pull-away and the start lands on the truth,
    the RC branch's charging not read as resistance."""
    samples = _pull_away(0.93, 60.0)
    est = SocEstimator(PACK, series_cells=30)
    for t, v, i, speed in samples:
        est.sample(t, v, i, speed)
        est.count(i, 0.1)
        if est.ready(t):
            break
    assert 5.0 < t <= 60.0
    s = est.finish_start()
    assert s.source == "loaded_ocv" and "u1" in s.detail
    assert s.soc == pytest.approx(0.93, abs=0.005)
    # the same samples stopped at 5 s, as the window used to: a point off or more
    short = SocEstimator(PACK, series_cells=30, max_window_s=5.0)
    for t, v, i, speed in samples[:51]:
        short.sample(t, v, i, speed)
    assert short.ready(5.05)
    early = short.finish_start()
    assert abs(early.soc - 0.93) > 0.01
    assert s.sigma < early.sigma


def test_it_says_when_it_cannot() -> None:
    est = SocEstimator(PACK, series_cells=30)
    assert est.ready(0.0) is False
    est.sample(0.0, 40.0, 1.0, 0.0)  # far below a 30-cell pack's OCV range
    est.sample(6.0, 40.0, 1.0, 0.0)
    assert est.ready(6.0)
    s = est.finish_start()
    assert s.source == "unknown" and "outside" in s.detail and s.sigma >= 0.3
    none = SocEstimator(PACK)
    assert none._fit_start().source == "unknown"
    configured = SocEstimator(PACK, initial_soc=0.7)
    assert configured.start is not None and configured.start.source == "configured"
    assert configured.soc == 0.7


def test_coulomb_counting_and_what_was_counted_before_the_start_closed() -> None:
    est = SocEstimator(PACK, series_cells=30)
    ocv = PACK.ocv(0.8)
    for k in range(50):
        est.sample(k * 0.1, ocv, 0.0, 0.0)
        est.count(29.0, 0.1)  # 1 C for 5 s, counted while the window is open
    est.finish_start()
    assert est.soc == pytest.approx(0.8 - 5.0 / 3600.0, abs=0.003)
    before = est.soc
    for _ in range(360):
        est.count(29.0, 1.0)  # 1 C for 6 minutes: a tenth of the pack
    assert before - est.soc == pytest.approx(0.1, rel=1e-9)


def test_ocv_correction_waits_for_a_quiet_current_then_pulls_to_the_truth() -> None:
    est = SocEstimator(PACK, initial_soc=0.5, series_cells=30, quiet_after_s=120.0)
    truth = 0.55
    for _ in range(60):  # under load: no update, whatever the voltage says
        est.count(20.0, 1.0)
        assert est.correct(PACK.ocv(truth), 20.0, 0.0, 0.05) is None
    est.soc = 0.5
    for _ in range(600):  # parked with the aux load only: the OCV shows
        est.count(0.5, 1.0)
        est.correct(PACK.ocv(truth) - 0.5 * 0.05, 0.5, 0.0, 0.05)
        truth -= 0.5 / (3600.0 * PACK.capacity_ah)
    assert est.corrections > 0
    assert est.soc == pytest.approx(truth, abs=0.01)
