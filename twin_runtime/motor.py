"""Hub motor: throttle → torque (eq. 4), power and current (eq. 5), efficiency η(T, ω) (eq. 6).

The efficiency comes from a bilinear look-up table when a map is known (fitted from logged
motor data by :func:`fit_efficiency_map`), otherwise from a physical loss model (copper,
eddy, windage and a constant controller loss; docs/TWIN.md, "The models, and what the paper
left open").
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

MAX_TORQUE_NM = 80.0
DEAD_BAND = 0.02


def torque_from_throttle(beta: float, max_torque_nm: float = MAX_TORQUE_NM) -> float:
    """Eq. 4: T = 80·β for 0.02 ≤ β ≤ 1, 0 below the dead band (β clipped to [0, 1])."""
    if beta < DEAD_BAND:
        return 0.0
    return max_torque_nm * min(beta, 1.0)


def throttle_from_torque(torque_nm: float, max_torque_nm: float = MAX_TORQUE_NM) -> float:
    """Inverse of eq. 4 for a non-negative torque demand (0 inside the dead band)."""
    beta = torque_nm / max_torque_nm
    if beta < DEAD_BAND:
        return 0.0
    return min(beta, 1.0)


@dataclass(frozen=True, slots=True)
class LossModel:
    """P_loss(T, ω) = 3R·(T/(3·K_t))² + k_e·ω² + k_w·ω³ + P_0.

    Defaults: the CSIRO in-wheel kit's sheet (R 0.0757 Ω, K_t 0.39 Nm/A per phase, 2.6 W eddy
    and 2.1 W windage at 111 rad/s) with K_t doubled for the 80 Nm motor, plus 15 W controller
    (docs/TWIN.md, "The models, and what the paper left open", **Motor**).
    """

    r_phase_ohm: float = 0.0757
    kt_nm_a: float = 0.78
    k_eddy_w_s2: float = 2.6 / 111.0**2
    k_windage_w_s3: float = 2.1 / 111.0**3
    p0_w: float = 15.0

    def loss_w(self, torque_nm: float, omega_rad_s: float) -> float:
        """Power lost at torque ``torque_nm`` and speed ``omega_rad_s``."""
        i = torque_nm / (3.0 * self.kt_nm_a)
        w = abs(omega_rad_s)
        return (3.0 * self.r_phase_ohm * i * i + self.k_eddy_w_s2 * w * w
                + self.k_windage_w_s3 * w * w * w + self.p0_w)

    def efficiency(self, torque_nm: float, omega_rad_s: float) -> float:
        """η = P_out / (P_out + P_loss) when motoring; a floor of 0.05 near zero power."""
        p_out = abs(torque_nm * omega_rad_s)
        if p_out <= 0.0:
            return 0.05
        return max(0.05, p_out / (p_out + self.loss_w(torque_nm, omega_rad_s)))


@dataclass(frozen=True, slots=True, eq=False)
class EfficiencyMap:
    """η on a grid: ``eta[i][j]`` at ``torque_nm[i]``, ``omega_rad_s[j]`` (both ascending)."""

    torque_nm: tuple[float, ...]
    omega_rad_s: tuple[float, ...]
    eta: tuple[tuple[float, ...], ...]

    def __post_init__(self) -> None:
        nt, nw = len(self.torque_nm), len(self.omega_rad_s)
        if nt < 2 or nw < 2:
            raise ValueError("efficiency map needs at least 2 torque and 2 speed points")
        if len(self.eta) != nt or any(len(row) != nw for row in self.eta):
            raise ValueError(f"efficiency map eta must be {nt}×{nw}")
        if any(b <= a for a, b in zip(self.torque_nm, self.torque_nm[1:], strict=False)) or any(
                b <= a for a, b in zip(self.omega_rad_s, self.omega_rad_s[1:], strict=False)):
            raise ValueError("efficiency map axes must be strictly ascending")
        if any(not (0.0 < e <= 1.0) for row in self.eta for e in row):
            raise ValueError("efficiency map values must lie in (0, 1]")

    @classmethod
    def from_arrays(cls, torque_nm: Sequence[float], omega_rad_s: Sequence[float],
                    eta: np.ndarray | Sequence[Sequence[float]]) -> EfficiencyMap:
        """Build from arrays (any sequence types)."""
        return cls(tuple(float(x) for x in torque_nm), tuple(float(x) for x in omega_rad_s),
                   tuple(tuple(float(e) for e in row) for row in np.asarray(eta, float)))

    def __call__(self, torque_nm: float, omega_rad_s: float) -> float:
        """Bilinear interpolation of η, clamped to the grid's edges (eq. 6)."""
        ti, tf = _locate(self.torque_nm, abs(torque_nm))
        wi, wf = _locate(self.omega_rad_s, abs(omega_rad_s))
        e = self.eta
        top = e[ti][wi] * (1.0 - wf) + e[ti][wi + 1] * wf
        bot = e[ti + 1][wi] * (1.0 - wf) + e[ti + 1][wi + 1] * wf
        return top * (1.0 - tf) + bot * tf


def _locate(axis: tuple[float, ...], x: float) -> tuple[int, float]:
    """Cell index and fraction of ``x`` on ``axis``, clamped to the ends."""
    if x <= axis[0]:
        return 0, 0.0
    if x >= axis[-1]:
        return len(axis) - 2, 1.0
    i = bisect_right(axis, x) - 1
    return i, (x - axis[i]) / (axis[i + 1] - axis[i])


def default_map(loss: LossModel | None = None, max_torque_nm: float = MAX_TORQUE_NM,
                max_omega_rad_s: float = 130.0) -> EfficiencyMap:
    """A table sampled from the physical loss model (what the twin uses before any fit)."""
    loss = loss or LossModel()
    t_axis = np.linspace(0.0, max_torque_nm, 17)
    w_axis = np.linspace(0.0, max_omega_rad_s, 14)
    eta = [[loss.efficiency(max(t, 0.5), max(w, 0.5)) for w in w_axis] for t in t_axis]
    return EfficiencyMap.from_arrays(t_axis, w_axis, eta)


@dataclass(frozen=True, slots=True)
class MotorPoint:
    """One operating point: shaft torque/speed, mechanical and electrical power, current."""

    torque_nm: float
    omega_rad_s: float
    p_out_w: float
    p_in_w: float
    efficiency: float
    current_a: float


@dataclass(frozen=True, slots=True)
class Motor:
    """The hub motor with its efficiency source; ``regen`` enables negative torque recovery."""

    efficiency_map: EfficiencyMap | None = None
    loss: LossModel = LossModel()
    max_torque_nm: float = MAX_TORQUE_NM
    regen: bool = False

    def efficiency(self, torque_nm: float, omega_rad_s: float) -> float:
        """η(T, ω) from the map if there is one, else from the loss model."""
        if self.efficiency_map is not None:
            return self.efficiency_map(torque_nm, omega_rad_s)
        return self.loss.efficiency(torque_nm, omega_rad_s)

    def operate(self, torque_nm: float, omega_rad_s: float, bus_voltage_v: float) -> MotorPoint:
        """Eq. 5–6: P_out = T·ω, P_in = P_out/η (motoring), I = P_in/U.

        Negative torque is braking: with ``regen`` P_in = P_out·η (negative), else 0 W
        (the paper models no regeneration; friction brakes take the energy).
        """
        p_out = torque_nm * omega_rad_s
        eta = self.efficiency(torque_nm, omega_rad_s)
        if p_out >= 0.0:
            p_in = p_out / eta if p_out > 0.0 else 0.0
        else:
            p_in = p_out * eta if self.regen else 0.0
        current = p_in / bus_voltage_v if bus_voltage_v > 0 else 0.0
        return MotorPoint(torque_nm, omega_rad_s, p_out, p_in, eta, current)

    def input_power_w(self, torque_nm: float, omega_rad_s: float) -> float:
        """Electrical input only (the hot path of the twin step)."""
        p_out = torque_nm * omega_rad_s
        if p_out > 0.0:
            return p_out / self.efficiency(torque_nm, omega_rad_s)
        if p_out < 0.0 and self.regen:
            return p_out * self.efficiency(torque_nm, omega_rad_s)
        return 0.0


def fit_efficiency_map(torque_nm: Sequence[float] | np.ndarray,
                       omega_rad_s: Sequence[float] | np.ndarray,
                       p_in_w: Sequence[float] | np.ndarray, *,
                       torque_axis: Sequence[float] | None = None,
                       omega_axis: Sequence[float] | None = None,
                       min_count: int = 3, floor: float = 0.5,
                       prior: EfficiencyMap | None = None) -> EfficiencyMap:
    """Re-fit η(T, ω) from logged motor data (torque, speed, electrical input power).

    Samples are binned to the nearest grid node; each node takes the ratio of summed output
    to summed input power (robust to noise on single samples). Nodes with fewer than
    ``min_count`` samples keep the prior map's value (default: the loss model's map);
    every value is floored at ``floor`` and capped at 0.995.
    """
    t = np.abs(np.asarray(torque_nm, float))
    w = np.abs(np.asarray(omega_rad_s, float))
    p = np.asarray(p_in_w, float)
    if not (t.shape == w.shape == p.shape):
        raise ValueError("torque, omega and p_in must have the same length")
    prior = prior or default_map()
    t_axis = np.asarray(torque_axis if torque_axis is not None else prior.torque_nm, float)
    w_axis = np.asarray(omega_axis if omega_axis is not None else prior.omega_rad_s, float)
    ok = (p > 1.0) & (t * w > 1.0) & np.isfinite(p) & np.isfinite(t) & np.isfinite(w)
    t, w, p = t[ok], w[ok], p[ok]
    ti = np.clip(np.searchsorted(t_axis, t), 0, len(t_axis) - 1)
    ti_lo = np.clip(ti - 1, 0, len(t_axis) - 1)
    ti = np.where(np.abs(t_axis[ti_lo] - t) < np.abs(t_axis[ti] - t), ti_lo, ti)
    wi = np.clip(np.searchsorted(w_axis, w), 0, len(w_axis) - 1)
    wi_lo = np.clip(wi - 1, 0, len(w_axis) - 1)
    wi = np.where(np.abs(w_axis[wi_lo] - w) < np.abs(w_axis[wi] - w), wi_lo, wi)
    shape = (len(t_axis), len(w_axis))
    out_sum = np.zeros(shape)
    in_sum = np.zeros(shape)
    count = np.zeros(shape, int)
    np.add.at(out_sum, (ti, wi), t * w)
    np.add.at(in_sum, (ti, wi), p)
    np.add.at(count, (ti, wi), 1)
    eta = np.array([[prior(tt, ww) for ww in w_axis] for tt in t_axis])
    filled = count >= min_count
    eta[filled] = out_sum[filled] / in_sum[filled]
    eta = np.clip(eta, floor, 0.995)
    return EfficiencyMap.from_arrays(t_axis, w_axis, eta)


def wheel_speed_rad_s(speed_m_s: float, wheel_radius_m: float) -> float:
    """ω = v / r for a direct-drive hub motor."""
    return speed_m_s / wheel_radius_m


def rpm_to_rad_s(rpm: float) -> float:
    """Revolutions per minute → rad/s."""
    return rpm * 2.0 * math.pi / 60.0
