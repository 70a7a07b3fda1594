"""The paper's single-diode PV cell and array model (eq. 1–3), MPP and cell temperature.

Pure physics on floats or numpy arrays, no I/O. The array law is eq. 3 of the paper
(shunt resistance → ∞) with the paper's eq. 2 for the photocurrent and the saturation
current, including the ideality factor ``A`` in the exponent of ``I_0``'s temperature
term (docs/TWIN.md, "PV array"; pvlib's De Soto form has no ``A`` there).

Scalars take a pure-Python path (a few µs per call); numpy arrays are solved element-wise
with the same iteration, vectorised.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import overload

import numpy as np
from numpy.typing import NDArray

Q_CODATA_C = 1.602176634e-19
K_CODATA_J_K = 1.380649e-23
C_TO_K = 273.15
_EXP_MAX = 700.0  # keeps exp() finite far beyond V_oc

FloatArray = NDArray[np.float64]
ArrayLike = float | FloatArray


@dataclass(frozen=True, slots=True)
class CellParams:
    """One cell of the single-diode model (eq. 1–2), with its physical constants.

    Defaults are the SunPower SPR-X22-360 per-cell values of the CEC database (docs/TWIN.md,
    "PV array"):
    I_sc, V_oc and α_sc from the datasheet, the CEC fit's ideality 1.09, and a series
    resistance of 5 mΩ per cell chosen so that a 96-cell string gives the datasheet's
    360 W at STC with R_sh = ∞ (the CEC fit's 0.57 mΩ + 210 Ω shunt loss lumped into
    R_s). ``i_rs_a`` is derived from V_oc and I_sc at the reference when not given.
    """

    i_sc_a: float = 6.48
    v_oc_v: float = 0.724
    alpha_sc_a_k: float = 0.00226
    ideality: float = 1.09
    e_g_ev: float = 1.121
    r_s_ohm: float = 0.005
    t_ref_k: float = 298.15
    g_ref_w_m2: float = 1000.0
    q_c: float = Q_CODATA_C
    k_j_k: float = K_CODATA_J_K
    i_rs_a: float | None = None
    # q/(A·k): used in every exponent; derived, not a parameter.
    q_over_ak: float = field(default=0.0, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.i_sc_a <= 0 or self.v_oc_v <= 0 or self.ideality <= 0 or self.r_s_ohm < 0:
            raise ValueError(f"non-physical cell parameters: {self!r}")
        q_over_ak = self.q_c / (self.ideality * self.k_j_k)
        object.__setattr__(self, "q_over_ak", q_over_ak)
        if self.i_rs_a is None:
            # Open circuit at the reference: I = 0, so R_s drops out of eq. 1.
            i_rs = self.i_sc_a / math.expm1(q_over_ak * self.v_oc_v / self.t_ref_k)
            object.__setattr__(self, "i_rs_a", i_rs)

    @property
    def thermal_voltage_ref_v(self) -> float:
        """A·k·T_r/q of one cell, volts."""
        return self.t_ref_k / self.q_over_ak


# The paper's own numbers (§3.2.1): rounded q and k, A = 1.2, E_g = 1.1 eV and
# α = 1.06e-5 A/K — the latter ~200× too small for a real cell, probably a per-cm² value
# quoted as per cell (docs/TWIN.md, "PV array"). R_s re-chosen so the 96-cell string still
# gives ~360 W.
PAPER_CONSTANTS = CellParams(alpha_sc_a_k=1.06e-5, ideality=1.2, e_g_ev=1.1,
                             r_s_ohm=0.0033, q_c=1.6e-19, k_j_k=1.38e-23)


@dataclass(frozen=True, slots=True)
class ArrayParams:
    """``m_parallel`` strings of ``n_series`` identical cells (eq. 3)."""

    cell: CellParams = CellParams()
    n_series: int = 96
    m_parallel: int = 1

    def __post_init__(self) -> None:
        if self.n_series < 1 or self.m_parallel < 1:
            raise ValueError(f"array needs n_series ≥ 1 and m_parallel ≥ 1: {self!r}")

    @property
    def r_s_array_ohm(self) -> float:
        """The array's equivalent series resistance, (n/m)·R_s,cell (docs/TWIN.md, "PV array")."""
        return self.n_series / self.m_parallel * self.cell.r_s_ohm

    @property
    def cells(self) -> int:
        """Number of cells in the array."""
        return self.n_series * self.m_parallel

    @classmethod
    def from_area(cls, area_m2: float, cell_area_m2: float = 0.0153, m_parallel: int = 3,
                  cell: CellParams = CellParams()) -> ArrayParams:
        """As many 125 mm semi-square cells (153 cm²) as fit, in ``m_parallel`` strings."""
        n_series = int(area_m2 / cell_area_m2 / m_parallel)
        return cls(cell=cell, n_series=max(1, n_series), m_parallel=m_parallel)


@overload
def photocurrent(cell: CellParams, g_w_m2: float, t_cell_k: float) -> float: ...
@overload
def photocurrent(cell: CellParams, g_w_m2: FloatArray, t_cell_k: ArrayLike) -> FloatArray: ...
@overload
def photocurrent(cell: CellParams, g_w_m2: ArrayLike, t_cell_k: FloatArray) -> FloatArray: ...
def photocurrent(cell: CellParams, g_w_m2: ArrayLike, t_cell_k: ArrayLike) -> ArrayLike:
    """Eq. 2: I_ph = [α·(T − T_r) + I_sc]·G/G_ref of one cell; 0 for G ≤ 0."""
    if isinstance(g_w_m2, np.ndarray) or isinstance(t_cell_k, np.ndarray):
        g = np.maximum(np.asarray(g_w_m2, dtype=float), 0.0)
        t = np.asarray(t_cell_k, dtype=float)
        return (cell.alpha_sc_a_k * (t - cell.t_ref_k) + cell.i_sc_a) * g / cell.g_ref_w_m2
    if g_w_m2 <= 0:
        return 0.0
    return (cell.alpha_sc_a_k * (t_cell_k - cell.t_ref_k) + cell.i_sc_a) * g_w_m2 / cell.g_ref_w_m2


@overload
def saturation_current(cell: CellParams, t_cell_k: float) -> float: ...
@overload
def saturation_current(cell: CellParams, t_cell_k: FloatArray) -> FloatArray: ...
def saturation_current(cell: CellParams, t_cell_k: ArrayLike) -> ArrayLike:
    """Eq. 2 in the paper's form: I_0 = I_rs·(T/T_r)³·exp[q·E_g/(A·k)·(1/T_r − 1/T)].

    Note the ideality factor A in the exponent (the De Soto model has none there): it
    makes V_oc less temperature-sensitive than real cells (docs/TWIN.md, "PV array").
    """
    assert cell.i_rs_a is not None
    c = cell.q_over_ak * cell.e_g_ev  # q·E_g/(A·k), E_g in volts (eV per q), so q·E_g in J
    tr = cell.t_ref_k
    if isinstance(t_cell_k, np.ndarray):
        t = np.asarray(t_cell_k, dtype=float)
        return cell.i_rs_a * (t / tr) ** 3 * np.exp(c * (1.0 / tr - 1.0 / t))
    return cell.i_rs_a * (t_cell_k / tr) ** 3 * math.exp(c * (1.0 / tr - 1.0 / t_cell_k))


def _array_terms(array: ArrayParams, g: float, t: float) -> tuple[float, float, float, float]:
    """(m·I_ph, m·I_0, R_s array, n·A·k·T/q) of eq. 3 for scalars."""
    c = array.cell
    m = array.m_parallel
    return (m * photocurrent(c, g, t), m * saturation_current(c, t), array.r_s_array_ohm,
            array.n_series * t / c.q_over_ak)


def _current_scalar(v: float, il: float, i0: float, rs: float, nvt: float) -> float:
    """Newton on eq. 3 for one voltage, started right of the root (monotone convergence)."""
    i = il + i0  # f(i) ≤ 0 here for every v, and f is concave decreasing in i
    exp = math.exp
    for _ in range(100):
        x = (v + i * rs) / nvt
        e = exp(x if x < _EXP_MAX else _EXP_MAX)
        f = il - i0 * (e - 1.0) - i
        d = i0 * e * rs / nvt + 1.0
        step = f / d
        i += step
        if -1e-12 <= step <= 1e-12 or abs(step) <= 1e-13 * abs(i):
            break
    return i


@overload
def array_current(array: ArrayParams, v: float, g: float, t_cell_k: float) -> float: ...
@overload
def array_current(array: ArrayParams, v: ArrayLike, g: ArrayLike,
                  t_cell_k: ArrayLike) -> ArrayLike: ...
def array_current(array: ArrayParams, v: ArrayLike, g: ArrayLike, t_cell_k: ArrayLike) -> ArrayLike:
    """Eq. 3 solved for the array current I at terminal voltage ``v`` (Newton).

    Negative beyond V_oc (the diode conducts more than the light gives); at G ≤ 0 the
    array is a dark diode (I ≤ 0 for V ≥ 0).
    """
    if not any(isinstance(x, np.ndarray) for x in (v, g, t_cell_k)):
        il, i0, rs, nvt = _array_terms(array, float(g), float(t_cell_k))  # type: ignore[arg-type]
        return _current_scalar(float(v), il, i0, rs, nvt)  # type: ignore[arg-type]
    vv, gg, tt = np.broadcast_arrays(np.asarray(v, float), np.asarray(g, float),
                                     np.asarray(t_cell_k, float))
    c, m = array.cell, array.m_parallel
    il = m * photocurrent(c, np.asarray(gg, float), tt)
    i0 = m * saturation_current(c, np.asarray(tt, float))
    rs = array.r_s_array_ohm
    nvt = array.n_series * tt / c.q_over_ak
    i = il + i0
    for _ in range(100):
        x = np.minimum((vv + i * rs) / nvt, _EXP_MAX)
        e = np.exp(x)
        step = (il - i0 * (e - 1.0) - i) / (i0 * e * rs / nvt + 1.0)
        i = i + step
        if np.all(np.abs(step) <= 1e-12 + 1e-13 * np.abs(i)):
            break
    return i


def _mpp_scalar(il: float, i0: float, rs: float, nvt: float) -> tuple[float, float, float]:
    """Max of P over the diode voltage u = V + I·R_s, where I(u) is explicit.

    I = I_L + I_0 − I_0·e^(u/nVt), V = u − R_s·I; Newton on dP/du = 0 from the classic
    V_mp ≈ V_oc − nVt·ln(1 + V_oc/nVt) guess.
    """
    if il <= 0.0:
        return 0.0, 0.0, 0.0
    exp = math.exp
    uoc = nvt * math.log1p(il / i0)
    u = uoc - nvt * math.log1p(uoc / nvt)
    for _ in range(50):
        e = exp(u / nvt)
        i = il + i0 - i0 * e
        dd = i0 * e / nvt  # −dI/du
        vv = u - rs * i
        dp = (1.0 + rs * dd) * i - vv * dd
        d2p = dd / nvt * (rs * i - vv) - 2.0 * dd * (1.0 + rs * dd)
        step = dp / d2p
        u -= step
        if u > uoc:
            u = uoc
        if -1e-12 <= step <= 1e-12:
            break
    e = exp(u / nvt)
    i = il + i0 - i0 * e
    vv = u - rs * i
    return vv * i, vv, i


@overload
def mpp(array: ArrayParams, g: float, t_cell_k: float) -> tuple[float, float, float]: ...
@overload
def mpp(array: ArrayParams, g: ArrayLike,
        t_cell_k: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]: ...
def mpp(array: ArrayParams, g: ArrayLike, t_cell_k: ArrayLike
        ) -> tuple[float, float, float] | tuple[FloatArray, FloatArray, FloatArray]:
    """Maximum power point of eq. 3: ``(p_w, v_mp, i_mp)``; zeros where G ≤ 0."""
    if not isinstance(g, np.ndarray) and not isinstance(t_cell_k, np.ndarray):
        return _mpp_scalar(*_array_terms(array, float(g), float(t_cell_k)))
    gg, tt = np.broadcast_arrays(np.asarray(g, float), np.asarray(t_cell_k, float))
    c, m = array.cell, array.m_parallel
    il = m * photocurrent(c, np.asarray(gg, float), tt)
    i0 = m * saturation_current(c, np.asarray(tt, float))
    rs = array.r_s_array_ohm
    nvt = array.n_series * tt / c.q_over_ak
    lit = il > 0.0
    il_s = np.where(lit, il, 1.0)  # dummy light where dark; results masked below
    uoc = nvt * np.log1p(il_s / i0)
    u = uoc - nvt * np.log1p(uoc / nvt)
    for _ in range(50):
        e = np.exp(u / nvt)
        i = il_s + i0 - i0 * e
        dd = i0 * e / nvt
        vv = u - rs * i
        dp = (1.0 + rs * dd) * i - vv * dd
        d2p = dd / nvt * (rs * i - vv) - 2.0 * dd * (1.0 + rs * dd)
        step = dp / d2p
        u = np.minimum(u - step, uoc)
        if np.all(np.abs(step) <= 1e-12):
            break
    e = np.exp(u / nvt)
    i = np.where(lit, il_s + i0 - i0 * e, 0.0)
    vv = np.where(lit, u - rs * i, 0.0)
    return vv * i, vv, i


@overload
def cell_temperature(g_w_m2: float, t_air_c: float, wind_m_s: float,
                     road_speed_m_s: float = 0.0, u0: float = 25.0,
                     u1: float = 6.84) -> float: ...
@overload
def cell_temperature(g_w_m2: ArrayLike, t_air_c: ArrayLike, wind_m_s: ArrayLike,
                     road_speed_m_s: ArrayLike = 0.0, u0: float = 25.0,
                     u1: float = 6.84) -> ArrayLike: ...
def cell_temperature(g_w_m2: ArrayLike, t_air_c: ArrayLike, wind_m_s: ArrayLike,
                     road_speed_m_s: ArrayLike = 0.0, u0: float = 25.0,
                     u1: float = 6.84) -> ArrayLike:
    """Steady-state cell temperature in **°C** by Faiman: T_air + G/(u0 + u1·airflow).

    Airflow over a car's deck is the road speed plus the wind speed (a magnitude: over a
    closed loop head- and tailwind average out to about this). u0 = 25 W/(m²K) and
    u1 = 6.84 W·s/(m³K) are pvlib's defaults. Irradiance below zero counts as zero.
    Add :data:`C_TO_K` for the kelvin the other functions take.
    """
    if any(isinstance(x, np.ndarray) for x in (g_w_m2, t_air_c, wind_m_s, road_speed_m_s)):
        g = np.maximum(np.asarray(g_w_m2, float), 0.0)
        air = np.abs(np.asarray(road_speed_m_s, float)) + np.abs(np.asarray(wind_m_s, float))
        return np.asarray(t_air_c, float) + g / (u0 + u1 * air)
    g = max(float(g_w_m2), 0.0)  # type: ignore[arg-type]
    air = abs(float(road_speed_m_s)) + abs(float(wind_m_s))  # type: ignore[arg-type]
    return float(t_air_c) + g / (u0 + u1 * air)  # type: ignore[arg-type]
