"""State of charge of the pack: started from its open-circuit voltage, Coulomb-counted on
the measured battery current (eq. 7–8), and corrected towards OCV⁻¹ of the voltage by a
scalar Kalman filter (docs/TWIN.md, "State of charge").

The start: over the first ``window_s`` of the drive the (voltage, battery current) samples
are fitted by V = E₀ − I·R (a ridge fit, R pulled to its prior when the current does not
vary), so a car that pulls away at once still gets its OCV; at rest the fit is the rest
voltage itself. The source says which it was, or that it could not (no voltage, or one
outside the pack's OCV range).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from twin_runtime.battery import EcmParams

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

    __slots__ = ("_counted_as", "_samples", "_t0_s", "corrections", "ecm", "initial_soc",
                 "quiet_after_s", "quiet_s", "r0_prior_ohm", "sigma_cell_v", "soc", "start",
                 "var", "window_s")

    def __init__(self, ecm: EcmParams, *, initial_soc: float | None = None,
                 window_s: float = 5.0, sigma_cell_v: float = 0.015,
                 series_cells: int | None = None, quiet_after_s: float = 120.0) -> None:
        self.ecm = ecm
        self.initial_soc = initial_soc
        self.window_s = window_s
        # voltage model error per pack (≈ 15 mV a cell: R, RC and curve errors)
        cells = series_cells or max(1, round(ecm.ocv_v[len(ecm.ocv_v) // 2] / 3.7))
        self.sigma_cell_v = sigma_cell_v * cells
        self.r0_prior_ohm = ecm.r0_ohm
        self._samples: list[tuple[float, float, float]] = []  # (v, i, speed)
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
        if t_s - self._t0_s <= self.window_s:
            self._samples.append((voltage_v, current_a, speed_m_s))

    def provisional(self) -> None:
        """Before the window closes: OCV⁻¹ of the first sample, IR-compensated by the prior R."""
        if self.start is not None or not self._samples:
            return
        v, i, _ = self._samples[0]
        self.soc = self.ecm.soc_of_ocv(v + i * self.r0_prior_ohm)
        self.soc -= self._counted_as / (3600.0 * self.ecm.capacity_ah)

    def ready(self, t_s: float) -> bool:
        """True once the start window is over (then :meth:`finish_start` may run)."""
        return self.start is None and self._t0_s is not None and t_s - self._t0_s > self.window_s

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
        r_prior = self.r0_prior_ohm
        sv, sb = 0.05, max(r_prior, 1e-3)  # V per sample; R prior ±100 %
        # ridge normal equations for (E0, R) in V = E0 − I·R
        s1 = s_i = s_ii = s_v = s_iv = 0.0
        for v, i, _ in self._samples:
            s1 += 1.0
            s_i += i
            s_ii += i * i
            s_v += v
            s_iv += i * v
        w = 1.0 / sv**2
        a11, a12, a22 = w * s1, -w * s_i, w * s_ii + 1.0 / sb**2
        b1, b2 = w * s_v, -w * s_iv + r_prior / sb**2
        det = a11 * a22 - a12 * a12
        e0 = (b1 * a22 - a12 * b2) / det
        r = (a11 * b2 - a12 * b1) / det
        var_e0 = a22 / det
        ocv = self.ecm.ocv_v
        if not 0.97 * ocv[0] <= e0 <= 1.03 * ocv[-1]:
            return SocStart(0.5, 0.3, "unknown", f"start voltage {e0:.1f} V outside the "
                            f"pack's OCV range {ocv[0]:.1f}–{ocv[-1]:.1f} V")
        soc = self.ecm.soc_of_ocv(e0)
        slope = max(self.ecm.ocv_slope(soc), 1e-3)
        i_max = max(abs(i) for _, i, _ in self._samples)
        moving = max(sp for _, _, sp in self._samples) > 0.5
        rest = i_max < 0.02 * self.ecm.capacity_ah and not moving
        # the fit's own spread, the voltage model's, and the curve's (2 % of SOC)
        sigma = math.sqrt(var_e0 / slope**2 + (self.sigma_cell_v / slope) ** 2 + 0.01**2)
        if rest:
            return SocStart(soc, sigma, "rest_ocv", f"{n} samples at rest, E0 {e0:.2f} V")
        return SocStart(soc, sigma, "loaded_ocv",
                        f"not at rest (up to {i_max:.1f} A): E0 {e0:.2f} V = V + I·R, "
                        f"R fitted {r * 1e3:.0f} mΩ over {n} samples")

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
