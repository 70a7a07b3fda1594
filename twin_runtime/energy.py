"""Energy accounting, eq. 15: W = ∫U·I dt by the trapezoid rule, measured and predicted.

Where each power is measured (B.2): ``consumed`` is the bus load (motor controller +
auxiliaries, /power/bus U·I); ``solar`` is what the array's MPPT feeds the bus (/power/pv).
The battery supplies the difference.
"""

from __future__ import annotations

from dataclasses import dataclass

J_PER_KWH = 3.6e6


class Integrator:
    """Trapezoid integral of a power sampled at increasing times (J).

    A gap between two samples is not integrated: nobody knows what the power did there.
    A gap is a silence longer than ``gap_factor`` typical sample intervals (a running
    median-like estimate), at least ``min_gap_s`` and at most ``max_gap_s``. The time it
    covers is counted in ``gap_s``, and the twin leaves the same stretch out of its own
    integral (:meth:`skip`), so measured and predicted energy cover the same time.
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

    def add(self, t_s: float, power_w: float) -> None:
        """Add a sample; the stretch since the last one is integrated unless it is a gap."""
        if self._t_s is not None:
            dt = t_s - self._t_s
            if dt <= 0:
                return
            if dt > self.gap_threshold_s:
                self.gap_s += dt
            else:
                self.energy_j += 0.5 * (power_w + self._p_w) * dt
                # a slow running estimate of the sample interval, robust to one outlier
                self._dt_s = dt if self._dt_s is None else \
                    self._dt_s + 0.05 * (min(dt, 2 * self._dt_s) - self._dt_s)
        self._t_s = t_s
        self._p_w = power_w

    def skip(self, t_s: float, power_w: float) -> None:
        """Move to ``t_s`` without integrating the stretch since the last sample."""
        if self._t_s is not None and t_s > self._t_s:
            self.gap_s += t_s - self._t_s
        self._t_s = t_s
        self._p_w = power_w

    def covers(self, t_s: float) -> bool:
        """True when the last sample is recent enough that the stretch up to ``t_s`` is
        integrated once the next sample comes."""
        return self._t_s is not None and t_s - self._t_s <= self.gap_threshold_s

    @property
    def kwh(self) -> float:
        """Integral so far in kWh."""
        return self.energy_j / J_PER_KWH

    @property
    def last_t_s(self) -> float | None:
        """Time of the last sample."""
        return self._t_s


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
        # The twin's own samples never gap: what it leaves out it says with skip().
        self.measured_consumed = Integrator()
        self.twin_consumed = Integrator(max_gap_s=float("inf"), gap_factor=float("inf"))
        self.measured_solar = Integrator()
        self.twin_solar = Integrator(max_gap_s=float("inf"), gap_factor=float("inf"))
        self.warmup_s = warmup_s
        self.min_kwh = min_kwh
        self._t0_s: float | None = None
        self._warm: EnergySnapshot | None = None

    def snapshot(self) -> EnergySnapshot:
        """The four integrals now."""
        return EnergySnapshot(self.measured_consumed.kwh, self.twin_consumed.kwh,
                              self.measured_solar.kwh, self.twin_solar.kwh)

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
