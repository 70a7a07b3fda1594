"""The DAQ driver on the in-process emulated backend, stepped on a fake clock."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from drivers.daq import BACKENDS, backend_class
from drivers.daq.config import DaqConfig
from drivers.daq.driver import DaqDriver
from drivers.daq.emulated import EmulatedBackend
from drivers.daq.sensors import reference_channels
from gateway.core import topics
from gateway.core.backoff import Backoff
from gateway.core.errors import ConfigError
from tests.fake_time import FakeTime

TRUTH = {"bus_voltage": 96.0, "bus_current": 18.6, "pv_current": 6.8, "light": 30000.0,
         "ambient_temp": 22.0, "array_temp": 42.0, "tire_fl": 2.5, "tire_fr": 2.4,
         "tire_rl": 2.3, "tire_rr": 2.2, "wind": 3.0}


def _source(cmap):
    row = np.zeros(16)
    volts = cmap.inverse(TRUTH, {"supply_5v": 5.0})
    row[[c.ai for c in cmap.channels]] = volts

    def source(t_s):
        return np.tile(row, (len(t_s), 1))

    return source


class Rig:
    def __init__(self, **settings):
        self.ft = FakeTime()
        self.clock = self.ft.clock()
        self.cmap = reference_channels()
        self.backend = EmulatedBackend(monotonic_ns=self.clock.monotonic_ns,
                                       sleep=lambda _s: None, source=_source(self.cmap))
        self.records = []
        self.events = 0
        self.driver = DaqDriver(DaqConfig(backend="emulated", **settings), self.cmap,
                                self.records.append, self.clock, backend=self.backend,
                                backoff=Backoff(initial_s=0.0, jitter=0.0))
        self.driver.health_event = self._event

    def _event(self):
        self.events += 1

    def step(self, seconds: float, dt: float = 0.05):
        for _ in range(round(seconds / dt)):
            self.ft.advance(dt)
            self.driver.poll_once()

    def topic(self, name):
        return [r for r in self.records if r.topic == name]


@pytest.fixture
def rig():
    r = Rig()
    assert r.driver.connect()
    yield r
    r.driver.stop()


def test_backends_are_chosen_by_name():
    assert set(BACKENDS) == {"stream", "uldaq", "emulated"}
    assert backend_class("emulated") is EmulatedBackend
    with pytest.raises(ConfigError, match="unknown DAQ backend 'ni'; allowed: stream"):
        backend_class("ni")


def test_blocks_become_volts_and_engineering_records(rig):
    rig.step(3.0)
    volts = rig.topic("/daq/volts")
    assert len(volts) >= 25
    idx = [(v.data["first_index"], len(v.data["volts"])) for v in volts]
    assert all(a[0] + a[1] == b[0] for a, b in itertools.pairwise(idx))  # every scan, once
    assert volts[0].data["channels"] == list(rig.cmap.names) and volts[0].data["rate_hz"] == 200
    bus = rig.topic("/power/bus")[-1].data
    assert bus["voltage_v"] == pytest.approx(96.0, abs=0.01)
    assert bus["current_a"] == pytest.approx(18.6, abs=0.002)
    assert bus["power_w"] == pytest.approx(96.0 * 18.6, rel=1e-4)
    assert rig.topic("/power/pv")[-1].data["power_w"] == pytest.approx(96.0 * 6.8, rel=1e-4)
    light = rig.topic("/env/light")[-1].data
    assert light["lux"] == pytest.approx(30000, abs=3) and light["irradiance_w_m2"] == \
        pytest.approx(250.0, abs=0.05)
    temp = rig.topic("/env/temperature")[-1].data
    assert temp["celsius"] == pytest.approx(22.0, abs=0.01)
    assert temp["array_celsius"] == pytest.approx(42.0, abs=0.01)
    tires = rig.topic("/tire/pressure")[-1].data
    assert {k: round(tires[k], 3) for k in ("fl", "fr", "rl", "rr")} == {
        "fl": 2.5, "fr": 2.4, "rl": 2.3, "rr": 2.2}
    assert rig.topic("/env/wind")[-1].data["speed_m_s"] == pytest.approx(3.0, abs=0.001)
    for name in ("/power/bus", "/power/pv", "/env/light", "/env/temperature", "/env/wind",
                 "/daq/volts"):
        rec = rig.topic(name)[-1]
        assert not topics.lookup(name).missing_fields(rec.data), name
        if name != "/daq/volts":
            assert rec.data["out_of_range"] == [] and rec.data["segment"] == 1


def test_times_come_from_the_scan_index(rig):
    rig.step(2.0)
    volts = rig.topic("/daq/volts")
    for a, b in itertools.pairwise(volts):
        n = len(a.data["volts"])
        assert b.t_ns - a.t_ns == pytest.approx(n * a.data["period_ns"], abs=1)
        assert a.data["period_ns"] == pytest.approx(5e6, rel=2.1e-3)
    bus = rig.topic("/power/bus")
    assert len(bus) == pytest.approx(len(volts), abs=1)  # 10 Hz = one window per block
    # A window's stamp is its centre: block start + 9.5 periods.
    assert bus[0].t_ns == volts[0].t_ns + round(9.5 * volts[0].data["period_ns"])


def test_decimation_follows_publish_hz():
    r = Rig(publish_hz=2.0)
    assert r.driver.connect()
    r.step(3.0)
    assert len(r.topic("/daq/volts")) == pytest.approx(5 * len(r.topic("/power/bus")), abs=5)


def test_overrun_ends_the_segment_and_restarts_the_scan(rig):
    rig.step(1.0)
    rig.backend.inject_overrun()
    rig.step(1.0)
    h = rig.driver.health()
    assert h["errors_by_kind"]["overrun"] == 1 and h["run"] == 2 and h["restarts"] == 1
    assert h["last_event"]["kind"] == "overrun" and h["last_event"]["segment"] == 1
    assert rig.events == 1
    volts = rig.topic("/daq/volts")
    segs = [(v.data["segment"], v.data["run"]) for v in volts]
    assert segs[0] == (1, 1) and segs[-1] == (2, 2)
    after = [v for v in volts if v.data["segment"] == 2]
    assert after[0].data["first_index"] == 0 and after[0].t_ns > volts[0].t_ns
    assert all(r.data["segment"] == 2 for r in rig.topic("/power/bus")[-3:])


def test_a_counter_gap_is_a_new_segment_without_gluing():
    r = Rig(restart_on_gap=False)
    assert r.driver.connect()
    r.step(1.0)
    r.backend.lose_scans(40)
    r.step(1.0)
    h = r.driver.health()
    assert h["drops"] == 40 and h["errors_by_kind"]["gap"] == 1
    assert h["last_event"]["lost_scans"] == 40
    volts = r.topic("/daq/volts")
    (a, b), = [(a, b) for a, b in itertools.pairwise(volts)
               if a.data["segment"] != b.data["segment"]]
    assert b.data["first_index"] == a.data["first_index"] + len(a.data["volts"]) + 40
    assert b.data["run"] == a.data["run"]  # counted, not restarted
    assert b.t_ns > a.t_ns


def test_a_gap_restarts_the_scan_by_default(rig):
    rig.step(1.0)
    rig.backend.lose_scans(20)
    rig.step(1.0)
    h = rig.driver.health()
    assert h["errors_by_kind"]["gap"] == 1 and h["run"] == 2
    assert rig.topic("/daq/volts")[-1].data["segment"] == 3  # the gap's block, then the run


def test_unplug_and_replug_resume_without_a_new_driver(rig):
    rig.step(1.0)
    rig.backend.unplug()
    rig.step(0.2)
    h = rig.driver.health()
    assert not h["connected"] and h["errors_by_kind"]["disconnect"] == 1
    assert not rig.driver.connect()  # still gone: counted, retried later
    assert rig.driver.health()["errors_by_kind"]["open"] == 1
    rig.backend.replug()
    assert rig.driver.connect()
    rig.step(1.0)
    h = rig.driver.health()
    assert h["connected"] and h["reconnects"] == 1 and h["gaps"] == 1
    assert rig.topic("/daq/volts")[-1].data["segment"] == 2


def test_out_of_range_is_flagged_in_the_record(rig):
    hot = dict(TRUTH, bus_current=65.0)  # beyond the KXK-36's 50 A: the input saturates
    row = np.zeros(16)
    row[[c.ai for c in rig.cmap.channels]] = rig.cmap.inverse(hot, {"supply_5v": 5.0})
    rig.backend.source = lambda t: np.tile(row, (len(t), 1))
    rig.step(1.0)
    bus = rig.topic("/power/bus")[-1].data
    assert bus["out_of_range"] == ["current_a", "power_w"]
    assert bus["current_a"] == pytest.approx(50.0, abs=0.01)  # what the input could show
    assert rig.driver.health()["out_of_range_scans"]["bus_current"] >= 100


def test_stop_is_clean_and_idempotent(rig):
    rig.step(0.5)
    rig.driver.stop()
    rig.driver.stop()
    assert not rig.backend.opened
