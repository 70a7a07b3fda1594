"""The emulated NMEA receiver: its sentences, its baud budget, and the real driver on a pty."""

from __future__ import annotations

import dataclasses
import itertools
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from drivers.nmea import NmeaDecoder, NmeaDriver, decode_capture
from firmware_mocks.faults import Fault, FaultSchedule
from firmware_mocks.nmea_gps import (
    SUPPORTED_SENTENCES,
    NmeaGpsEmulator,
    render_epoch,
)
from firmware_mocks.plant_interface import KinematicState
from firmware_mocks.pty_link import PtyPort
from firmware_mocks.trajectory import TrackTrajectory
from gateway.core.clock import Clock
from gateway.core.errors import ConfigError
from gateway.core.record import Record
from tests.polling import wait_for

PLANT = TrackTrajectory()
POSITION_TOL_DEG = 1e-6


@dataclasses.dataclass(frozen=True)
class NoFixPlant:
    """The trajectory with the receiver reporting no fix."""

    inner: TrackTrajectory = PLANT

    def kinematics(self, t_s: float) -> KinematicState:
        return dataclasses.replace(self.inner.kinematics(t_s), gps_fix=False)


def _emulator(plant: object = PLANT, **kw: object) -> NmeaGpsEmulator:
    return NmeaGpsEmulator(plant, Clock(), PtyPort(), **kw)  # type: ignore[arg-type]


def _topic(records: list[Record], topic: str) -> list[Record]:
    return [r for r in records if r.topic == topic]


def _stamp_ns(fix: Record) -> int:
    return fix.data["timestamp"]["sec"] * 10**9 + fix.data["timestamp"]["nsec"]


def _plant_at(fix: Record) -> KinematicState:
    """The plant state at the fix's own GPS time."""
    return PLANT.kinematics((_stamp_ns(fix) - PLANT.start_utc_ns) / 1e9)


def _matches_plant(fix: Record) -> bool:
    s = _plant_at(fix)
    return (abs(fix.data["latitude"] - s.latitude_deg) <= POSITION_TOL_DEG
            and abs(fix.data["longitude"] - s.longitude_deg) <= POSITION_TOL_DEG)


# -- sentences, without a port -----------------------------------------------------------

@pytest.mark.parametrize("t_s", [0.0, 5.2, 12.0, 47.4])
def test_epoch_decodes_to_the_plant_state(t_s: float) -> None:
    state = PLANT.kinematics(t_s)
    data = NmeaGpsEmulator.epoch_bytes(state)
    assert data.count(b"\r\n") == len(render_epoch(state)) and data.endswith(b"\r\n")
    records, stats = decode_capture(data, strict=True)
    assert stats["errors"] == {}
    assert set(stats["sentence_types"]) == set(SUPPORTED_SENTENCES)
    (fix,) = _topic(records, "/gps/fix")
    assert _stamp_ns(fix) == state.utc_ns and fix.t_ns == state.utc_ns
    assert _matches_plant(fix)
    assert fix.data["altitude"] == pytest.approx(state.altitude_m)
    (vel,) = _topic(records, "/gps/velocity")
    assert vel.data["speed_m_s"] == pytest.approx(state.speed_m_s, abs=1e-3)
    assert vel.data["course_deg"] == pytest.approx(state.course_deg % 360, abs=0.006)
    (status,) = _topic(records, "/gps/status")
    assert status.data == {"satellites": state.satellites, "pdop": state.pdop,
                           "hdop": state.hdop, "vdop": state.vdop, "fix_quality": 1}
    (tim,) = _topic(records, "/gps/time")
    assert tim.data["source"] == "nmea" and tim.data["utc"].endswith("Z")


@pytest.mark.parametrize("talker", ["GP", "GN", "GL", "GA", "BD", "GB"])
def test_every_talker_decodes(talker: str) -> None:
    records, stats = decode_capture(NmeaGpsEmulator.epoch_bytes(PLANT.kinematics(3.0), talker),
                                    strict=True)
    assert stats["errors"] == {} and talker in stats["talkers"]
    assert len(_topic(records, "/gps/fix")) == 1


def test_no_fix_forms_give_no_position() -> None:
    state = NoFixPlant().kinematics(8.0)
    data = NmeaGpsEmulator.epoch_bytes(state)
    assert b",V," in data and b",,,,,0,00," in data
    records, stats = decode_capture(data, strict=True)
    assert stats["errors"] == {}
    assert _topic(records, "/gps/fix") == [] and _topic(records, "/gps/velocity") == []
    (status,) = _topic(records, "/gps/status")
    assert status.data["fix_quality"] == 0 and status.data["satellites"] == 0
    # The void RMC's date is not trusted; only ZDA, which has no status, sets the time.
    without_zda = NmeaGpsEmulator.epoch_bytes(state, "GN", ("RMC", "VTG", "GGA", "GSA"))
    assert _topic(decode_capture(without_zda, strict=True)[0], "/gps/time") == []


def test_epochs_follow_the_rate_and_missed_ones_are_lost() -> None:
    emu = _emulator(baud=115200)
    assert emu.produce(0.0).count(b"RMC") == 1
    assert emu.produce(0.1) == b""
    assert emu.produce(0.2).count(b"RMC") == 1
    assert emu.produce(0.4).count(b"RMC") == 1
    assert emu.produce(10.0).count(b"RMC") == 1  # no backlog after a long pause
    assert emu.produce(10.4).count(b"RMC") == 2  # one late epoch is still sent
    assert emu.epochs_sent == 6


def test_baud_budget_drops_sentences_like_a_receiver() -> None:
    emu = _emulator()  # 9600 baud at 5 Hz: 192 bytes per epoch
    assert emu.epoch_budget_bytes == 192
    burst = emu.produce(12.0)
    assert 0 < len(burst) <= 192 and emu.dropped_sentences > 0
    assert [ln[3:6] for ln in burst.splitlines()] == [b"RMC", b"VTG", b"GGA"]
    records, stats = decode_capture(burst, strict=True)
    assert stats["errors"] == {} and len(_topic(records, "/gps/fix")) == 1
    slow = _emulator(rate_hz=1.0)  # 960 bytes: everything fits
    everything = slow.produce(12.0)
    assert slow.dropped_sentences == 0
    assert everything == NmeaGpsEmulator.epoch_bytes(PLANT.kinematics(12.0))


def test_bad_configuration_is_refused() -> None:
    for kw in ({"rate_hz": 0}, {"talker": "XX"}, {"sentences": ("GGA", "HDT")},
               {"sentences": ()}, {"baud": 0}):
        with pytest.raises(ConfigError):
            _emulator(**kw)


@pytest.mark.parametrize("seed", range(5))
def test_corrupted_stream_never_yields_a_wrong_fix(seed: int) -> None:
    """Deterministic twin of the pty corruption test: 150 epochs through the decoder."""
    emu = _emulator(faults=FaultSchedule((Fault("corrupt", 0.0, 100.0, 0.003),)), seed=seed)
    decoder = NmeaDecoder(strict=True)
    truth = [PLANT.kinematics(k / 5) for k in range(150)]
    fixes: list[Record] = []
    for k in range(150):
        t = k / 5
        fixes += _topic(decoder.feed(emu.faults.corrupt(emu.produce(t), t, emu.rng), t), "/gps/fix")
    assert sum(decoder.stats()["errors"].values()) > 10
    assert len(fixes) > 100
    for fix in fixes:  # the position is some true epoch's, whatever the stamp
        assert any(abs(fix.data["latitude"] - s.latitude_deg) <= POSITION_TOL_DEG
                   and abs(fix.data["longitude"] - s.longitude_deg) <= POSITION_TOL_DEG
                   for s in truth)


# -- on a pty, through the real driver ---------------------------------------------------

Rig = Callable[..., tuple[NmeaGpsEmulator, NmeaDriver, list[Record]]]


@pytest.fixture
def pty_rig(tmp_path: Path) -> Iterator[Rig]:
    """Start an emulator on a pty and the driver on its path; always stop both."""
    made: list[NmeaGpsEmulator | NmeaDriver] = []

    def start(*, faults: FaultSchedule = FaultSchedule(), speedup: float = 1.0,
              seed: int = 0) -> tuple[NmeaGpsEmulator, NmeaDriver, list[Record]]:
        clock = Clock(speedup)
        emu = NmeaGpsEmulator(PLANT, clock, PtyPort(tmp_path / "gps"), faults=faults, seed=seed)
        emu.start()
        made.append(emu)
        records: list[Record] = []
        drv = NmeaDriver(emu.port.path, 9600, records.append, clock)
        drv.start()
        made.append(drv)
        return emu, drv, records

    try:
        yield start
    finally:
        for obj in reversed(made):
            obj.stop()
    leaked = [t.name for t in threading.enumerate() if t.name in ("driver-nmea", "emu-nmea")]
    assert leaked == []




def test_driver_reads_fixes_at_the_epoch_rate(pty_rig: Rig) -> None:
    _emu, drv, records = pty_rig()
    assert wait_for(lambda: len(_topic(records, "/gps/fix")) >= 7, 4.0)
    fixes = _topic(records, "/gps/fix")
    stamps = [_stamp_ns(f) for f in fixes]
    # At 5 Hz the GPS stamps step by exactly 0.2 s: one fix per epoch, none lost or doubled.
    assert all(b - a == 200_000_000 for a, b in itertools.pairwise(stamps))
    assert all(_matches_plant(f) for f in fixes)
    assert all(r.t_ns == r.recv_ns and r.t_ns is not None for r in records)
    assert {r.topic for r in records} >= {"/gps/fix", "/gps/velocity", "/gps/status",
                                         "/gps/time"}
    h = drv.health()
    assert h["connected"] and h["frames"] >= 21 and h["records"] == len(records)
    assert h["errors_by_kind"].get("checksum", 0) == 0


def test_corruption_is_counted_and_never_gives_a_wrong_fix(pty_rig: Rig) -> None:
    _emu, drv, records = pty_rig(faults=FaultSchedule((Fault("corrupt", 0.0, 100.0, 0.003),)),
                             speedup=4.0)
    assert wait_for(lambda: drv.health()["errors"] >= 3 and
                     len(_topic(records, "/gps/fix")) >= 10, 4.0)
    fixes = _topic(records, "/gps/fix")
    truth = [PLANT.kinematics(k / 5) for k in range(int(_emu.clock.elapsed_s() * 5) + 10)]
    for fix in fixes:
        assert any(abs(fix.data["latitude"] - s.latitude_deg) <= POSITION_TOL_DEG
                   and abs(fix.data["longitude"] - s.longitude_deg) <= POSITION_TOL_DEG
                   for s in truth)
    assert set(drv.health()["errors_by_kind"]) & {"checksum", "parse", "no_checksum"}


def test_unplug_makes_the_driver_reconnect_and_fixes_resume(pty_rig: Rig) -> None:
    _emu, drv, records = pty_rig(faults=FaultSchedule((Fault("unplug", 0.6, 0.5),)))
    assert wait_for(lambda: drv.health()["reconnects"] >= 1, 4.0)
    before = len(_topic(records, "/gps/fix"))
    assert wait_for(lambda: len(_topic(records, "/gps/fix")) >= before + 3, 3.0)
    h = drv.health()
    assert h["connected"] and h["gaps"] >= 1
    fixes = _topic(records, "/gps/fix")
    assert all(_matches_plant(f) for f in fixes)
    stamps = [_stamp_ns(f) for f in fixes]
    assert max(b - a for a, b in itertools.pairwise(stamps)) >= 400_000_000  # the unplug
