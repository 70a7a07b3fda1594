"""MotorCanDriver on python-can's virtual bus, in process, against the emulators."""

from __future__ import annotations

import itertools
import random
import re
import struct
import threading
from collections import Counter

import can
import pytest

from drivers.can_config import CanConfig, CanDriveConfig, CanPollConfig
from drivers.can_frame import CanFrame
from drivers.motor_can import MotorCanDriver, open_bus
from firmware_mocks.faults import Fault, FaultSchedule
from firmware_mocks.mitsuba import MitsubaEmulator
from firmware_mocks.trajectory import TrackTrajectory
from firmware_mocks.wavesculptor22 import DriverControlsEmulator, Ws22Device, Ws22Emulator
from gateway.core.backoff import Backoff
from gateway.core.clock import Clock
from gateway.core.errors import ConfigError
from gateway.core.tables import ParamMap
from gateway.core.topics import lookup
from gateway.runtime import config
from gateway.runtime import gateway as runtime
from tests.polling import wait_for

FAST = Backoff(initial_s=0.01, cap_s=0.05, rng=random.Random(1))


class Sink:
    """Collects published records (thread-safe enough for list.append)."""

    def __init__(self) -> None:
        self.records: list = []

    def __call__(self, rec) -> None:
        self.records.append(rec)

    def topics(self) -> Counter:
        return Counter(r.topic for r in list(self.records))


@pytest.fixture
def channel(request):
    return f"test-motor-can-{request.node.name}"


@pytest.fixture
def stack():
    started: list = []
    yield started
    for part in reversed(started):
        part.stop()


def start(stack, *parts):
    for p in parts:
        p.start()
        stack.append(p)
    return parts


def test_broadcasts_become_records_that_fit_the_catalogue(channel, stack):
    clock = Clock(speedup=4.0)
    plant = TrackTrajectory(start_utc_ns=clock.now_ns())
    start(stack, Ws22Emulator(plant, clock, channel=channel),
          DriverControlsEmulator(plant, clock, channel=channel))
    sink = Sink()
    driver = MotorCanDriver(CanConfig(interface="virtual", channel=channel), sink, clock)
    start(stack, driver)
    assert wait_for(lambda: sink.topics()["/motor/state"] >= 10, 10.0)
    for rec in list(sink.records):
        assert not lookup(rec.topic).missing_fields(rec.data), rec.topic
    state = [r for r in sink.records if r.topic == "/motor/state"][-1].data
    assert state["speed_rpm"] > 0 and state["bus_voltage_v"] == pytest.approx(96, abs=2)
    h = driver.health()
    assert h["connected"] and h["errors"] == 0 and h["frames"] > 50
    assert h["bus_state"] == "active" and h["interface"] == "virtual"


@pytest.mark.parametrize("receive", ["burst", "notifier"])
def test_both_receive_paths_give_the_same_kind_of_records(channel, stack, receive):
    clock = Clock(speedup=4.0)
    plant = TrackTrajectory(start_utc_ns=clock.now_ns())
    start(stack, Ws22Emulator(plant, clock, channel=channel),
          DriverControlsEmulator(plant, clock, channel=channel))
    sink = Sink()
    driver = MotorCanDriver(CanConfig(interface="virtual", channel=channel,
                                        receive=receive), sink, clock)
    start(stack, driver)
    assert wait_for(lambda: sink.topics()["/motor/state"] >= 10, 10.0)
    assert sink.topics()["/can/raw"] > 50 and driver.health()["errors"] == 0
    stamps = [r.t_ns for r in sink.records if r.topic == "/can/raw"]
    # One reader, in bus order, either way. The two emulators' threads stamp a frame as
    # they send it and then queue it, so neighbours from different senders may be
    # inverted by the time between those two steps (tens of us; 4x here): not more.
    inversions = [a - b for a, b in itertools.pairwise(stamps) if b < a]
    assert max(inversions, default=0) < 20_000_000, inversions


def test_an_unknown_receive_mode_is_refused():
    with pytest.raises(ConfigError, match="receive"):
        MotorCanDriver(CanConfig(interface="virtual", channel="x", receive="polling"),
                       Sink(), Clock())


def test_rtr_polling_of_a_quiet_controller(channel, stack):
    clock = Clock()
    plant = TrackTrajectory()
    quiet = Ws22Device(require_drive=False)
    quiet.periods.clear()  # broadcasts disabled: only RTRs get answers
    start(stack, Ws22Emulator(plant, clock, channel=channel, device=quiet))
    sink = Sink()
    poll = CanPollConfig(mode="rtr", rate_hz=20,
                         messages="BusMeasurement, VelocityMeasurement")
    driver = MotorCanDriver(CanConfig(interface="virtual", channel=channel, poll=poll),
                            sink, clock)
    start(stack, driver)
    assert wait_for(lambda: sink.topics()["/motor/VelocityMeasurement"] >= 5, 5.0)
    assert set(sink.topics()) <= {"/can/raw", "/motor/BusMeasurement",
                                  "/motor/VelocityMeasurement", "/motor/state"}
    assert driver.health()["tx_frames"] >= 10


def test_mitsuba_request_polling(channel, stack):
    clock = Clock()
    plant = TrackTrajectory(start_utc_ns=clock.now_ns())
    start(stack, MitsubaEmulator(plant, clock, channel=channel))
    sink = Sink()
    settings = CanConfig(interface="virtual", channel=channel, controller="mitsuba",
                           poll=CanPollConfig(mode="mitsuba", rate_hz=20),
                           wheel_radius_m=0.28)
    start(stack, MotorCanDriver(settings, sink, clock))
    assert wait_for(lambda: sink.topics()["/motor/state"] >= 3, 5.0)
    topics = sink.topics()
    assert topics["/motor/Mitsuba_Frame1"] and topics["/motor/Mitsuba_Frame2"]
    state = [r for r in sink.records if r.topic == "/motor/state"][-1].data
    assert state["bus_voltage_v"] == pytest.approx(96, abs=1)
    assert state["error_flags"] == 0 and state["motor_temp_c"] is None


def test_drive_command_sender_keeps_the_controller_out_of_neutral(channel, stack):
    clock = Clock()
    plant = TrackTrajectory()
    ws = Ws22Emulator(plant, clock, channel=channel)
    start(stack, ws)
    drive = CanDriveConfig(enabled=True, period_s=0.1, velocity_rpm=20000, current=0.2)
    driver = MotorCanDriver(CanConfig(interface="virtual", channel=channel, drive=drive),
                            Sink(), clock)
    driver.start()
    try:
        assert wait_for(lambda: ws.device.last_drive_s is not None, 3.0)
        assert ws.device.drive_current == pytest.approx(0.2)
        driver.set_drive(-20000, 0.5, 0.8)
        assert wait_for(lambda: ws.device.drive_velocity_rpm == -20000, 2.0)
        assert ws.device.bus_current_limit == pytest.approx(0.8)
        assert not ws.device.neutral(clock.elapsed_s())
        with pytest.raises(ValueError):
            driver.set_drive(0, 50.0)  # a percentage, not a fraction
    finally:
        driver.stop()
    assert ws.device.drive_current == 0.0  # the last frame released the motor
    assert wait_for(lambda: ws.device.neutral(clock.elapsed_s()), 2.0)


def test_drive_settings_respect_the_watchdog():
    with pytest.raises(ConfigError, match="250 ms"):
        CanDriveConfig(enabled=True, period_s=0.2).check()
    with pytest.raises(ConfigError, match="fraction"):
        CanDriveConfig(enabled=True, current=100.0).check()
    with pytest.raises(ConfigError, match="fraction"):  # the driver holds itself to them
        MotorCanDriver(CanConfig(interface="virtual", channel="x", drive=CanDriveConfig(
            enabled=True, current=100.0)), Sink(), Clock())
    with pytest.raises(ConfigError, match="drive commands are off"):
        MotorCanDriver(CanConfig(), Sink(), Clock()).set_drive(0, 0.1)


def test_error_frames_and_bus_off_in_health(channel, stack):
    clock = Clock()
    plant = TrackTrajectory()
    faults = FaultSchedule((Fault("error_frames", 0.3, 0.7, 1.0), Fault("bus_off", 1.3, 0.5)))
    start(stack, Ws22Emulator(plant, clock, channel=channel, faults=faults))
    driver = MotorCanDriver(CanConfig(interface="virtual", channel=channel), Sink(), clock)
    start(stack, driver)
    assert wait_for(lambda: driver.health()["errors_by_kind"].get("bus_off"), 5.0)
    assert driver.health()["bus_state"] == "bus_off"
    assert wait_for(lambda: driver.health()["bus_state"] == "active", 5.0)
    kinds = driver.health()["errors_by_kind"]
    assert kinds["error_frame"] > 5 and kinds["error_passive"] >= 1
    assert kinds["restarted"] == 1


class DyingBus(can.BusABC):
    """A bus that delivers frames, then fails like an unplugged adapter."""

    def __init__(self, frames: int) -> None:
        super().__init__(channel="dying")
        self.left = frames

    def _recv_internal(self, timeout):
        if self.left <= 0:
            raise can.CanOperationError("Could not read from serial device")
        self.left -= 1
        return can.Message(arbitration_id=0x403, is_extended_id=False,
                           data=struct.pack("<ff", 100.0, 2.9)), False

    def send(self, msg, timeout=None) -> None:
        pass


def test_lost_adapter_reconnects_with_backoff():
    opened = []
    lock = threading.Lock()

    def factory(settings, on_status, on_nak):
        with lock:
            opened.append(1)
            if len(opened) in (2, 3):
                raise can.CanInitializationError("no such device")
        return DyingBus(frames=20)

    sink = Sink()
    driver = MotorCanDriver(CanConfig(), sink, Clock(), bus_factory=factory, backoff=FAST)
    driver.start()
    try:
        assert wait_for(lambda: driver.health()["reconnects"] >= 2, 5.0)
    finally:
        driver.stop()
    h = driver.health()
    assert h["errors_by_kind"]["disconnect"] >= 2 and h["errors_by_kind"]["open"] == 2
    assert h["gaps"] >= 1 and sink.topics()["/motor/state"] >= 40


def test_gateway_builds_the_can_driver_and_names_bad_keys(tmp_path):
    cfg = config.parse('[devices.wtgahrs1]\nenabled = false\n[devices.nmea]\nenabled = false\n'
                       '[devices.can]\ninterface = "virtual"\nchannel = "cfg-test"\n'
                       'base_address = 0x600\n[devices.can.poll]\nmode = "rtr"\n'
                       'messages = "BusMeasurement, Status"\n', "car.toml")
    (driver,) = [d for d in runtime.build_drivers(cfg, lambda r: None, Clock())
                 if isinstance(d, MotorCanDriver)]
    assert isinstance(driver, MotorCanDriver)
    assert driver.id_map.to_wire(0x402, False) == 0x602
    assert [f.arbitration_id for f in driver.polls.frames] == [0x602, 0x601]
    every = config.with_overrides(cfg, **{"devices.can.poll.messages": ""})
    (driver,) = [d for d in runtime.build_drivers(every, lambda r: None, Clock())
                 if isinstance(d, MotorCanDriver)]
    polled = sorted(f.arbitration_id for f in driver.polls.frames)
    assert polled == [0x600, 0x601, 0x602, 0x603, 0x604, 0x605, 0x606, 0x607, 0x608, 0x609,
                      0x60B, 0x60C, 0x60D, 0x60E, 0x617]
    bad = config.parse('[devices.can.signals]\nspeed_rpm = "Nope.MotorVelocity"\n', "car.toml")
    with pytest.raises(ConfigError, match=re.escape("signals.speed_rpm = 'Nope.MotorVelocity'")):
        runtime.build_drivers(bad, lambda r: None, Clock())
    missing = config.parse(f'[devices.can]\ndbc = "{tmp_path}/none.dbc"\n', "car.toml")
    with pytest.raises(ConfigError, match=re.escape("none.dbc: cannot read DBC")):
        runtime.build_drivers(missing, lambda r: None, Clock())


def test_open_bus_passes_interface_options():
    bus = open_bus(CanConfig(interface="virtual", channel="opts", bitrate=None,
                             options=ParamMap.of(receive_own_messages=True)))
    try:
        bus.send(can.Message(arbitration_id=1, is_extended_id=False))
        assert bus.recv(1.0) is not None
    finally:
        bus.shutdown()


def test_records_of_a_frame_go_to_the_bus_in_one_hand_off():
    from drivers.motor_can import batch_publisher
    from gateway.core.bus import Bus
    from gateway.core.record import Record

    bus = Bus()
    assert batch_publisher(bus.publish) == bus.publish_many
    sink = Sink()
    each = batch_publisher(sink)
    recs = [Record("/can/raw", 1, {}), Record("/motor/Status", 1, {})]
    each(recs)
    assert sink.records == recs


def test_receive_linger_batches_frames_but_keeps_their_receive_times(channel, stack):
    from drivers.can_frame import CanFrame, to_message

    clock = Clock()
    sink = Sink()
    driver = MotorCanDriver(CanConfig(interface="virtual", channel=channel, rx_linger_s=0.05),
                            sink, clock)
    assert driver.rx_linger_s == 0.05
    start(stack, driver)
    assert wait_for(lambda: driver.health()["connected"], 5.0)
    sender = can.Bus(interface="virtual", channel=channel)
    try:
        sent_ns = []
        for i in range(20):
            sent_ns.append(clock.now_ns())
            sender.send(to_message(CanFrame(0x123, bytes([i]))))  # unknown id: raw only
            threading.Event().wait(0.005)
        assert wait_for(lambda: len(sink.records) >= 20, 5.0)
    finally:
        sender.shutdown()
    raw = [r for r in sink.records if r.topic == "/can/raw"]
    assert [r.data["data_hex"] for r in raw] == [f"{i:02x}" for i in range(20)]
    # handled in batches up to 50 ms late, but stamped when each frame arrived
    errors_ms = [(r.t_ns - s) / 1e6 for r, s in zip(raw, sent_ns, strict=True)]
    assert max(abs(e) for e in errors_ms) < 3.0, errors_ms
    assert raw[0].recv_ns == raw[0].t_ns


def test_receive_linger_defaults_by_interface():
    assert MotorCanDriver(CanConfig(interface="virtual", channel="x"), Sink(),
                          Clock()).rx_linger_s == 0.05
    assert MotorCanDriver(CanConfig(interface="slcan", channel="x"), Sink(),
                          Clock()).rx_linger_s == 0.0
    with pytest.raises(ConfigError, match="rx_linger_s"):
        MotorCanDriver(CanConfig(interface="virtual", channel="x", rx_linger_s=1.0), Sink(),
                       Clock())


class BurstBus(can.BusABC):
    """A bus with ``recv_frames`` (as SlcanBus has): one burst of three frames, then quiet."""

    def __init__(self) -> None:
        super().__init__(channel="burst")
        self.bursts = [[(CanFrame(0x403, struct.pack("<ff", 100.0, 2.9)), 0.0),
                        (CanFrame(0x402, struct.pack("<ff", 96.0, 3.5)), 0.0),
                        (CanFrame(0x123, b"\x01"), 0.0)]]

    def recv_frames(self, timeout):
        if self.bursts:
            return self.bursts.pop()
        threading.Event().wait(timeout)
        return []

    def _recv_internal(self, timeout):
        raise AssertionError("the driver reads a bus with recv_frames through it")

    def send(self, msg, timeout=None) -> None:
        pass


def test_a_burst_is_decoded_and_handed_to_the_bus_at_once():
    class Hub:
        def __init__(self) -> None:
            self.calls: list = []

        def publish(self, record) -> None:
            self.calls.append([record])

        def publish_many(self, records) -> None:
            self.calls.append(list(records))

    hub = Hub()
    driver = MotorCanDriver(CanConfig(), hub.publish, Clock(),
                            bus_factory=lambda *a: BurstBus(), backoff=FAST)
    driver.start()
    try:
        assert wait_for(lambda: hub.calls, 5.0)
    finally:
        driver.stop()
    (records,) = hub.calls  # one hand-off for the whole burst
    assert [r.topic for r in records] == ["/can/raw", "/motor/VelocityMeasurement",
                                          "/motor/state", "/can/raw", "/motor/BusMeasurement",
                                          "/can/raw"]
    h = driver.health()
    assert h["frames"] == 3 and h["unknown_ids"] == 1 and h["records"] == 6
