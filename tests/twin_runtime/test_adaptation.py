"""Gated, bounded RLS: convergence, bounds, bounded covariance without excitation."""

from __future__ import annotations

import numpy as np
import pytest

from twin_runtime.adaptation import (
    AdaptationConfig,
    LuxFactorLearner,
    ResistanceLearner,
    Rls,
    RoadLoadLearner,
    ScalarRls,
)


def test_rls_converges_to_true_parameters() -> None:
    rng = np.random.default_rng(1)
    rls = Rls([0.0, 0.0], 100.0, 0.999, 1e4, [-10, -10], [10, 10])
    for _ in range(2000):
        x = rng.uniform(-1, 1, 2)
        rls.update(x, float(x @ [2.0, -3.0]) + 0.01 * rng.standard_normal())
    assert rls.theta == pytest.approx([2.0, -3.0], abs=0.01)


def test_rls_respects_bounds_and_bounded_covariance() -> None:
    rls = Rls([0.0], 1.0, 0.99, [4.0], [0.0], [1.0])
    for _ in range(100):
        rls.update([1.0], 50.0)
    assert rls.theta[0] == 1.0  # the bound, whatever the data say
    # no excitation (x = 0) for a long time: forgetting would blow P up; the cap holds it
    for _ in range(10000):
        rls.update([0.0], 0.0)
    assert rls.p[0, 0] <= 4.0 + 1e-12


def test_scalar_rls_tracks_and_is_bounded() -> None:
    s = ScalarRls(100.0, 1e4, 0.995, 1e4, 0.0, 500.0)
    for _ in range(500):
        s.update(1.0, 180.0)
    assert s.theta == pytest.approx(180.0, abs=0.1)
    for _ in range(100000):
        s.update(0.0, 0.0)
    assert s.p <= 1e4
    with pytest.raises(ValueError):
        ScalarRls(1000.0, 1.0, 0.99, 1.0, 0.0, 500.0)


def test_road_load_learner_gate_and_convergence() -> None:
    cfg = AdaptationConfig()
    lr = RoadLoadLearner(60.0, cfg)
    assert not lr.gate(1.0, 0.0, 0.0, 1000.0)  # too slow
    assert not lr.gate(11.0, 2.0, 0.0, 1000.0)  # hard acceleration
    assert not lr.gate(11.0, 0.0, 0.0, -10.0)  # braking
    assert lr.gate(11.0, 0.1, 0.0, 1000.0)
    v, eta = 11.11, 0.9
    for _ in range(600):  # true F₀ = 150 N, no other terms
        lr.update(150.0 * v / eta, 0.0, v / eta, 0.0, 0.0)
    assert lr.value_n == pytest.approx(150.0, abs=1.0)


def test_lux_learner_calibrates_and_ignores_clipped() -> None:
    cfg = AdaptationConfig()
    lr = LuxFactorLearner(110.0, cfg)
    slope = 0.9  # W per W/m²
    for _ in range(2000):
        lux = 40000.0
        lr.update(lux, slope, slope * lux / 125.0)  # true K = 125
    assert lr.k_lux_per_w_m2 == pytest.approx(125.0, rel=0.01)
    assert lr.clipped(65535.0) and not lr.gate(65535.0, 500.0)
    assert not lr.gate(1000.0, 500.0)  # too dark to be unshaded
    assert lr.gate(40000.0, 400.0)


def test_resistance_learner_needs_current_steps() -> None:
    lr = ResistanceLearner(0.05, AdaptationConfig())
    e = 100.0
    for k in range(3000):
        i = 10.0 if (k // 20) % 2 else 30.0
        lr.update(e, i, e + 1.5 - i * 0.12)  # true R = 0.12 Ω, offset 1.5 V
    assert lr.r_ohm == pytest.approx(0.12, abs=0.005)
    assert lr.offset_v == pytest.approx(1.5, abs=0.2)
