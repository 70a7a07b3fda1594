"""Battery: Coulomb counting (eq. 7–8) and terminal voltage (eq. 9) on a 1RC ECM backbone.

u = OCV(SOC) − I·R0 − u1, with u1' = (R1·I − u1)/τ1 (discharge current positive). The
data-driven residual (:mod:`twin_runtime.svr`) is added on top of this backbone.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

# A generic Li-ion cell OCV(SOC) at 25 °C (SOC 0.0, 0.1, ... 1.0); scaled to the pack.
CELL_OCV_V: tuple[float, ...] = (3.00, 3.45, 3.55, 3.62, 3.68, 3.74, 3.82, 3.90, 3.98, 4.07,
                                 4.18)
CELL_NOMINAL_V = 3.6
# Panasonic NCR18650PF (2.9 Ah): the mean of the C/20 discharge and charge curves of
# Kollmeyer (2018), "Panasonic 18650PF Li-ion Battery Data", Mendeley Data,
# doi:10.17632/wykht8y7tg.1 (CC BY 4.0), at SOC 0, 0.05, ... 1 — the cell's public data
# sheet curve, which a team that built its pack of these cells would use.
NCR18650PF_OCV_V: tuple[float, ...] = (
    2.7131, 3.3138, 3.3708, 3.4398, 3.5003, 3.5443, 3.5774, 3.6070, 3.6383, 3.6743,
    3.7232, 3.7730, 3.8262, 3.8724, 3.9195, 3.9710, 4.0232, 4.0783, 4.1269, 4.1472,
    4.1852)
#: Cell OCV curves by name (``[twin.car] battery_cell``): (SOC grid, volts per cell).
CELL_OCV_TABLES: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {
    "generic": (tuple(k / 10 for k in range(11)), CELL_OCV_V),
    "ncr18650pf": (tuple(k / 20 for k in range(21)), NCR18650PF_OCV_V),
}
#: Ohmic resistance of one such cell at 25 °C, Ω (the order of an 18650 data sheet's
#: AC impedance): the prior of the pack's R0 before the resistance learner has seen steps.
CELL_R0_PRIOR_OHM = 0.035
CELL_CAPACITY_PRIOR_AH = 2.9


def _interp(x: float, xs: tuple[float, ...], ys: tuple[float, ...]) -> float:
    """ys at x by linear interpolation on increasing xs, clamped to the ends (the OCV
    table both ways: E(SOC) and, the table being monotonic, SOC(E))."""
    if x <= xs[0]:
        return ys[0]
    if x >= xs[-1]:
        return ys[-1]
    i = bisect_right(xs, x) - 1
    return ys[i] + (x - xs[i]) / (xs[i + 1] - xs[i]) * (ys[i + 1] - ys[i])


def capacity_ah(energy_kwh: float, nominal_voltage_v: float) -> float:
    """C_N in Ah from a capacity in kWh and the pack's nominal voltage (A.4)."""
    if nominal_voltage_v <= 0:
        raise ValueError("nominal voltage must be positive")
    return energy_kwh * 1000.0 / nominal_voltage_v


def soc_step(soc: float, current_a: float, dt_s: float, capacity_ah_: float,
             efficiency: float = 1.0) -> float:
    """Eq. 8 over one step: SOC − λ·I·Δt / C_N (I > 0 discharges)."""
    return soc - efficiency * current_a * dt_s / (3600.0 * capacity_ah_)


def coulomb_count(t_s: Sequence[float] | np.ndarray, current_a: Sequence[float] | np.ndarray,
                  soc0: float, capacity_ah_: float, efficiency: float = 1.0) -> np.ndarray:
    """Eq. 7–8 over a logged series by the trapezoid rule (exact for piecewise-linear I)."""
    t = np.asarray(t_s, float)
    i = np.asarray(current_a, float)
    if t.shape != i.shape:
        raise ValueError("t_s and current_a must have the same length")
    charge_as = np.concatenate(([0.0], np.cumsum(0.5 * (i[1:] + i[:-1]) * np.diff(t))))
    return soc0 - efficiency * charge_as / (3600.0 * capacity_ah_)


@dataclass(frozen=True, slots=True)
class EcmParams:
    """Pack-level 1RC equivalent circuit: OCV table, R0, R1, τ1, capacity and λ."""

    capacity_ah: float = capacity_ah(20.0, 96.0)
    ocv_soc: tuple[float, ...] = tuple(k / 10 for k in range(11))
    ocv_v: tuple[float, ...] = tuple(v * 96.0 / CELL_NOMINAL_V for v in CELL_OCV_V)
    r0_ohm: float = 0.05
    r1_ohm: float = 0.03
    tau1_s: float = 60.0
    coulombic_efficiency: float = 1.0
    r0_temp_coeff_per_k: float = -0.01  # R0 falls ~1 %/K as the pack warms (Arrhenius-like)

    def __post_init__(self) -> None:
        if len(self.ocv_soc) != len(self.ocv_v) or len(self.ocv_soc) < 2:
            raise ValueError("ocv_soc and ocv_v must have the same length (≥ 2)")
        if any(b <= a for a, b in zip(self.ocv_soc, self.ocv_soc[1:], strict=False)):
            raise ValueError("ocv_soc must be strictly ascending")
        if self.capacity_ah <= 0 or self.tau1_s <= 0:
            raise ValueError("capacity_ah and tau1_s must be positive")

    @classmethod
    def for_pack(cls, energy_kwh: float, nominal_voltage_v: float, **kw: float) -> EcmParams:
        """Defaults scaled to a pack of ``energy_kwh`` at ``nominal_voltage_v``."""
        scale = nominal_voltage_v / CELL_NOMINAL_V
        return cls(capacity_ah=capacity_ah(energy_kwh, nominal_voltage_v),
                   ocv_v=tuple(v * scale for v in CELL_OCV_V), **kw)

    @classmethod
    def for_cells(cls, series: int, capacity_ah_: float, cell: str = "generic"
                  ) -> EcmParams:
        """The pack as built: ``series`` cells of the named OCV curve, ``capacity_ah_``
        rated; R0 and R1 priors from one cell's typical values scaled by series/parallel."""
        soc, volts = CELL_OCV_TABLES[cell]
        parallel = max(capacity_ah_ / CELL_CAPACITY_PRIOR_AH, 1e-3)
        r0 = CELL_R0_PRIOR_OHM * series / parallel
        return cls(capacity_ah=capacity_ah_, ocv_soc=soc, ocv_v=tuple(v * series for v in volts),
                   r0_ohm=r0, r1_ohm=0.5 * r0, tau1_s=60.0)

    def ocv_slope(self, soc: float) -> float:
        """dE/dSOC (V per unit SOC) on the table segment holding ``soc``."""
        xs, ys = self.ocv_soc, self.ocv_v
        i = min(max(bisect_right(xs, soc) - 1, 0), len(xs) - 2)
        return (ys[i + 1] - ys[i]) / (xs[i + 1] - xs[i])

    def soc_of_ocv(self, ocv_v: float) -> float:
        """OCV⁻¹: the SOC whose open-circuit voltage is ``ocv_v`` (clamped to the table)."""
        return _interp(ocv_v, self.ocv_v, self.ocv_soc)

    def ocv(self, soc: float) -> float:
        """E(SOC) by linear interpolation (clamped)."""
        return _interp(soc, self.ocv_soc, self.ocv_v)

    def ocv_array(self, soc: np.ndarray) -> np.ndarray:
        """Vectorised :meth:`ocv`."""
        return np.interp(soc, self.ocv_soc, self.ocv_v)

    def r0(self, temperature_c: float = 25.0) -> float:
        """R(τ) of eq. 9: R0 with its temperature coefficient, never below 10 % of R0."""
        return self.r0_ohm * max(0.1, 1.0 + self.r0_temp_coeff_per_k * (temperature_c - 25.0))


@dataclass(frozen=True, slots=True)
class BatteryState:
    """SOC and the RC branch voltage u1."""

    soc: float
    u1_v: float = 0.0


def ecm_step(params: EcmParams, state: BatteryState, current_a: float, dt_s: float
             ) -> BatteryState:
    """Advance SOC (eq. 8) and the RC branch (exact for current held over the step)."""
    a = math.exp(-dt_s / params.tau1_s)
    u1 = state.u1_v * a + params.r1_ohm * (1.0 - a) * current_a
    soc = soc_step(state.soc, current_a, dt_s, params.capacity_ah, params.coulombic_efficiency)
    return BatteryState(soc, u1)


def terminal_voltage(params: EcmParams, state: BatteryState, current_a: float,
                     temperature_c: float = 25.0, r0_ohm: float | None = None) -> float:
    """Eq. 9 with polarisation: u = OCV(SOC) − I·R0(τ) − u1."""
    r0 = params.r0(temperature_c) if r0_ohm is None else r0_ohm
    return params.ocv(state.soc) - current_a * r0 - state.u1_v


def current_for_power(params: EcmParams, state: BatteryState, power_w: float,
                      temperature_c: float = 25.0, r0_ohm: float | None = None) -> float:
    """Battery current that delivers ``power_w`` at the terminals: I·(E − u1 − I·R0) = P.

    Returns the smaller root; beyond the pack's maximum power the current at P_max.
    """
    e = params.ocv(state.soc) - state.u1_v
    r0 = params.r0(temperature_c) if r0_ohm is None else r0_ohm
    if r0 <= 0:
        return power_w / e
    disc = e * e - 4.0 * r0 * power_w
    if disc < 0:
        return e / (2.0 * r0)
    return (e - math.sqrt(disc)) / (2.0 * r0)


def simulate_ecm(params: EcmParams, t_s: np.ndarray, current_a: np.ndarray, soc0: float,
                 temperature_c: np.ndarray | float = 25.0) -> tuple[np.ndarray, np.ndarray]:
    """(terminal voltage, SOC) over a logged current series (current held between samples)."""
    t = np.asarray(t_s, float)
    i = np.asarray(current_a, float)
    temp = np.broadcast_to(np.asarray(temperature_c, float), t.shape)
    v = np.empty_like(t)
    soc = np.empty_like(t)
    st = BatteryState(soc0)
    for k in range(len(t)):
        if k:
            st = ecm_step(params, st, float(i[k - 1]), float(t[k] - t[k - 1]))
        soc[k] = st.soc
        v[k] = terminal_voltage(params, st, float(i[k]), float(temp[k]))
    return v, soc


def lowpass(t_s: np.ndarray, x: np.ndarray, tau_s: float) -> np.ndarray:
    """First-order low-pass of a sampled series (exact for x held between samples)."""
    t = np.asarray(t_s, float)
    x = np.asarray(x, float)
    y = np.empty_like(x)
    acc = 0.0
    for k in range(len(x)):
        if k:
            a = math.exp(-(t[k] - t[k - 1]) / tau_s)
            acc = acc * a + (1.0 - a) * x[k - 1]
        y[k] = acc
    return y
