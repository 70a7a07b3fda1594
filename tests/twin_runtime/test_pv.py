"""The single-diode PV law: pvlib as the solver oracle, hand cases, datasheet sanity."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from twin_runtime.pv import (
    C_TO_K,
    PAPER_CONSTANTS,
    ArrayParams,
    CellParams,
    array_current,
    cell_temperature,
    mpp,
    photocurrent,
    saturation_current,
)

T_REF = 298.15


def _oracle_args(array: ArrayParams, g: float | np.ndarray, t: float | np.ndarray
                 ) -> tuple[object, object, float, float, object]:
    """Eq. 2 by hand → pvlib's arguments: m·I_ph, m·I_0, R_s, ∞, n·A·k·T/q.

    See docs/TWIN.md, "PV array" (pvlib as the test oracle).
    """
    c, m = array.cell, array.m_parallel
    il = m * photocurrent(c, g, t)
    i0 = m * saturation_current(c, t)
    nvt = array.n_series * c.ideality * c.k_j_k * np.asarray(t) / c.q_c
    return il, i0, array.r_s_array_ohm, math.inf, nvt


ARRAYS = [ArrayParams(), ArrayParams.from_area(5.0), ArrayParams(cell=PAPER_CONSTANTS),
          ArrayParams(CellParams(r_s_ohm=0.0), n_series=40, m_parallel=2)]


@pytest.mark.parametrize("array", ARRAYS)
def test_current_matches_pvlib_i_from_v(array: ArrayParams) -> None:
    pvsystem = pytest.importorskip("pvlib.pvsystem")
    rng = np.random.default_rng(1)
    g = rng.uniform(50, 1100, 200)
    t = rng.uniform(280, 345, 200)
    voc = array.n_series * array.cell.v_oc_v
    v = rng.uniform(0, 1.05 * voc, 200)
    il, i0, rs, rsh, nvt = _oracle_args(array, g, t)
    want = pvsystem.i_from_v(v, il, i0, rs, rsh, nvt, method="lambertw")
    got = array_current(array, v, g, t)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)
    for k in range(0, 200, 17):  # the scalar path agrees with the vector one
        assert array_current(array, float(v[k]), float(g[k]), float(t[k])) == pytest.approx(
            got[k], rel=1e-10, abs=1e-10)


@pytest.mark.parametrize("array", ARRAYS)
def test_mpp_matches_pvlib_singlediode(array: ArrayParams) -> None:
    pvsystem = pytest.importorskip("pvlib.pvsystem")
    rng = np.random.default_rng(2)
    g = rng.uniform(20, 1100, 300)
    t = rng.uniform(280, 345, 300)
    out = pvsystem.singlediode(*_oracle_args(array, g, t), method="lambertw")
    p, v, i = mpp(array, g, t)
    np.testing.assert_allclose(p, out["p_mp"], rtol=1e-9)
    np.testing.assert_allclose(v, out["v_mp"], rtol=1e-6)
    np.testing.assert_allclose(i, out["i_mp"], rtol=1e-6)
    for k in range(0, 300, 29):
        ps, vs, is_ = mpp(array, float(g[k]), float(t[k]))
        assert ps == pytest.approx(p[k], rel=1e-10)
        assert vs * is_ == pytest.approx(ps, rel=1e-12)


def test_open_and_short_circuit_by_hand() -> None:
    cell = CellParams()
    a = ArrayParams(cell, n_series=96, m_parallel=2)
    # At the reference, I_rs was derived from V_oc: zero current at n·V_oc.
    assert array_current(a, 96 * cell.v_oc_v, 1000.0, T_REF) == pytest.approx(0.0, abs=1e-9)
    # Short circuit: R_s·I_sc ≪ V_oc, so I ≈ m·I_sc.
    assert array_current(a, 0.0, 1000.0, T_REF) == pytest.approx(2 * 6.48, rel=1e-6)
    vt = cell.ideality * cell.k_j_k * T_REF / cell.q_c
    assert cell.i_rs_a == pytest.approx(6.48 / math.expm1(0.724 / vt))
    # Eq. 2 by hand at 50 °C, 500 W/m².
    t = 323.15
    assert photocurrent(cell, 500.0, t) == pytest.approx((0.00226 * 25 + 6.48) * 0.5)
    c = cell.q_c * cell.e_g_ev / (cell.ideality * cell.k_j_k)
    assert saturation_current(cell, t) == pytest.approx(
        cell.i_rs_a * (t / T_REF) ** 3 * math.exp(c * (1 / T_REF - 1 / t)))


def test_stc_power_of_a_96_cell_string_is_the_datasheet_360_w() -> None:
    p, v, _ = mpp(ArrayParams(n_series=96), 1000.0, T_REF)
    assert p == pytest.approx(360.0, rel=0.03)
    assert v == pytest.approx(60.6, rel=0.05)  # datasheet V_mp
    assert mpp(ArrayParams(cell=PAPER_CONSTANTS), 1000.0, T_REF)[0] == pytest.approx(360, rel=0.03)


def test_paper_constants_are_the_papers() -> None:
    c = PAPER_CONSTANTS
    assert (c.q_c, c.k_j_k, c.ideality, c.alpha_sc_a_k, c.e_g_ev) == (
        1.6e-19, 1.38e-23, 1.2, 1.06e-5, 1.1)
    assert CellParams().q_c == 1.602176634e-19


def test_temperature_coefficients_have_the_right_sign() -> None:
    a = ArrayParams()
    p25 = mpp(a, 1000.0, T_REF)[0]
    p50 = mpp(a, 1000.0, T_REF + 25)[0]
    assert p50 < p25
    gamma = (p50 / p25 - 1) / 25
    # %/K of a c-Si module, with the paper's I_0 form (docs/TWIN.md, "PV array")
    assert -0.006 < gamma < -0.001
    assert photocurrent(a.cell, 1000.0, 330.0) > photocurrent(a.cell, 1000.0, 300.0)
    voc = [a.n_series * a.cell.v_oc_v]
    for t in (310.0, 330.0):  # V_oc falls with temperature
        lo, hi = 0.0, 100.0
        for _ in range(60):
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if array_current(a, mid, 1000.0, t) > 0 else (lo, mid)
        voc.append(lo)
    assert voc[0] > voc[1] > voc[2]


@settings(max_examples=60, deadline=None)
@given(st.floats(0.0, 1200.0), st.floats(0.1, 300.0), st.floats(270.0, 350.0))
def test_mpp_is_monotonic_in_irradiance(g: float, dg: float, t: float) -> None:
    a = ArrayParams.from_area(5.0)
    assert mpp(a, g + dg, t)[0] > mpp(a, g, t)[0]


@settings(max_examples=60, deadline=None)
@given(st.floats(1.0, 1200.0), st.floats(270.0, 350.0), st.floats(0.0, 1.0))
def test_mpp_is_the_maximum_of_the_curve(g: float, t: float, frac: float) -> None:
    a = ArrayParams()
    p, _, _ = mpp(a, g, t)
    v_other = frac * a.n_series * a.cell.v_oc_v
    assert v_other * array_current(a, v_other, g, t) <= p * (1 + 1e-12)


def test_no_light_means_no_power_and_no_exception() -> None:
    a = ArrayParams()
    for g in (0.0, -10.0):
        assert mpp(a, g, 300.0) == (0.0, 0.0, 0.0)
        assert photocurrent(a.cell, g, 300.0) == 0.0
        assert array_current(a, 10.0, g, 300.0) <= 0.0  # a dark diode
    p, _, _ = mpp(a, np.array([0.0, -1.0, 500.0]), 300.0)
    assert p[0] == p[1] == 0.0 and p[2] > 0


def test_faiman_cell_temperature() -> None:
    assert cell_temperature(0.0, 22.0, 0.3) == 22.0
    still = cell_temperature(800.0, 22.0, 0.0)
    assert still == pytest.approx(22 + 800 / 25)
    moving = cell_temperature(800.0, 22.0, 0.3, road_speed_m_s=11.1)
    assert 22 < moving < still
    arr = cell_temperature(np.array([0.0, 800.0]), 22.0, 0.3, road_speed_m_s=11.1)
    assert arr[1] == pytest.approx(moving)
    pvlib_temperature = pytest.importorskip("pvlib.temperature")
    assert moving == pytest.approx(pvlib_temperature.faiman(800.0, 22.0, 11.4))
    assert C_TO_K == 273.15
