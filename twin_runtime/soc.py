"""State of charge of the pack: started from its open-circuit voltage, Coulomb-counted on
the measured battery current (eq. 7–8), and corrected towards OCV⁻¹ of the voltage by a
scalar Kalman filter (docs/TWIN.md, "State of charge").

The start: the first seconds of (voltage, battery current) samples are fitted by
V = E₀ − slope·ΔSOC − I·R₀ − u₁, with ΔSOC what was counted since the first sample and u₁
the RC branch (R₁, τ₁) driven by the measured current from relaxed at the first sample
(the gateway powers up with the car). It is a ridge fit, R₀ and R₁ pulled to their priors
when the current does not vary, so a car that pulls away at once still gets its OCV; at
rest the fit is the rest voltage itself. The window is ``window_s`` (5 s) and grows, up to
``max_window_s`` (60 s), until the fit alone pins the SOC to ``fit_sigma`` (half a point):
a current that hardly varies leaves R₀ and E₀ tied (sweep-007: 6.4–7.8 A over 5 s, the fit
±1.3 points), the pull-away that follows separates them. Without the branch a current
rising over the window read its charging as resistance (E₀ 0.18 V high there, 1.5 points).
The source says which it was, or that it could not (no voltage, or one outside the pack's
OCV range).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from twin_runtime.battery import EcmParams
from twin_runtime.cell_ecm import linear_recurrence

#: Sources of the initial SOC, as /twin/params ``soc_initial_source`` reports them.
SOURCES = ("configured", "rest_ocv", "loaded_ocv", "unknown")


@dataclass(frozen=True, slots=True)
class SocStart:
    """The initial SOC, its standard deviation, where it came from, and why."""

    soc: float
    sigma: float
    source: str
    detail: str


class SocEstimator:
    """SOC with its variance: :meth:`sample` during the start window, then :meth:`count`
    every step and :meth:`correct` where the voltage carries information."""

    __slots__ = ("_counted_as", "_next_check_s", "_samples", "_t0_s", "corrections", "ecm",
                 "fit_sigma", "initial_soc", "max_window_s", "quiet_after_s", "quiet_s",
                 "r0_prior_ohm", "sigma_cell_v", "soc", "start", "var", "window_s")

    def __init__(self, ecm: EcmParams, *, initial_soc: float | None = None,
                 window_s: float = 5.0, max_window_s: float = 60.0, fit_sigma: float = 0.005,
                 sigma_cell_v: float = 0.015, series_cells: int | None = None,
                 quiet_after_s: float = 120.0) -> None:
        self.ecm = ecm
        self.initial_soc = initial_soc
        self.window_s = window_s
        self.max_window_s = max(max_window_s, window_s)
        self.fit_sigma = fit_sigma
        self._next_check_s = -math.inf
        # voltage model error per pack (≈ 15 mV a cell: R, RC and curve errors)
        cells = series_cells or max(1, round(ecm.ocv_v[len(ecm.ocv_v) // 2] / 3.7))
        self.sigma_cell_v = sigma_cell_v * cells
        self.r0_prior_ohm = ecm.r0_ohm
        self._samples: list[tuple[float, float, float, float]] = []  # (t, v, i, speed)
        self._t0_s: float | None = None
        self._counted_as = 0.0
        self.start: SocStart | None = None
        self.soc = 0.5 if initial_soc is None else initial_soc
        self.var = 0.3**2
        self.corrections = 0
        # the voltage shows the OCV only after the RC branch has settled at a low current
        self.quiet_after_s = quiet_after_s
        self.quiet_s = 0.0
        if initial_soc is not None:
            self._begin(SocStart(initial_soc, 0.02, "configured", "[twin.car] initial_soc"))

    @property
    def sigma(self) -> float:
        """Standard deviation of the SOC estimate."""
        return math.sqrt(max(self.var, 0.0))

    def sample(self, t_s: float, voltage_v: float, current_a: float, speed_m_s: float) -> None:
        """One bus sample (battery current, discharge positive) of the start window."""
        if self.start is not None:
            return
        if self._t0_s is None:
            self._t0_s = t_s
        if t_s - self._t0_s <= self.max_window_s:
            self._samples.append((t_s, voltage_v, current_a, speed_m_s))

    def provisional(self) -> None:
        """Before the window closes: OCV⁻¹ of the first sample, IR-compensated by the prior R."""
        if self.start is not None or not self._samples:
            return
        _, v, i, _ = self._samples[0]
        self.soc = self.ecm.soc_of_ocv(v + i * self.r0_prior_ohm)
        self.soc -= self._counted_as / (3600.0 * self.ecm.capacity_ah)

    def ready(self, t_s: float) -> bool:
        """True once the start window is over (then :meth:`finish_start` may run): after
        ``window_s`` once the fit pins SOC to ``fit_sigma`` (checked once a second), at
        ``max_window_s`` whatever it says."""
        if self.start is not None or self._t0_s is None:
            return False
        elapsed = t_s - self._t0_s
        if elapsed <= self.window_s:
            return False
        if elapsed > self.max_window_s:
            return True
        if t_s < self._next_check_s:
            return False
        self._next_check_s = t_s + 1.0
        e0, _, _, var_e0 = self._ridge_fit()
        return math.sqrt(var_e0) <= self.fit_sigma * self._slope_at(e0)

    def finish_start(self) -> SocStart:
        """Fit the start window's samples and set SOC (minus what was counted since)."""
        s = self._fit_start()
        self._begin(s)
        return s

    def _begin(self, s: SocStart) -> None:
        self.start = s
        self.soc = s.soc - self._counted_as / (3600.0 * self.ecm.capacity_ah)
        self.var = s.sigma**2

    def _fit_start(self) -> SocStart:
        if not self._samples:
            return SocStart(0.5, 0.3, "unknown", "no bus voltage in the first "
                            f"{self.window_s:g} s")
        n = len(self._samples)
        e0, r0, r1, var_e0 = self._ridge_fit()
        ocv = self.ecm.ocv_v
        if not 0.97 * ocv[0] <= e0 <= 1.03 * ocv[-1]:
            return SocStart(0.5, 0.3, "unknown", f"start voltage {e0:.1f} V outside the "
                            f"pack's OCV range {ocv[0]:.1f}–{ocv[-1]:.1f} V")
        soc = self.ecm.soc_of_ocv(e0)
        slope = self._slope_at(e0)
        i_max = max(abs(i) for _, _, i, _ in self._samples)
        moving = max(sp for _, _, _, sp in self._samples) > 0.5
        rest = i_max < 0.02 * self.ecm.capacity_ah and not moving
        # the fit's own spread, the voltage model's, the curve's (2 % of SOC), and the
        # branch's start: relaxed is assumed, anything up to I·R1 charged is possible
        unrelaxed_v = abs(self._samples[0][2]) * max(r1, 0.0) / math.sqrt(12.0)
        sigma = math.sqrt((var_e0 + unrelaxed_v**2) / slope**2
                          + (self.sigma_cell_v / slope) ** 2 + 0.01**2)
        if rest:
            return SocStart(soc, sigma, "rest_ocv", f"{n} samples at rest, E0 {e0:.2f} V")
        return SocStart(soc, sigma, "loaded_ocv",
                        f"not at rest (up to {i_max:.1f} A): E0 {e0:.2f} V = V + I·R0 + u1, "
                        f"R0 fitted {r0 * 1e3:.0f} mΩ, R1 {r1 * 1e3:.0f} mΩ (τ1 "
                        f"{self.ecm.tau1_s:.0f} s) over {n} samples")

    def _slope_at(self, e0_v: float) -> float:
        """dOCV/dSOC at the SOC whose OCV is ``e0_v`` (floored: flat curves read as 1 mV)."""
        return max(self.ecm.ocv_slope(self.ecm.soc_of_ocv(e0_v)), 1e-3)

    def _ridge_fit(self) -> tuple[float, float, float, float]:
        """(E0, R0, R1, var E0) of V + slope·ΔSOC = E0 − I·R0 − R1·x, x the current
        low-passed by τ1 from zero at the first sample, ΔSOC counted from it (the slope at
        the fitted E0, one refinement); R0 and R1 each pulled to their prior ±100 %."""
        t = np.array([r[0] for r in self._samples])
        v = np.array([r[1] for r in self._samples])
        i = np.array([r[2] for r in self._samples])
        dt = np.maximum(np.diff(t), 0.0)
        a = np.exp(-dt / self.ecm.tau1_s)
        x = linear_recurrence(a, (1.0 - a) * i[:-1])  # the branch's current, from zero
        per_as = self.ecm.coulombic_efficiency / (3600.0 * self.ecm.capacity_ah)
        counted = np.concatenate(([0.0], np.cumsum(i[:-1] * dt))) * per_as  # SOC since
        sv = 0.05  # V per sample
        priors = (max(self.r0_prior_ohm, 1e-4), max(self.ecm.r1_ohm, 1e-4))
        design = np.column_stack([np.ones_like(i), -i, -x])
        h = design.T @ design / sv**2
        h[1, 1] += 1.0 / priors[0] ** 2
        h[2, 2] += 1.0 / priors[1] ** 2
        slope = 0.0
        for _ in range(2):
            b = design.T @ (v + slope * counted) / sv**2
            b[1] += 1.0 / priors[0]
            b[2] += 1.0 / priors[1]
            e0, r0, r1 = np.linalg.solve(h, b)
            slope = self._slope_at(float(e0))
        return float(e0), float(r0), float(r1), float(np.linalg.inv(h)[0, 0])

    def count(self, current_a: float, dt_s: float, q_per_s: float = 1e-5**2) -> None:
        """Eq. 8 on the measured battery current (discharge positive)."""
        self._counted_as += current_a * dt_s
        quiet = abs(current_a) <= max(0.05 * self.ecm.capacity_ah, 1.0)
        self.quiet_s = self.quiet_s + dt_s if quiet else 0.0
        self.soc -= self.ecm.coulombic_efficiency * current_a * dt_s / (
            3600.0 * self.ecm.capacity_ah)
        self.var += q_per_s * dt_s + (1e-3 * abs(current_a) * dt_s
                                      / (3600.0 * self.ecm.capacity_ah)) ** 2

    def correct(self, voltage_v: float, current_a: float, u1_v: float, r0_ohm: float
                ) -> float | None:
        """Kalman update on V = OCV(SOC) − I·R0 − u1 once the current has been low for
        ``quiet_after_s`` (under load R0, R1 and τ1 are estimates, and their errors would
        read as SOC); returns the innovation (V), or None when no update was made."""
        if self.start is None or self.quiet_s < self.quiet_after_s:
            return None
        h = self.ecm.ocv_slope(self.soc)
        pred = self.ecm.ocv(self.soc) - current_a * r0_ohm - u1_v
        innov = voltage_v - pred
        # the model's error grows with the current and the polarisation: R0, R1 and τ1 are
        # estimates (each off by tens of % on a pack it has not seen)
        r_var = (self.sigma_cell_v**2 + (abs(current_a) * (r0_ohm + self.ecm.r1_ohm)) ** 2
                 + u1_v**2)
        s = h * h * self.var + r_var
        k = self.var * h / s
        self.soc += k * innov
        self.var *= 1.0 - k * h
        self.corrections += 1
        return innov
