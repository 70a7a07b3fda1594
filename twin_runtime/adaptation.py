"""On-line adaptation: gated, bounded recursive least squares with forgetting.

Three learners, each exposing its value, its variance and how many updates it accepted:
the lumped road-load force (N; rolling, stray, surface and unmodelled drag lumped, because
they cannot be told apart at constant speed), the lux→W/m² factor (lux per W/m²), and the
battery's ohmic resistance (docs/TWIN.md, "On-line adaptation").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class Rls:
    """RLS with forgetting factor ``lam``, bounded covariance and clipped θ.

    ``p_max`` caps the covariance: a scalar caps its trace, a vector caps each parameter's
    variance (rows and columns rescaled, which keeps P positive definite). Bounding it keeps
    the gain finite when the data carry no information (openpilot's lesson, C.10); the
    bounds keep θ physical whatever the data say. ``clip_sigma`` (optional) limits each
    innovation to that many running standard deviations of the residual (Huber-like), so
    one unmodelled transient cannot throw the estimate across its range.
    """

    __slots__ = ("clip_sigma", "hi", "lam", "lo", "p", "p_max", "raw", "resid_var", "theta",
                 "updates")

    def __init__(self, theta0: np.ndarray | list[float], p0: float | np.ndarray, lam: float,
                 p_max: float | np.ndarray | list[float], lo: np.ndarray | list[float],
                 hi: np.ndarray | list[float], clip_sigma: float | None = None,
                 resid_var0: float = 1.0) -> None:
        if not 0.9 <= lam <= 1.0:
            raise ValueError(f"forgetting factor must lie in [0.9, 1], got {lam}")
        self.theta = np.asarray(theta0, float).copy()
        self.raw = self.theta.copy()
        n = self.theta.shape[0]
        self.p = np.eye(n) * p0 if np.ndim(p0) == 0 else np.asarray(p0, float).copy()
        self.lam = lam
        self.p_max = np.asarray(p_max, float)
        self.lo = np.asarray(lo, float)
        self.hi = np.asarray(hi, float)
        self.clip_sigma = clip_sigma
        self.resid_var = resid_var0
        self.updates = 0

    def update(self, x: np.ndarray | list[float], y: float, weight: float = 1.0) -> float:
        """One measurement y ≈ θ·x; returns the prior residual y − θ·x."""
        x = np.asarray(x, float)
        px = self.p @ x
        denom = self.lam / weight + float(x @ px)
        k = px / denom
        resid = y - float(self.raw @ x)
        used = resid
        if self.clip_sigma is not None:
            lim = self.clip_sigma * float(np.sqrt(self.resid_var))
            used = min(lim, max(-lim, resid))
            self.resid_var += 0.02 * (min(resid * resid, 25.0 * self.resid_var)
                                      - self.resid_var)
        # the estimator runs unconstrained (its covariance stays consistent); users read
        # the bounded value
        self.raw = self.raw + k * used
        self.theta = np.clip(self.raw, self.lo, self.hi)
        self.p = (self.p - np.outer(k, px)) / self.lam
        if self.p_max.ndim == 0:
            tr = float(np.trace(self.p))
            if tr > self.p_max:
                self.p *= self.p_max / tr
        else:
            d = np.diag(self.p)
            over = d > self.p_max
            if over.any():
                scale = np.where(over, np.sqrt(self.p_max / np.maximum(d, 1e-300)), 1.0)
                self.p = self.p * np.outer(scale, scale)
        self.updates += 1
        return resid


class ScalarRls:
    """The 1-parameter case of :class:`Rls` in plain floats (a few µs per update)."""

    __slots__ = ("hi", "lam", "lo", "p", "p_max", "theta", "updates")

    def __init__(self, theta0: float, p0: float, lam: float, p_max: float, lo: float,
                 hi: float) -> None:
        if not 0.9 <= lam <= 1.0:
            raise ValueError(f"forgetting factor must lie in [0.9, 1], got {lam}")
        if not lo <= theta0 <= hi:
            raise ValueError(f"initial value {theta0} outside its bounds [{lo}, {hi}]")
        self.theta, self.p, self.lam, self.p_max = theta0, p0, lam, p_max
        self.lo, self.hi = lo, hi
        self.updates = 0

    def update(self, x: float, y: float) -> float:
        """One measurement y ≈ θ·x; returns the prior residual."""
        px = self.p * x
        k = px / (self.lam + x * px)
        resid = y - self.theta * x
        self.theta = min(self.hi, max(self.lo, self.theta + k * resid))
        self.p = min(self.p_max, (self.p - k * px) / self.lam)
        self.updates += 1
        return resid


@dataclass(frozen=True, slots=True)
class AdaptationConfig:
    """Switches, gates and bounds of the three learners."""

    road_load: bool = True
    lux_factor: bool = True
    battery_resistance: bool = True
    forgetting: float = 0.998
    min_speed_m_s: float = 3.0
    max_abs_accel_m_s2: float = 1.0
    max_abs_grade_rad: float = 0.03
    road_load_bounds_n: tuple[float, float] = (0.0, 800.0)
    road_load_p0: float = 60.0**2
    torque_loss_bounds: tuple[float, float] = (0.0, 1.0)
    torque_loss_p0: float = 0.15**2
    torque_loss_at_start: bool = False
    cornering_factor_bounds: tuple[float, float] = (0.2, 3.0)
    cornering_p0: float = 0.5**2
    lux_bounds: tuple[float, float] = (50.0, 250.0)
    lux_min: float = 2000.0
    lux_clip: float = 65535.0
    pv_min_power_w: float = 30.0
    resistance_bounds_ohm: tuple[float, float] = (0.001, 1.0)
    min_current_step_a: float = 2.0


class RoadLoadLearner:
    """Lumped force F₀ (N), torque-squared loss k, cornering factor c, wind direction.

    Predicted motor input P = (F₀ + F_known + c·F_corner + F_wind)·v/η(T, ω) + k·T², with
    F_known the modelled aero (v² + w²/2), grade and inertia forces, F_corner the tyre-slip
    drag of C.2 and F_wind = ρ·C_dA·v·w·(a·cos ψ + b·sin ψ) the heading-dependent part of
    the drag for a wind from the unknown direction atan2(b, a) (ψ = course over ground).
    RLS on y = P_measured − F_known·v/η with x = [v/η, T², F_corner·v/η,
    ρC_dA·v·w·cos ψ·v/η, ρC_dA·v·w·sin ψ·v/η]. F₀ absorbs rolling, stray and surface; k
    the part of the copper and controller losses the efficiency map gets wrong; c the
    unknown tyre cornering stiffness; (a, b) the wind direction, seen as a once-per-lap
    residual. For the first ``secondary_after`` accepted intervals only F₀ learns (the
    other variances are held at zero): start-up transients must not be explained by the
    structure terms. At steady cruise on a straight the regressors are collinear and the
    bounded covariance keeps the estimates where they are.
    Gated on speed, moderate |a| and grade, and positive drive power (no braking).
    """

    __slots__ = ("cfg", "p0", "prior", "prior_sigma", "rls", "secondary_after")

    def __init__(self, f0_n: float, cfg: AdaptationConfig, torque_loss_w_nm2: float = 0.0,
                 cornering_factor: float = 1.0, secondary_after: int = 60) -> None:
        lo, hi = cfg.road_load_bounds_n
        self.cfg = cfg
        k_lo, k_hi = cfg.torque_loss_bounds
        c_lo, c_hi = cfg.cornering_factor_bounds
        self.p0 = np.array([cfg.road_load_p0, cfg.torque_loss_p0, cfg.cornering_p0, 0.25, 0.25])
        theta0 = [min(hi, max(lo, f0_n)), min(k_hi, max(k_lo, torque_loss_w_nm2)),
                  min(c_hi, max(c_lo, cornering_factor)), 0.0, 0.0]
        p_start = np.diag([cfg.road_load_p0, cfg.torque_loss_p0 if cfg.torque_loss_at_start
                           else 0.0, 0.0, 0.0, 0.0])
        self.rls = Rls(theta0, p_start, cfg.forgetting, self.p0, [lo, k_lo, c_lo, -1.0, -1.0],
                       [hi, k_hi, c_hi, 1.0, 1.0], clip_sigma=3.0, resid_var0=200.0**2)
        self.secondary_after = secondary_after
        self.prior = np.array(theta0, float)
        self.prior_sigma = np.array([np.inf, 0.1, 0.5, 0.5, 0.5])

    @property
    def value_n(self) -> float:
        """Current estimate of F₀."""
        return float(self.rls.theta[0])

    @property
    def torque_loss_w_nm2(self) -> float:
        """Current k of the k·T² loss correction."""
        return float(self.rls.theta[1])

    @property
    def cornering_factor(self) -> float:
        """Current multiplier c on the modelled cornering drag."""
        return float(self.rls.theta[2])

    @property
    def wind_components(self) -> tuple[float, float]:
        """(a, b): cosine and sine of the learned wind direction, scaled by confidence."""
        return float(self.rls.theta[3]), float(self.rls.theta[4])

    @property
    def sigma_n(self) -> float:
        """Standard deviation of F₀ from the (bounded) covariance."""
        return float(np.sqrt(max(self.rls.p[0, 0], 0.0)))

    def gate(self, speed_m_s: float, accel_m_s2: float, grade_rad: float,
             drive_power_w: float) -> bool:
        """True when this instant carries information about the road load."""
        return self.gate_reason(speed_m_s, accel_m_s2, grade_rad, drive_power_w) is None

    def gate_reason(self, speed_m_s: float, accel_m_s2: float, grade_rad: float,
                    drive_power_w: float) -> str | None:
        """Why this instant is skipped (``slow``, ``accelerating``, ``grade``, ``braking``),
        or None when it carries information about the road load."""
        c = self.cfg
        if speed_m_s <= c.min_speed_m_s:
            return "slow"
        if abs(accel_m_s2) >= c.max_abs_accel_m_s2:
            return "accelerating"
        if abs(grade_rad) >= c.max_abs_grade_rad:
            return "grade"
        if drive_power_w <= 0.0:
            return "braking"
        return None

    def update(self, p_measured_w: float, p_known_w: float, v_over_eta: float,
               torque_nm: float, corner_n: float, wind_cos_n: float = 0.0,
               wind_sin_n: float = 0.0) -> float:
        """Feed one interval (``wind_*_n`` = ρC_dA·v·w·cos/sin ψ); returns the residual (W)."""
        if self.rls.updates == self.secondary_after:  # release the structure terms
            # and re-open F₀: what it learnt alone (start-up, the first bends) holds the
            # loss error the structure terms now explain; a collapsed variance would keep
            # that error in F₀ for many minutes and push k below its bound
            self.rls.p = np.diag(self.p0)
        t2 = torque_nm * torque_nm if torque_nm > 0 else 0.0
        resid = self.rls.update([v_over_eta, t2, corner_n * v_over_eta,
                                 wind_cos_n * v_over_eta, wind_sin_n * v_over_eta],
                                p_measured_w - p_known_w)
        if self.rls.updates > self.secondary_after:
            self._pull_to_prior()
        return resid

    def _pull_to_prior(self) -> None:
        """A weak pseudo-observation of each structure term at its prior (openpilot's
        bounded learner, C.10): a term the data barely see (cornering at low speed, a
        wind the lap does not reveal) stays near its prior instead of wandering to a
        bound, where the clipped value and the estimator's own disagree and bias the
        prediction; a term the data see is not held back."""
        rls = self.rls
        scale = max(float(np.sqrt(rls.resid_var)), 1.0)  # W: the residual's σ
        for j in range(1, 5):
            r = (self.prior_sigma[j] / scale) ** 2
            pj = rls.p[:, j].copy()
            gain = pj / (r + pj[j])
            rls.raw = rls.raw + gain * (self.prior[j] - rls.raw[j])
            rls.p = rls.p - np.outer(gain, pj)
        rls.theta = np.clip(rls.raw, rls.lo, rls.hi)


class LuxFactorLearner:
    """The illuminance-per-irradiance factor K (lux per W/m²), calibrated on PV power.

    Since P_pv ≈ s·G = s·lux/K for the modelled slope s = dP/dG, RLS estimates g = 1/K from
    y = P_measured, x = s·lux; gated on unclipped, bright (unshaded) readings and real power.
    """

    __slots__ = ("cfg", "rls")

    def __init__(self, k_lux_per_w_m2: float, cfg: AdaptationConfig) -> None:
        lo, hi = cfg.lux_bounds
        k = min(hi, max(lo, k_lux_per_w_m2))
        self.cfg = cfg
        # θ = 1/K; its variance in (m²/W per lux)² — start at ±30 % of the prior
        self.rls = ScalarRls(1.0 / k, (0.3 / k) ** 2, cfg.forgetting, (0.5 / lo) ** 2,
                             1.0 / hi, 1.0 / lo)

    @property
    def k_lux_per_w_m2(self) -> float:
        """Current K."""
        return 1.0 / self.rls.theta

    def clipped(self, lux: float) -> bool:
        """The sensor is at (or within 0.5 % of) its ceiling: the reading is a lower bound."""
        return lux >= self.cfg.lux_clip * 0.995

    def gate(self, lux: float, pv_power_w: float) -> bool:
        """Unclipped, bright enough to be unshaded, and the array really producing."""
        return self.gate_reason(lux, pv_power_w) is None

    def gate_reason(self, lux: float, pv_power_w: float) -> str | None:
        """Why a reading is skipped (``clipped``, ``dark``, ``pv_low``), or None."""
        if self.clipped(lux):
            return "clipped"
        if lux <= self.cfg.lux_min:
            return "dark"
        if pv_power_w <= self.cfg.pv_min_power_w:
            return "pv_low"
        return None

    def update(self, lux: float, slope_w_per_w_m2: float, pv_power_w: float) -> float:
        """Feed one (lux, dP/dG, P_measured) triple; returns the prior residual (W)."""
        return self.rls.update(slope_w_per_w_m2 * lux, pv_power_w)


class ResistanceLearner:
    """Battery ohmic resistance R and an OCV offset E₀: V = E_model + E₀ − I·R.

    Two-parameter RLS; only updated on current changes ≥ ``min_current_step_a`` between
    steps, where R is observable (a constant current cannot separate R from the offset).
    """

    __slots__ = ("_last_i", "cfg", "rls")

    def __init__(self, r0_ohm: float, cfg: AdaptationConfig) -> None:
        lo, hi = cfg.resistance_bounds_ohm
        self.cfg = cfg
        p0 = [25.0, r0_ohm**2 + 1e-4]
        self.rls = Rls([0.0, min(hi, max(lo, r0_ohm))], np.diag(p0), cfg.forgetting, p0,
                       [-30.0, lo], [30.0, hi], clip_sigma=4.0, resid_var0=1.0)
        self._last_i: float | None = None

    @property
    def r_ohm(self) -> float:
        """Current R estimate."""
        return float(self.rls.theta[1])

    @property
    def offset_v(self) -> float:
        """Current OCV offset E₀."""
        return float(self.rls.theta[0])

    def gate_reason(self, current_a: float) -> str | None:
        """Why R would not learn from this sample (``first_sample``, ``current_step_small``:
        only the offset tracks then), or None when the current step makes R observable."""
        if self._last_i is None:
            return "first_sample"
        if abs(current_a - self._last_i) < self.cfg.min_current_step_a:
            return "current_step_small"
        return None

    def update(self, e_model_v: float, current_a: float, v_measured: float) -> float | None:
        """Feed one sample; returns the prior residual (V) or None when gated out."""
        last, self._last_i = self._last_i, current_a
        y = v_measured - e_model_v
        if last is None:
            return None
        if abs(current_a - last) < self.cfg.min_current_step_a:
            # offset only: track E₀ with R held (1-D projection of the same RLS)
            resid = y - self.offset_v + current_a * self.r_ohm
            self.rls.raw[0] = self.offset_v + 0.02 * resid
            self.rls.theta[0] = float(np.clip(self.rls.raw[0], -30.0, 30.0))
            return resid
        return self.rls.update([1.0, -current_a], y)
