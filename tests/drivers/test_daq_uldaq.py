"""The uldaq backend against a fake of the uldaq Python API (tests/drivers/fake_uldaq.py)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from drivers.daq.api import (
    DaqDisconnected,
    DaqOverrun,
    ScanChannel,
    ScanConfig,
)
from drivers.daq.config import DaqConfig
from drivers.daq.driver import DaqDriver
from drivers.daq.sensors import ChannelMap, reference_channels
from drivers.daq.uldaq_backend import UldaqBackend
from gateway.core.backoff import Backoff
from gateway.core.errors import DeviceError
from tests.drivers import fake_uldaq
from tests.fake_time import FakeTime


class Now:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def lib():
    now = Now()
    mod, board = fake_uldaq.make_module(now, products=(("USB-2416", "01AAAAAA"),
                                                       ("USB-2408", "01BBBBBB")))
    return mod, board, now


def _scan(chans=range(4), rate=1000.0, block=100):
    return ScanConfig(tuple(ScanChannel(c) for c in chans), rate, block)


def test_open_picks_the_device_by_name_or_id(lib):
    mod, _board, _now = lib
    info = UldaqBackend("USB-2408", module=mod).open()
    assert (info.product, info.serial, info.channels) == ("USB-2408", "01BBBBBB", 16)
    assert UldaqBackend("01AAAAAA", module=mod).open().product == "USB-2416"
    assert UldaqBackend("", module=mod).open().product == "USB-2416"  # the first found
    with pytest.raises(DaqDisconnected, match="no device 'USB-9999' found; have: USB-2416"):
        UldaqBackend("USB-9999", module=mod).open()


def test_continuous_scan_returns_the_actual_rate_and_indexed_blocks(lib):
    mod, board, now = lib
    be = UldaqBackend(module=mod, sleep=lambda s: None)
    be.open()
    started = be.start(_scan(rate=1000.3))
    assert started.rate_hz == pytest.approx(80e6 / round(80e6 / 1000.3))
    assert started.rate_hz != 1000.3 and started.requested_hz == 1000.3
    assert board.calls[-1] == "a_in_scan(0,3,<ScanOption.CONTINUOUS: 8>)"
    assert be.read(0.0) == []  # only scan 0 so far
    now.t += 0.35
    blocks = be.read(0.0)
    assert [b.first_index for b in blocks] == [0, 100, 200]
    for b in blocks:
        for i in range(b.n_scans):
            k = b.first_index + i
            assert b.volts[i].tolist() == [fake_uldaq.value(c, k) for c in range(4)]
    assert be.status().running and be.status().backlog_scans == 51


def test_the_ring_wraps_without_moving_samples(lib):
    mod, _board, now = lib
    be = UldaqBackend(module=mod, buffer_s=1.0, sleep=lambda s: None)
    be.open()
    be.start(_scan(rate=1000.0))  # ring of 1000 scans
    seen = []
    for _ in range(30):  # 3 s: three laps of the ring
        now.t += 0.1
        seen += be.read(0.0)
    assert [b.first_index for b in seen] == list(range(0, 100 * len(seen), 100))
    last = seen[-1]
    assert last.volts[-1, 2] == fake_uldaq.value(2, last.first_index + 99)


def test_a_non_contiguous_scan_list_loads_the_queue(lib):
    mod, board, now = lib
    be = UldaqBackend(module=mod, sleep=lambda s: None)
    be.open()
    be.start(ScanConfig((ScanChannel(3), ScanChannel(0, "BIP10V"), ScanChannel(7)), 100.0, 10))
    assert "a_in_load_queue" in board.calls
    assert [(q.channel, q.range) for q in board.queue] == [
        (3, mod.Range.BIP5VOLTS), (0, mod.Range.BIP10VOLTS), (7, mod.Range.BIP5VOLTS)]
    now.t += 0.2
    (block, *_rest) = be.read(0.0)
    assert block.volts[5].tolist() == [fake_uldaq.value(c, 5) for c in (3, 0, 7)]


def test_overrun_dead_device_and_host_lap_map_to_the_api(lib):
    mod, board, now = lib
    be = UldaqBackend(module=mod, buffer_s=1.0, sleep=lambda s: None)
    be.open()
    be.start(_scan())
    board.error = mod.ULError.OVERRUN
    with pytest.raises(DaqOverrun, match="error 18"):
        be.read(0.0)
    be.stop()
    be.start(_scan())
    now.t += 1.5  # the library lapped a 1 s ring before we read
    with pytest.raises(DaqOverrun, match="host ring overrun"):
        be.read(0.0)
    be.stop()
    be.start(_scan())
    board.plugged = False
    with pytest.raises(DaqDisconnected, match="error 8"):
        be.read(0.0)
    with pytest.raises(DaqDisconnected):
        be.open()


def test_missing_library_is_a_clear_device_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "uldaq", None)
    with pytest.raises(DeviceError, match=r"pip install 'sungate\[mcc\]'"):
        UldaqBackend().open()


def test_uldaq_is_imported_only_when_configured():
    code = ("import sys; from gateway.runtime import config, gateway as runtime;"
            " from gateway.core.clock import Clock;"
            "cfg = config.default(); runtime.build_drivers(cfg, lambda r: None, Clock());"
            "print('uldaq' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=60)
    assert out.stdout.strip() == "False"


def test_the_driver_on_uldaq_restarts_after_an_overrun(lib):
    mod, board, now = lib
    ft = FakeTime()
    clock = ft.clock()
    cmap: ChannelMap = reference_channels()
    records = []
    be = UldaqBackend(module=mod, sleep=lambda s: None)
    drv = DaqDriver(DaqConfig(backend="uldaq", device="USB-2408", rate_hz=200.0), cmap,
                    records.append, clock, backend=be,
                    backoff=Backoff(initial_s=0.0, jitter=0.0))
    assert drv.connect()

    def step(seconds):
        for _ in range(round(seconds / 0.05)):
            now.t += 0.05
            ft.advance(0.05)
            drv.poll_once()

    step(1.0)
    board.error = mod.ULError.OVERRUN
    step(1.0)
    volts = [r.data for r in records if r.topic == "/daq/volts"]
    assert {v["segment"] for v in volts} == {1, 2}
    assert volts[-1]["run"] == 2 and drv.health()["errors_by_kind"] == {"overrun": 1}
    assert np.allclose(volts[3]["volts"][0], [fake_uldaq.value(c, 60) for c in range(16)])
    board.plugged = False
    step(0.1)
    assert drv.health()["errors_by_kind"]["disconnect"] == 1
    board.plugged = True
    assert drv.connect()
    step(0.5)
    assert drv.health()["reconnects"] == 1
    assert [r.data["segment"] for r in records if r.topic == "/daq/volts"][-1] == 3
    drv.stop()
