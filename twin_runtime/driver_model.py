"""Driver model for forward simulation: a PI controller from speed error to throttle/brake.

Output u ∈ [−1, 1]: u ≥ 0 is the throttle β of eq. 4, u < 0 a brake demand (fraction of the
maximum brake force). Integrator anti-windup by clamping (conditional integration).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class PiGains:
    """Proportional gain (1 per m/s), integral gain (1 per m) and a feed-forward throttle."""

    kp: float = 0.6
    ki: float = 0.05
    feed_forward: float = 0.0


class PiDriver:
    """Tracks a target speed; ``step`` returns the pedal command u ∈ [−1, 1]."""

    __slots__ = ("gains", "integral")

    def __init__(self, gains: PiGains | None = None) -> None:
        self.gains = gains or PiGains()
        self.integral = 0.0

    def step(self, target_m_s: float, speed_m_s: float, dt_s: float) -> float:
        """One control step."""
        g = self.gains
        err = target_m_s - speed_m_s
        u_free = g.feed_forward + g.kp * err + g.ki * (self.integral + err * dt_s)
        # integrate only while not pushing further into saturation
        if -1.0 < u_free < 1.0 or (u_free >= 1.0 and err < 0) or (u_free <= -1.0 and err > 0):
            self.integral += err * dt_s
        u = g.feed_forward + g.kp * err + g.ki * self.integral
        return max(-1.0, min(1.0, u))


def ramp_target(t_s: float, target_m_s: float, accel_time_s: float) -> float:
    """The target speed profile: a linear ramp to ``target_m_s`` over ``accel_time_s``."""
    if accel_time_s <= 0 or t_s >= accel_time_s:
        return target_m_s
    return target_m_s * max(0.0, t_s) / accel_time_s
