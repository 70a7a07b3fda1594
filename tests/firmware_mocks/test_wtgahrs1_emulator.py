"""The emulated WTGAHRS1: its register model, and the real driver against it on a pty."""

from __future__ import annotations

import time
from collections import Counter

import pytest

from drivers import wtgahrs1 as wit
from drivers.wtgahrs1 import Wtgahrs1Driver, Wtgahrs1Settings
from firmware_mocks.faults import Fault, FaultSchedule
from firmware_mocks.pty_link import PtyPort
from firmware_mocks.trajectory import TrackTrajectory
from firmware_mocks.wtgahrs1 import FactorySettings, Wtgahrs1Device, Wtgahrs1Emulator
from gateway.core.clock import Clock
from tests.polling import wait_for


def _frames(device: Wtgahrs1Device, data: bytes, t_s: float) -> bytes:
    out = b""
    for frame in wit.ConfigDecoder().feed(data):
        out += device.handle(frame, t_s)
    return out


def test_writes_need_unlock_and_relock_after_window():
    dev = Wtgahrs1Device()
    _frames(dev, wit.set_output_rate(20), 0.0)
    assert dev.rate_hz == 10.0 and dev.ignored_writes == 1
    _frames(dev, wit.unlock() + wit.set_output_rate(20), 1.0)
    assert dev.rate_hz == 20.0
    _frames(dev, wit.set_output_rate(50), 1.0 + wit.UNLOCK_WINDOW_S + 0.01)
    assert dev.rate_hz == 20.0  # re-locked


def test_save_reboot_and_factory_defaults():
    dev = Wtgahrs1Device(FactorySettings(baud=9600))
    _frames(dev, wit.unlock() + wit.set_output_content(0x025E), 0.0)
    _frames(dev, wit.reboot(), 0.5)
    assert dev.rsw == wit.RSW_REFERENCE  # not saved: lost at reboot
    _frames(dev, wit.unlock() + wit.set_output_content(0x025E) + wit.save() + wit.reboot(), 1.0)
    assert dev.rsw == 0x025E and dev.reboots == 2
    _frames(dev, wit.unlock() + wit.factory_defaults(), 2.0)
    assert dev.rsw == wit.RSW_REFERENCE and dev.baud == 9600


def test_register_read_works_locked():
    dev = Wtgahrs1Device(FactorySettings(baud=9600))
    reply = _frames(dev, wit.read_register(wit.REG_RSW), 0.0)
    # the example of docs/devices/wtgahrs1.md, "Register read"
    assert reply == bytes.fromhex("55 5F DE 07 06 00 02 00 00 00 A1")


def test_output_rate_drops_when_it_does_not_fit_the_baud():
    dev = Wtgahrs1Device(FactorySettings(baud=9600))
    assert dev.cycle_period_s() == pytest.approx(99 * 10 / 9600)  # 9.7 Hz, not 10
    dev = Wtgahrs1Device(FactorySettings(baud=115200))
    assert dev.cycle_period_s() == pytest.approx(0.1)


def test_cycle_bytes_decode_to_plant_state():
    plant = TrackTrajectory()
    state = plant.kinematics(30.0)
    data = Wtgahrs1Device().cycle_bytes(state)
    records, stats = wit.decode_capture(data)
    assert stats["frames"] == 9 and stats["errors"] == {}
    by = {r.topic: r.data for r in records}
    assert by["/gps/fix"]["latitude"] == pytest.approx(state.latitude_deg, abs=2e-7)
    assert by["/gps/fix"]["longitude"] == pytest.approx(state.longitude_deg, abs=2e-7)
    assert by["/gps/velocity"]["speed_m_s"] == pytest.approx(state.speed_m_s, abs=1e-3)
    assert by["/gps/velocity"]["course_deg"] == pytest.approx(state.course_deg % 360, abs=0.01)
    assert by["/imu/accel"]["z_m_s2"] == pytest.approx(9.80665, abs=0.01)
    assert by["/imu/gyro"]["z_rad_s"] == pytest.approx(state.gyro_rad_s[2], abs=2e-3)


# -- on a pty, through the real driver ---------------------------------------------------

@pytest.fixture
def pty_rig(tmp_path):
    """Start an emulator and a driver; always stop both."""
    made: list[object] = []

    def start(*, factory=FactorySettings(), faults=FaultSchedule(), baud=115200,
              settings=Wtgahrs1Settings(), rate=10.0):
        clock = Clock()
        emu = Wtgahrs1Emulator(TrackTrajectory(), clock, PtyPort(tmp_path / "imu"),
                               device=Wtgahrs1Device(factory), faults=faults)
        emu.start()
        made.append(emu)
        records: list = []
        drv = Wtgahrs1Driver(emu.port.path, baud, records.append, clock, settings=settings,
                             expected_rate_hz=rate)
        drv.start()
        made.append(drv)
        return emu, drv, records

    yield start
    for obj in reversed(made):
        obj.stop()




def test_driver_reads_emulator_at_configured_baud(pty_rig):
    _emu, drv, records = pty_rig()
    assert wait_for(lambda: sum(r.topic == "/gps/fix" for r in records) >= 5)
    topics = Counter(r.topic for r in records)
    assert {"/imu/accel", "/imu/gyro", "/imu/attitude", "/imu/quaternion", "/imu/mag",
            "/baro", "/gps/fix", "/gps/velocity", "/gps/status"} <= set(topics)
    h = drv.health()
    assert h["errors"] == 0 and h["connected"]
    assert all(r.t_ns is not None for r in records)


def test_probe_finds_device_at_another_baud(pty_rig):
    emu, drv, records = pty_rig(factory=FactorySettings(baud=9600), baud=115200)
    assert wait_for(lambda: any(r.topic == "/gps/fix" for r in records), 8.0)
    assert drv.health()["probed_baud"] == 9600
    assert emu.noise_bytes > 0  # the host heard only noise while it listened at 115200


def test_wrong_baud_without_probe_yields_nothing_and_commands_are_lost(pty_rig):
    emu, _drv, records = pty_rig(factory=FactorySettings(baud=9600), baud=115200,
                            settings=Wtgahrs1Settings(probe=False, rate_hz=20.0))
    time.sleep(1.5)
    assert records == []
    assert emu.device.rate_hz == 10.0  # the configuration never arrived


def test_rate_change_through_configuration_shows_in_record_rate(pty_rig):
    emu, drv, records = pty_rig(settings=Wtgahrs1Settings(rate_hz=20.0), rate=20.0)
    assert wait_for(lambda: drv.health().get("config_verified") is not None, 5.0)
    assert drv.health()["config_verified"] is True
    assert emu.device.rate_hz == 20.0 and emu.device.flash[wit.REG_RRATE] == 0x07
    start = len([r for r in records if r.topic == "/imu/accel"])
    t0 = emu.clock.elapsed_s()
    time.sleep(1.5)
    n = len([r for r in records if r.topic == "/imu/accel"]) - start
    rate = n / (emu.clock.elapsed_s() - t0)
    assert 15 <= rate <= 25


def test_unplug_and_replug_recovers(pty_rig):
    _emu, drv, records = pty_rig(faults=FaultSchedule((Fault("unplug", 1.0, 1.0),)))
    assert wait_for(lambda: drv.health()["reconnects"] >= 1, 8.0)
    before = len(records)
    assert wait_for(lambda: len(records) > before + 20, 5.0)
    h = drv.health()
    assert h["connected"] and h["gaps"] == 1 and h["last_gap"]["end_ns"] is not None
    gap_ns = h["last_gap"]["end_ns"] - h["last_gap"]["start_ns"]
    assert gap_ns >= 0.5e9


def test_corruption_is_counted_never_published(pty_rig):
    emu, drv, records = pty_rig(faults=FaultSchedule((Fault("corrupt", 0.0, 100.0, 0.002),)))
    assert wait_for(lambda: drv.health()["errors"] > 0, 8.0)
    plant = emu.plant
    for r in records:
        if r.topic == "/gps/fix":
            lat = r.data["latitude"]
            assert 45.7 < lat < 45.8  # never a garbled position
    assert plant is not None


def test_stall_is_flagged_and_clears(pty_rig):
    _emu, drv, _records = pty_rig(faults=FaultSchedule((Fault("stall", 1.0, 2.0),)))
    assert wait_for(lambda: drv.health().get("stalled") is True, 5.0)
    assert drv.health()["errors_by_kind"]["stall"] == 1
    assert wait_for(lambda: drv.health().get("stalled") is False, 5.0)
    assert drv.health()["reconnects"] == 0  # a stall is not an unplug


def test_baud_changed_under_the_driver_is_found_again(pty_rig):
    emu, drv, records = pty_rig()
    assert wait_for(lambda: len(records) > 20)
    emu.device.registers[wit.REG_BAUD] = wit.BAUD_CODES[9600]  # e.g. the vendor tool
    assert wait_for(lambda: drv.health().get("probed_baud") == 9600, 10.0)
    n = len(records)
    assert wait_for(lambda: len(records) > n + 20)
    assert drv.health()["errors_by_kind"]["lost_sync"] == 1


def test_a_stall_on_a_sped_up_clock_allows_for_host_pauses(tmp_path):
    """At 30x a 33 ms pause of the host is a second of the clock's time: not a stall."""
    for speedup, expected in ((1.0, 1.0), (2.0, 1.0), (30.0, 7.5)):
        drv = Wtgahrs1Driver(str(tmp_path / "none"), 115200, lambda r: None,
                             Clock(speedup=speedup), expected_rate_hz=10.0)
        assert drv.stall_s == expected
    slow = Wtgahrs1Driver(str(tmp_path / "none"), 115200, lambda r: None, Clock(),
                          expected_rate_hz=1.0)
    assert slow.stall_s == 5.0  # five output periods
