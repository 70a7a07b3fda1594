"""SVR battery voltage: both variants on time-ordered splits, numpy inference = sklearn,
persistence baseline always reported; on real cell data when ../shared is present."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from twin_runtime.battery import EcmParams
from twin_runtime.fit import fit_ecm
from twin_runtime.svr import CellSeries, compare_variants, fit_nystroem, fit_svr

pytest.importorskip("sklearn")


def _synthetic_2rc(n: int = 6000, seed: int = 0) -> tuple[CellSeries, EcmParams]:
    """A 2RC cell (τ 20 s and 600 s) under a random-walk current, 2 mV noise (C.9)."""
    rng = np.random.default_rng(seed)
    t = np.arange(float(n))
    i = np.repeat(rng.uniform(-2, 5, n // 60 + 1), 60)[:n]
    temp = 25 + 5 * np.sin(2 * np.pi * t / 20000)
    ecm = EcmParams(capacity_ah=5.0, ocv_v=tuple(np.linspace(3.0, 4.2, 11)), r0_ohm=0.015,
                    r1_ohm=0.01, tau1_s=20.0, r0_temp_coeff_per_k=0.0)
    soc = 0.9 - np.concatenate(([0.0], np.cumsum(i[:-1]))) / (3600 * 5.0)
    u1 = u2 = 0.0
    v = np.empty(n)
    a1, a2 = np.exp(-1 / 20), np.exp(-1 / 600)
    for k in range(n):
        v[k] = np.interp(soc[k], ecm.ocv_soc, ecm.ocv_v) - i[k] * 0.015 - u1 - u2
        u1 = u1 * a1 + 0.01 * (1 - a1) * i[k]
        u2 = u2 * a2 + 0.015 * (1 - a2) * i[k]
    v += 0.002 * rng.standard_normal(n)
    return CellSeries(t, i, v, temp, soc), ecm


def test_numpy_inference_equals_sklearn() -> None:
    from sklearn.svm import SVR

    rng = np.random.default_rng(3)
    x = rng.normal(size=(400, 3))
    y = np.sin(x[:, 0]) + 0.1 * x[:, 1]
    reg = fit_svr(x, y, n_max=400)
    z = (x - reg.x_mean) / reg.x_scale
    sk = SVR(C=10.0, epsilon=0.05, gamma=reg.gamma).fit(z, (y - reg.y_mean) / reg.y_scale)
    ref = sk.predict(z) * reg.y_scale + reg.y_mean
    assert np.allclose(reg.predict(x), ref, atol=1e-9)
    assert reg.predict_one(x[5]) == pytest.approx(ref[5], abs=1e-9)
    ny = fit_nystroem(x, y, n_components=100)
    assert ny.predict_one(x[7]) == pytest.approx(float(ny.predict(x[7:8])[0]), abs=1e-12)
    assert float(np.sqrt(np.mean((ny.predict(x) - y) ** 2))) < 0.1


def test_variants_on_synthetic_2rc_time_ordered() -> None:
    s, ecm0 = _synthetic_2rc()
    cut = int(0.7 * len(s.t_s))
    head = CellSeries(s.t_s[:cut], s.current_a[:cut], s.voltage_v[:cut],
                      s.temperature_c[:cut], s.soc[:cut])
    ecm, _ = fit_ecm(head, ecm0)  # the backbone is fitted on the training span only
    models, m = compare_variants(s, ecm, n_max=1500)
    print(f"\nsynthetic 2RC (test = last 30 %): persistence {m['persistence_rmse_mv']:.1f} mV, "
          f"ECM {m['ecm_rmse_mv']:.1f}, paper SVR {m['paper_svr_rmse_mv']:.1f}, "
          f"residual SVR {m['residual_svr_rmse_mv']:.1f}, "
          f"Nystroem {m['residual_nystroem_rmse_mv']:.1f}, chosen {m['residual_chosen']}")
    assert m["split"] == "time-ordered" and m["n_train"] + m["n_test"] == len(s.t_s)
    assert m["persistence_rmse_mv"] > 0
    # persistence and the paper variant are one-step-ahead predictors fed the measured
    # V(i−1); ours is open loop (no voltage feedback) and still beats persistence
    ours = min(m["residual_svr_rmse_mv"], m["residual_nystroem_rmse_mv"], m["ecm_rmse_mv"])
    assert ours < m["persistence_rmse_mv"]
    assert m["paper_svr_rmse_mv"] > ours  # the RBF on absolute voltage extrapolates badly
    assert "paper" in models


def _cell_series(path: Path) -> CellSeries:
    a = np.genfromtxt(path, delimiter=",", names=True)
    return CellSeries(a["time_s"], a["current_a"], a["voltage_v"], a["temperature_c"],
                      a["soc_cc"])


def test_real_cell_data(shared_data: Path) -> None:
    """Panasonic 18650PF: fit on LA92 25 °C, test on US06 25 °C (unseen profile)."""
    d = shared_data / "battery"
    if not (d / "pan18650pf_la92_25degC.csv").is_file():
        pytest.skip(f"real cell data not available: {d} has no pan18650pf_la92_25degC.csv")
    c20 = np.genfromtxt(d / "pan18650pf_c20_ocv_25degC.csv", delimiter=",", names=True)
    dis = c20[c20["current_a"] > 0.1]
    grid = np.linspace(0, 1, 21)
    order = np.argsort(dis["soc_cc"])
    ocv = np.interp(grid, dis["soc_cc"][order], dis["voltage_v"][order])
    ocv = np.maximum.accumulate(ocv + np.arange(21) * 1e-6)
    base = EcmParams(capacity_ah=2.9973, ocv_soc=tuple(grid), ocv_v=tuple(ocv))
    train = _cell_series(d / "pan18650pf_la92_25degC.csv")
    test = _cell_series(d / "pan18650pf_us06_25degC.csv")
    ecm, _ = fit_ecm(train, base)
    _, m = compare_variants(train, ecm, n_max=1500, test=test, measure_cost=False)
    print(f"\n18650PF LA92→US06: persistence {m['persistence_rmse_mv']:.1f} mV, "
          f"ECM {m['ecm_rmse_mv']:.1f}, paper SVR {m['paper_svr_rmse_mv']:.1f}, "
          f"residual SVR {m['residual_svr_rmse_mv']:.1f}, "
          f"Nystroem {m['residual_nystroem_rmse_mv']:.1f}, chosen {m['residual_chosen']}")
    assert m["ecm_rmse_mv"] < 60.0
    assert min(m["residual_svr_rmse_mv"], m["ecm_rmse_mv"]) < m["persistence_rmse_mv"]
