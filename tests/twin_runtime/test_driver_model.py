"""PI driver: tracks a target on a simple first-order car, with anti-windup."""

from __future__ import annotations

import pytest

from twin_runtime.driver_model import PiDriver, PiGains, ramp_target


def test_ramp_target() -> None:
    assert ramp_target(0.0, 10.0, 20.0) == 0.0
    assert ramp_target(10.0, 10.0, 20.0) == pytest.approx(5.0)
    assert ramp_target(30.0, 10.0, 20.0) == 10.0
    assert ramp_target(5.0, 10.0, 0.0) == 10.0


def test_tracks_target_without_steady_error() -> None:
    drv = PiDriver(PiGains(kp=0.5, ki=0.1))
    v, dt = 0.0, 0.1
    for _ in range(3000):
        u = drv.step(11.11, v, dt)
        # car: a = 2·u − 0.05·v (drive minus drag); needs u = 0.278 at 11.11 m/s
        v += (2.0 * u - 0.05 * v) * dt
    assert v == pytest.approx(11.11, abs=0.01)
    assert drv.step(11.11, v, dt) == pytest.approx(0.05 * 11.11 / 2, abs=0.01)


def test_output_bounded_and_integrator_does_not_wind_up() -> None:
    drv = PiDriver(PiGains(kp=1.0, ki=1.0))
    for _ in range(1000):
        assert drv.step(100.0, 0.0, 1.0) == 1.0  # saturated
    # once the target is reached, the command leaves saturation promptly
    assert drv.step(10.0, 10.5, 1.0) < 1.0
    assert -1.0 <= drv.step(0.0, 50.0, 1.0) <= 1.0
