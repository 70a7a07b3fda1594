"""Energy accounting, eq. 15: W = ∫U·I dt by the trapezoid rule, measured and predicted.

Where each power is measured (B.2): ``consumed`` is the bus load (motor controller +
auxiliaries, /power/bus U·I); ``solar`` is what the array's MPPT feeds the bus (/power/pv).
The battery supplies the difference.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

J_PER_KWH = 3.6e6


class Integrator:
    """Trapezoid integral of a power sampled at increasing times (J).

    A gap between two samples is not integrated: nobody knows what the power did there.
    A gap is a silence longer than ``gap_factor`` typical sample intervals (a running
    median-like estimate), at least ``min_gap_s`` and at most ``max_gap_s``. The time it
    covers is counted in ``gap_s``; :meth:`add` returns each stretch it did integrate, so
    the twin integrates its own power over exactly those (:class:`CoveredPower`).
    """

    __slots__ = ("_dt_s", "_p_w", "_t_s", "energy_j", "gap_factor", "gap_s", "max_gap_s",
                 "min_gap_s")

    def __init__(self, max_gap_s: float = 10.0, min_gap_s: float = 0.5,
                 gap_factor: float = 5.0) -> None:
        self.energy_j = 0.0
        self.gap_s = 0.0
        self._t_s: float | None = None
        self._p_w = 0.0
        self._dt_s: float | None = None  # typical sample interval
        self.max_gap_s = max_gap_s
        self.min_gap_s = min(min_gap_s, max_gap_s)
        self.gap_factor = gap_factor

    @property
    def gap_threshold_s(self) -> float:
        """A silence longer than this is a gap."""
        if self._dt_s is None:
            return self.max_gap_s
        return min(self.max_gap_s, max(self.min_gap_s, self.gap_factor * self._dt_s))

    def add(self, t_s: float, power_w: float) -> tuple[float, float] | None:
        """Add a sample; the stretch since the last one is integrated unless it is a gap.
        Returns that stretch (start, end), or None (a first, late or after-gap sample)."""
        span = None
        if self._t_s is not None:
            dt = t_s - self._t_s
            if dt <= 0:
                return None
            if dt > self.gap_threshold_s:
                self.gap_s += dt
            else:
                self.energy_j += 0.5 * (power_w + self._p_w) * dt
                span = (self._t_s, t_s)
                # a slow running estimate of the sample interval, robust to one outlier
                self._dt_s = dt if self._dt_s is None else \
                    self._dt_s + 0.05 * (min(dt, 2 * self._dt_s) - self._dt_s)
        self._t_s = t_s
        self._p_w = power_w
        return span

    @property
    def kwh(self) -> float:
        """Integral so far in kWh."""
        return self.energy_j / J_PER_KWH

    @property
    def last_t_s(self) -> float | None:
        """Time of the last sample."""
        return self._t_s


class CoveredPower:
    """The twin's power integrated over exactly the time the measurement integrated (J).

    The twin predicts one power per step interval (t₀, t₁]; the measured side reports
    each stretch it integrated. Records reach the twin in bunches (a starved DAQ delivers
    its blocks seconds after the other streams), so a stretch may come before or after the
    step that predicts it: both are kept ``horizon_s`` and matched whichever comes second.
    Deciding coverage at step time instead left out every late-delivered stretch on the
    twin's side only (−66 % on a starved demo run whose replay scored +0.3 %).
    """

    __slots__ = ("_pending", "_steps", "energy_j", "horizon_s", "unmatched_s")

    def __init__(self, horizon_s: float = 600.0) -> None:
        self._steps: deque[tuple[float, float, float]] = deque()  # (t0, t1, power W)
        self._pending: list[tuple[float, float]] = []  # covered, ahead of the last step
        self.energy_j = 0.0
        self.horizon_s = horizon_s
        self.unmatched_s = 0.0  # covered time no step predicted (before the first, holes)

    @property
    def kwh(self) -> float:
        """Integral so far in kWh."""
        return self.energy_j / J_PER_KWH

    def step(self, t0_s: float, t1_s: float, power_w: float) -> None:
        """The twin's power over (t0, t1]; stretches already covered there are integrated."""
        steps = self._steps
        steps.append((t0_s, t1_s, power_w))
        while steps[0][1] < t1_s - self.horizon_s:
            steps.popleft()
        pending, self._pending = self._pending, []
        for a, b in pending:
            if a < t0_s:  # a hole between steps (a skipped-ahead gap): nothing predicted
                self.unmatched_s += min(b, t0_s) - a
                a = t0_s
            hi = min(b, t1_s)
            if hi > a:
                self.energy_j += power_w * (hi - a)
            if b > t1_s:
                self._pending.append((max(a, t1_s), b))

    def covered(self, a_s: float, b_s: float) -> None:
        """The measurement integrated (a, b]: add the twin's power over it."""
        matched = 0.0
        for t0, t1, p in reversed(self._steps):
            if t1 <= a_s:
                break
            lo, hi = max(a_s, t0), min(b_s, t1)
            if hi > lo:
                self.energy_j += p * (hi - lo)
                matched += hi - lo
        end = self._steps[-1][1] if self._steps else a_s
        ahead = min(b_s, max(a_s, end))  # (a, ahead] is behind the newest step
        if b_s > ahead:
            self._pending.append((ahead, b_s))
        self.unmatched_s += max(0.0, (ahead - a_s) - matched)


def error_pct(twin_kwh: float, measured_kwh: float, min_kwh: float = 1e-3) -> float | None:
    """(twin − measured)/measured·100, or None while the measured value is trivial."""
    if abs(measured_kwh) < min_kwh:
        return None
    return (twin_kwh - measured_kwh) / measured_kwh * 100.0


@dataclass(frozen=True, slots=True)
class EnergySnapshot:
    """The four integrals at one instant (kWh)."""

    measured_consumed_kwh: float
    twin_consumed_kwh: float
    measured_solar_kwh: float
    twin_solar_kwh: float

    def minus(self, earlier: EnergySnapshot) -> EnergySnapshot:
        """Integrals over the interval since ``earlier``."""
        return EnergySnapshot(self.measured_consumed_kwh - earlier.measured_consumed_kwh,
                              self.twin_consumed_kwh - earlier.twin_consumed_kwh,
                              self.measured_solar_kwh - earlier.measured_solar_kwh,
                              self.twin_solar_kwh - earlier.twin_solar_kwh)

    def as_record(self, min_kwh: float = 1e-3) -> dict:
        """The six /twin/energy fields."""
        return {"measured_consumed_kwh": self.measured_consumed_kwh,
                "twin_consumed_kwh": self.twin_consumed_kwh,
                "measured_solar_kwh": self.measured_solar_kwh,
                "twin_solar_kwh": self.twin_solar_kwh,
                "consumed_error_pct": error_pct(self.twin_consumed_kwh,
                                                self.measured_consumed_kwh, min_kwh),
                "solar_error_pct": error_pct(self.twin_solar_kwh, self.measured_solar_kwh,
                                             min_kwh)}


class EnergyAccount:
    """Measured and predicted consumed/solar energy, with a snapshot at the warm-up mark."""

    __slots__ = (
        "_t0_s",
        "_warm",
        "measured_consumed",
        "measured_solar",
        "min_kwh",
        "twin_consumed",
        "twin_solar",
        "warmup_s",
    )

    def __init__(self, warmup_s: float = 300.0, min_kwh: float = 1e-3) -> None:
        self.measured_consumed = Integrator()
        self.twin_consumed = CoveredPower()
        self.measured_solar = Integrator()
        self.twin_solar = CoveredPower()
        self.warmup_s = warmup_s
        self.min_kwh = min_kwh
        self._t0_s: float | None = None
        self._warm: EnergySnapshot | None = None

    def snapshot(self) -> EnergySnapshot:
        """The four integrals now."""
        return EnergySnapshot(self.measured_consumed.kwh, self.twin_consumed.kwh,
                              self.measured_solar.kwh, self.twin_solar.kwh)

    def add_consumed(self, t_s: float, power_w: float) -> None:
        """One measured bus power sample (W)."""
        span = self.measured_consumed.add(t_s, power_w)
        if span is not None:
            self.twin_consumed.covered(*span)

    def add_solar(self, t_s: float, power_w: float) -> None:
        """One measured array power sample (W)."""
        span = self.measured_solar.add(t_s, power_w)
        if span is not None:
            self.twin_solar.covered(*span)

    def add_twin(self, t0_s: float, t1_s: float, consumed_w: float, solar_w: float) -> None:
        """The twin's predicted bus and array power over the step (t0, t1]."""
        self.twin_consumed.step(t0_s, t1_s, consumed_w)
        self.twin_solar.step(t0_s, t1_s, solar_w)

    def tick(self, t_s: float) -> None:
        """Called at each twin step: records the warm-up snapshot once it is reached."""
        if self._t0_s is None:
            self._t0_s = t_s
        if self._warm is None and t_s - self._t0_s >= self.warmup_s:
            self._warm = self.snapshot()

    def record(self) -> dict:
        """/twin/energy since the start."""
        return self.snapshot().as_record(self.min_kwh)

    def after_warmup(self) -> dict | None:
        """The same six fields over the time after the warm-up mark (None before it)."""
        if self._warm is None:
            return None
        return self.snapshot().minus(self._warm).as_record(self.min_kwh)
