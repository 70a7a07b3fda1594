"""The gateway clock: monotonic order, UTC mapping, speedup, discipline steps."""

from __future__ import annotations

import pytest

from gateway.core.clock import Clock
from tests.fake_time import FakeTime


def test_maps_monotonic_to_utc_once():
    ft = FakeTime(1_700_000_000_000_000_000, 5_000_000_000)
    c = ft.clock()
    assert c.now_ns() == ft.utc0_ns
    ft.mono_ns += 1_500_000_000
    ft.utc0_ns += 10**12  # the host's UTC jumps (NTP step): the gateway axis does not
    assert c.now_ns() == 1_700_000_000_000_000_000 + 1_500_000_000
    assert c.monotonic_ns() == 1_500_000_000


def test_speedup_scales_elapsed_and_sleep():
    ft = FakeTime(1_700_000_000_000_000_000, 5_000_000_000)
    c = ft.clock(speedup=10)
    ft.mono_ns += 1_000_000_000
    assert c.elapsed_s() == pytest.approx(10.0)
    c.sleep(5.0)
    assert ft.slept == [0.5]
    assert c.wall_seconds(20) == pytest.approx(2.0)
    with pytest.raises(ValueError):
        Clock(0)


def test_discipline_steps_only_large_errors_and_logs_them():
    ft = FakeTime(1_700_000_000_000_000_000, 5_000_000_000)
    c = ft.clock(step_threshold_s=2.0)
    at = c.monotonic_ns()
    assert c.discipline(c.now_ns() + 300_000_000, at, "nmea") == 0  # NMEA jitter: ignored
    step = c.discipline(c.now_ns() + 3600 * 10**9, at, "nmea")
    assert step == 3600 * 10**9
    assert c.now_ns() == ft.utc0_ns + step
    assert c.steps[0].source == "nmea" and c.steps[0].step_ns == step


def test_sync_point_pairs_monotonic_and_utc():
    ft = FakeTime(1_700_000_000_000_000_000, 5_000_000_000)
    c = ft.clock()
    ft.mono_ns += 42
    sp = c.sync_point()
    assert sp.monotonic_ns == 42 and sp.utc_ns == ft.utc0_ns + 42 and sp.host_utc_ns == ft.time_ns()


def test_a_shared_epoch_holds_time_zero_until_it_comes_and_agrees_across_clocks():
    ft = FakeTime(1_700_000_000_000_000_000, 5_000_000_000)
    start = (ft.mono_ns + 2_000_000_000, 1_700_000_000_000_000_000 + 2_000_000_000)
    emulator = ft.clock(speedup=30, epoch=start)
    gateway = ft.clock(speedup=30, epoch=emulator.epoch)
    assert emulator.elapsed_s() == 0.0 and gateway.now_ns() == start[1]  # held before t=0
    ft.advance(1.0)
    assert emulator.monotonic_ns() == 0
    ft.advance(1.5)  # 0.5 s of wall time past the epoch: 15 s of simulated time
    assert emulator.elapsed_s() == pytest.approx(15.0)
    assert gateway.now_ns() == emulator.now_ns() == start[1] + 15 * 10**9
