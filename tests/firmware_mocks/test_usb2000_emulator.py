"""The emulated DAQ board: its command model, the plant through inverse transfer functions,
and the real stream backend + driver against it on a pty, with every fault."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from drivers.daq import stream_protocol as sp
from drivers.daq.config import DaqConfig
from drivers.daq.driver import DaqDriver
from drivers.daq.sensors import reference_channels
from firmware_mocks.faults import Fault, FaultSchedule
from firmware_mocks.pty_link import PtyPort
from firmware_mocks.trajectory import TrackTrajectory
from firmware_mocks.usb2000 import (
    BoardSettings,
    PlantSource,
    Usb2000Board,
    Usb2000Emulator,
    plant_values,
)
from gateway.core.clock import Clock
from tests.polling import wait_for


def _talk(board: Usb2000Board, *lines: str, t_s: float = 0.0) -> list[str]:
    for line in lines:
        board.handle(line, t_s)
    return [f.text for f in sp.StreamDecoder().feed(b"".join(board.take_output()))]


def test_identification_and_configuration_replies():
    board = Usb2000Board()
    assert _talk(board, "?DEV:MFGSER", "?dev:id", "?AI", "?AISCAN:STATUS") == [
        "DEV:MFGSER=01D3A5F2", "DEV:ID=USB-2000 (sungate emulator)", "AI=16",
        "AISCAN:STATUS=IDLE"]
    assert _talk(board, "AISCAN:RATE=300", "AISCAN:RATE=7") == [
        "AISCAN:RATE=300.030003", "AISCAN:RATE=7.000007"]  # the 1 MHz pacer's nearest
    assert _talk(board, "AIQUEUE:CLEAR", "AIQUEUE{1}:CHAN=3", "AIQUEUE{0}:CHAN=3",
                 "AIQUEUE{0}:RANGE=BIP2PT5V", "AIQUEUE{0}:CHMODE=DIFF", "AIQUEUE{1}:CHAN=9",
                 "AIQUEUE{1}:CHMODE=DIFF", "?AIQUEUE:COUNT") == [
        "AIQUEUE:CLEAR", "NAK:AIQUEUE{1}:CHAN=3", "AIQUEUE{0}:CHAN=3",
        "AIQUEUE{0}:RANGE=BIP2PT5V", "AIQUEUE{0}:CHMODE=DIFF", "AIQUEUE{1}:CHAN=9",
        "NAK:AIQUEUE{1}:CHMODE=DIFF", "AIQUEUE:COUNT=2"]
    assert _talk(board, "AISCAN:START", "AISCAN:RATE=10", "FOO", "AISCAN:STOP",
                 "AISCAN:START") == ["AISCAN:START=1", "NAK:AISCAN:RATE=10", "NAK:FOO",
                                     "AISCAN:STOP", "AISCAN:START=2"]


def test_blocks_are_contiguous_quantised_and_seeded():
    def make():
        board = Usb2000Board(BoardSettings(clock_error_ppm=0.0, noise_v=0.001),
                             lambda _t: np.linspace(-4, 4, 16), seed=5)
        _talk(board, "AISCAN:RATE=1000", "AISCAN:BLOCKSIZE=50", "AISCAN:START")
        for k in range(1, 11):
            board.acquire(k * 0.02)
        return [f for f in sp.StreamDecoder().feed(b"".join(board.take_output()))
                if isinstance(f, sp.DataBlock)]

    blocks = make()
    assert [b.first_scan for b in blocks] == [0, 50, 100, 150]  # 201 scans taken: 4 blocks
    volts = -5 + np.concatenate([b.counts for b in blocks]) * (10 / 65536)
    assert np.allclose(volts.mean(axis=0), np.linspace(-4, 4, 16), atol=3e-4)
    assert 0.0007 < volts.std(axis=0).mean() < 0.0013
    assert all(np.array_equal(a.counts, b.counts) for a, b in zip(blocks, make(), strict=True))


def test_the_fifo_overflows_when_nobody_reads():
    board = Usb2000Board(BoardSettings(fifo_scans=100))
    _talk(board, "AISCAN:RATE=1000", "AISCAN:BLOCKSIZE=20", "AISCAN:START")
    board.acquire(0.05)
    sent = board.take_output()
    board.acquire(0.5, unsent_scans=sum(20 for _ in sent))  # the host took nothing
    frames = sp.StreamDecoder().feed(b"".join(board.take_output()))
    assert [f.text for f in frames if isinstance(f, sp.Event)] == ["AISCAN:STATUS=OVERRUN"]
    assert _talk(board, "?AISCAN:STATUS") == ["AISCAN:STATUS=OVERRUN"]


def test_the_plant_arrives_through_the_inverse_transfer_functions():
    cmap = reference_channels()
    plant = TrackTrajectory()
    src = PlantSource(plant, cmap)
    volts = src(30.0)
    p, e = plant.power(30.0), plant.environment(30.0)
    assert volts[1] == pytest.approx(p.bus_current_a / 10)  # KXK-36: 10 A/V
    assert volts[0] == pytest.approx(p.bus_voltage_v / 30)  # KSD-4U: 30 V/V
    assert volts[4] == pytest.approx((e.ambient_temp_c + 50) / 50)  # Pt100 transmitter
    assert volts[6] == pytest.approx(5.0 * (0.1 + 0.8 * 2.5 / 5))  # YB-68 at 2.5 bar
    assert volts[10] == pytest.approx(2.5)  # the 5 V rail through its divider
    assert plant_values(cmap, p, e)["tire_rr"] == 2.5


# -- on a pty -----------------------------------------------------------------------------

@pytest.fixture
def pty_rig(tmp_path):
    made = []

    def make(faults=(), speedup=4.0, **settings):
        clock = Clock(speedup)
        emu = Usb2000Emulator(TrackTrajectory(), clock, PtyPort(tmp_path / "daq"),
                              faults=FaultSchedule(tuple(faults)), seed=3)
        emu.start()
        records = []
        drv = DaqDriver(DaqConfig(port=str(tmp_path / "daq"), reply_timeout_s=0.5, **settings),
                        reference_channels(), records.append, clock)
        made.append((drv, emu))
        drv.start()
        return drv, emu, records, clock

    yield make
    for drv, emu in made:
        drv.stop()
        emu.stop()


def _kinds(drv):
    return [e["kind"] for e in drv.health()["events"]]


def test_values_and_actual_rate_through_the_stream_backend(pty_rig):
    drv, _emu, records, _clock = pty_rig(speedup=2.0, rate_hz=300.0)
    assert wait_for(lambda: sum(r.topic == "/daq/volts" for r in records) >= 20, 15)
    h = drv.health()
    assert h["rate_hz"] == pytest.approx(300.030003) and h["requested_rate_hz"] == 300.0
    assert h["device"]["serial"] == "01D3A5F2" and h["errors"] == 0
    temp = [r for r in records if r.topic == "/env/temperature"][-1].data
    assert temp["celsius"] == pytest.approx(22.0, abs=0.02)
    assert temp["array_celsius"] == pytest.approx(42.0, abs=0.02)
    tires = [r for r in records if r.topic == "/tire/pressure"][-1].data
    assert all(tires[w] == pytest.approx(2.5, abs=0.005) for w in ("fl", "fr", "rl", "rr"))
    light = [r for r in records if r.topic == "/env/light"][-1].data
    assert light["out_of_range"] == ["lux", "irradiance_w_m2"]  # 96 klx: the 65 klx sensor


def test_dropped_and_corrupted_blocks_start_new_segments(pty_rig):
    # bad_crc lasts 0.6 s: a loaded host may still be restarting the scan after the gap
    drv, emu, records, _clock = pty_rig([Fault("drop_blocks", 1.5, 0.15),
                                         Fault("bad_crc", 3.0, 0.6)])
    assert wait_for(lambda: len(drv.health()["events"]) >= 2 and emu.blocks_corrupted, 15)
    assert wait_for(lambda: drv.health()["segment"] >= 5, 10)  # each gap: block + restart
    h = drv.health()
    assert _kinds(drv)[:2] == ["gap", "gap"] and h["errors_by_kind"]["bad_crc"] >= 1
    assert h["drops"] >= 20 and emu.blocks_dropped >= 1
    volts = [r.data for r in records if r.topic == "/daq/volts"]
    for a, b in itertools.pairwise(volts):
        if a["segment"] == b["segment"]:  # never glued: inside a segment every scan is there
            assert b["first_index"] == a["first_index"] + len(a["volts"])


def test_overrun_stall_and_unplug_recover(pty_rig):
    drv, emu, records, clock = pty_rig([Fault("overrun", 1.5, 0.1), Fault("stall", 3.0, 2.5),
                                        Fault("unplug", 7.0, 1.5)], stall_s=1.0)
    assert wait_for(lambda: clock.elapsed_s() > 10.5 and drv.health()["connected"], 20)
    assert wait_for(lambda: sum(r.topic == "/daq/volts" and r.data["segment"] ==
                                drv.health()["segment"] for r in records) >= 5, 10)
    kinds = _kinds(drv)
    assert kinds[0] == "overrun" and "stall" in kinds and "disconnect" in kinds
    h = drv.health()
    assert h["reconnects"] >= 1 and h["restarts"] >= 2 and emu.overruns >= 1
    segs = [r.data["segment"] for r in records if r.topic == "/daq/volts"]
    assert segs == sorted(segs) and segs[-1] >= 3  # the stall may end in a reopen
