"""The built-in DBCs, rebasing, and MotorDecoder against the real Team Arrow capture."""

from __future__ import annotations

import functools
import math
import re
import statistics
import struct
from pathlib import Path

import can
import cantools
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers import can_dbc
from drivers.can_dbc import IdMap, MotorDecoder, SignalMap, SignalRef
from drivers.can_frame import CAN_ERR_BUSOFF, CanFrame, error_frame, to_message
from drivers.motor_can import decode_capture

CAPTURE = "can/teamarrow_ws22_canlog_2013-07-18_19-15-03.csv"
KARLDING = "can/wavesculptor_22.karlding.dbc"
UBC = "can/ubcsolar_brightside_mitsuba.dbc"


def ws22_db():
    return can_dbc.load_dbc(can_dbc.builtin_dbc_path("wavesculptor22"))


def capture_frames(shared_data) -> list[CanFrame]:
    """The Team Arrow CSV as frames (data column reversed into wire order, README)."""
    rows = (shared_data / CAPTURE).read_text().splitlines()[1:]
    out = []
    for row in rows:
        cols = [c.strip() for c in row.split(",")]
        out.append(CanFrame(int(cols[1], 16), int(cols[3], 16).to_bytes(8, "big")[::-1]))
    return out


@pytest.fixture(scope="module")
def capture_log(shared_data, tmp_path_factory):
    """The capture converted into a python-can candump .log (10 ms apart: it has no time)."""
    path = tmp_path_factory.mktemp("can") / "teamarrow.log"
    writer = can.Logger(str(path))
    for k, frame in enumerate(capture_frames(shared_data)):
        writer.on_message_received(to_message(frame, timestamp=1_374_000_000 + k * 0.01,
                                              channel="can0"))
    writer.stop()
    return path


def test_builtin_dbcs_load_strictly_and_match_spec_vectors():
    db = ws22_db()
    assert len(db.messages) == 21
    enc = db.encode_message
    assert enc("MotorDriveCommand", {"MotorVelocitySetpoint": -1500,
                                     "MotorCurrentSetpoint": 0.0075}).hex() == "0080bbc48fc2f53b"
    assert enc("MotorDriveCommand", {"MotorVelocitySetpoint": 20000,
                                     "MotorCurrentSetpoint": 0.5}).hex() == "00409c460000003f"
    assert enc("MotorDriveCommand", {"MotorVelocitySetpoint": -20000,
                                     "MotorCurrentSetpoint": 0.25}).hex() == "00409cc60000803e"
    assert enc("MotorDriveCommand", {"MotorVelocitySetpoint": 0,
                                     "MotorCurrentSetpoint": 0.3}).hex() == "000000009a99993e"
    assert enc("MotorPowerCommand", {"ReservedMotorPower": 0, "BusCurrentLimit": 1.0}).hex() \
        == "000000000000803f"
    assert enc("ActiveMotorChange", {"ActiveMotorChangeText": int.from_bytes(b"ACTMOT", "little"),
                                     "ActiveMotor": 5}).hex() == "4143544d4f540500"
    assert enc("VelocityMeasurement", {"MotorVelocity": 1200, "VehicleVelocity": 15.3}) == \
        struct.pack("<ff", 1200, 15.3)
    periods = {m.name: m.cycle_time for m in db.messages if m.cycle_time}
    assert periods["BusMeasurement"] == 200 and periods["IDInfo"] == 1000
    assert periods["MotorDriveCommand"] == 100
    mit = can_dbc.load_dbc(can_dbc.builtin_dbc_path("mitsuba"))
    f0 = mit.get_message_by_name("Mitsuba_Frame0")
    assert f0.frame_id == 0x08850225 and f0.is_extended_frame
    values = dict(BatteryVoltage=118.5, BatteryCurrent=0, BatteryCurrentDirection=0,
                  MotorCurrentPeakAverage=0, FETTemperature=35, MotorRotatingSpeed=0,
                  PWMDuty=0, LeadAngle=0)
    assert f0.encode(values).hex() == "ed0000c001000000"
    values.update(BatteryVoltage=100, BatteryCurrent=12, BatteryCurrentDirection=1,
                  MotorCurrentPeakAverage=20, FETTemperature=40, MotorRotatingSpeed=800,
                  PWMDuty=50, LeadAngle=10)
    assert f0.encode(values).hex() == "c830480102193228"


def test_capture_decodes_like_the_karlding_dbc_frame_for_frame(shared_data, capture_log):
    """Project DBC at base 0x400 vs the reference DBC at 0x80 (ids − 0x380)."""
    ref = cantools.database.load_file(str(shared_data / KARLDING))
    records, stats = decode_capture(capture_log)
    decoded = [r for r in records if r.topic.startswith("/motor/") and r.topic != "/motor/state"]
    by_topic = {}
    compared = 0
    raw = [r for r in records if r.topic == "/can/raw"]
    assert len(raw) == stats["frames"] == 11_881
    it = iter(decoded)
    for rec in raw:
        ident = rec.data["id"]
        if not 0x400 <= ident <= 0x417:
            continue
        ours = next(it)
        while (ours.topic.startswith("/motor/Motor") and ours.topic.endswith("Command")) or \
                ours.topic == "/motor/DriverControlsIdentification":
            ours = next(it)
        theirs = ref.decode_message(ident - 0x380, bytes.fromhex(rec.data["data_hex"]),
                                    decode_choices=False)
        name = ref.get_message_by_frame_id(ident - 0x380).name
        assert ours.topic == f"/motor/{name}"
        assert ours.t_ns == rec.t_ns
        for sig, value in theirs.items():
            assert ours.data[sig] == value or (math.isnan(value) and math.isnan(ours.data[sig]))
        assert set(ours.data) == set(theirs)
        by_topic[name] = by_topic.get(name, 0) + 1
        compared += 1
    assert compared == 518 * 8 + 103 * 7
    assert stats["errors"] == {}
    assert by_topic["BusMeasurement"] == 518 and by_topic["IDInfo"] == 103


def test_capture_check_values(capture_log):
    records, stats = decode_capture(capture_log)
    first = {}
    for r in records:
        first.setdefault(r.topic, r.data)
    assert first["/motor/BusMeasurement"]["BusVoltage"] == pytest.approx(13.6805, abs=1e-4)
    assert first["/motor/HeatsinkMotorTempMeasurement"]["HeatsinkTemp"] == \
        pytest.approx(20.586, abs=1e-3)
    assert first["/motor/HeatsinkMotorTempMeasurement"]["MotorTemp"] == \
        pytest.approx(75.196, abs=1e-3)
    assert first["/motor/DspBoardTempMeasurement"]["DspBoardTemp"] == pytest.approx(27.748,
                                                                                   abs=1e-3)
    assert first["/motor/OdometerBusAhMeasurement"]["Odometer"] == pytest.approx(-250.81, abs=0.01)
    ident = first["/motor/IDInfo"]
    assert ident["TritiumID"].to_bytes(4, "little") == b"T088" and ident["SerialNumber"] == 9300
    states = [r.data for r in records if r.topic == "/motor/state"]
    assert len(states) == 518
    rpm = [s["speed_rpm"] for s in states]
    assert statistics.median(rpm) == pytest.approx(-78.9, abs=0.1) and min(rpm) > -125
    for s in states:  # vehicle speed = rpm · 2π · 0.25 m / 60 in the capture
        assert s["speed_m_s"] == pytest.approx(s["speed_rpm"] * 2 * math.pi * 0.25 / 60,
                                               rel=1e-5, abs=1e-6)
    assert {s["limit_flags"] for s in states} <= {0, 1, 2, 4, 0x20, 0x30}
    assert {s["error_flags"] for s in states} == {0}
    drives = [r.data for r in records if r.topic == "/motor/MotorDriveCommand"]
    assert len(drives) == 993
    assert {d["MotorVelocitySetpoint"] for d in drives} <= {0.0, -1500.0}
    assert max(d["MotorCurrentSetpoint"] for d in drives) == pytest.approx(0.2495, abs=1e-4)
    assert {r.data["BusCurrentLimit"] for r in records if r.topic == "/motor/MotorPowerCommand"} \
        == {1.0}
    # The driver-controls switch frame 0x505 and the BMU are not in the WS22 DBC.
    assert stats["unknown_ids"]["0x505"] == 993 and stats["unknown_ids"]["0x600"] > 0


def test_capture_with_the_reference_dbc_by_path(shared_data, capture_log):
    _, stats = decode_capture(capture_log, dbc=shared_data / KARLDING, base_address=0x400)
    assert stats["decoded"] == 518 * 8 + 103 * 7
    _, own_ids = decode_capture(capture_log, dbc=shared_data / KARLDING)
    assert own_ids["decoded"] == 0  # the reference DBC's own ids are 0x80..0x97


def test_the_other_log_formats(tmp_path, shared_data):
    frames = capture_frames(shared_data)[:300]
    for suffix in (".asc", ".csv", ".blf", ".trc", ".log.gz"):
        path = tmp_path / f"cap{suffix}"
        writer = can.Logger(str(path))
        for k, f in enumerate(frames):
            writer.on_message_received(to_message(f, timestamp=1_374_000_000 + k * 0.01,
                                                  channel=0))
        writer.stop()
        records, stats = decode_capture(path)
        assert stats["frames"] == 300, suffix
        assert sum(r.topic == "/motor/BusMeasurement" for r in records) > 5, suffix


def test_decoder_counts_unknown_short_error_and_remote_frames():
    dec = MotorDecoder(ws22_db(), id_map=IdMap(((0x400, 0x400), (0x500, 0x500))))
    recs = dec.decode(CanFrame(0x123, bytes(8)), 1)
    recs += dec.decode(CanFrame(0x402, bytes(4)), 2)
    recs += dec.decode(error_frame(CAN_ERR_BUSOFF), 3)
    recs += dec.decode(CanFrame(0x402, remote=True, dlc=8), 4)
    assert [r.topic for r in recs] == ["/can/raw"] * 4
    assert recs[2].data["error"] and recs[3].data["remote"]
    assert dec.counters.errors == {"short_frame": 1, "error_frame": 1, "bus_off": 1}
    assert dec.counters.unknown_ids[0x123] == 1


def test_non_finite_values_are_flagged_not_published_as_state():
    db = ws22_db()
    smap = SignalMap.build("wavesculptor22", db, {})
    dec = MotorDecoder(db, signal_map=smap)
    dec.decode(CanFrame(0x402, struct.pack("<ff", float("inf"), 2.0)), 1)
    recs = dec.decode(CanFrame(0x403, struct.pack("<ff", 100.0, 2.5)), 2)
    state = recs[-1].data
    assert recs[-1].topic == "/motor/state"
    assert state["bus_voltage_v"] is None and state["bus_current_a"] == 2.0
    assert dec.counters.errors["non_finite"] == 1
    assert '"BusVoltage":null' in dec.decode(CanFrame(0x402, struct.pack(
        "<ff", float("nan"), 0)), 3)[1].to_json()


@given(st.integers(0, 0x7FF), st.sampled_from([0x80, 0x400, 0x420, 0x600]))
def test_id_map_round_trips(ident, base):
    m = IdMap(((0x80, base),))
    dbc_id = m.to_dbc(ident, False)
    if dbc_id is not None:
        assert m.to_wire(dbc_id, False) == ident or not base <= ident < base + 0x20
    assert m.to_dbc(ident, True) == ident
    if base != 0x80:
        assert m.to_dbc(0x81, False) is None  # the DBC's own window is shadowed


def test_signal_map_presets_and_errors():
    db = ws22_db()
    smap = SignalMap.build("wavesculptor22", db, {"phase_current_a":
                                                  "PhaseCurrentMeasurement.PhaseCurrentC*2"})
    assert smap.fields["phase_current_a"] == SignalRef("PhaseCurrentMeasurement",
                                                       "PhaseCurrentC", 2.0)
    assert smap.trigger == "VelocityMeasurement"
    assert "bus_ah" not in SignalMap.build("wavesculptor22", db, {"bus_ah": "none"}).fields
    with pytest.raises(ValueError,
                       match=re.escape("signals.speed_rpm = 'Nope.X': no message 'Nope'")):
        SignalMap.build("wavesculptor22", db, {"speed_rpm": "Nope.X"})
    with pytest.raises(ValueError, match="has no signal 'X'"):
        SignalMap.build("wavesculptor22", db, {"speed_rpm": "Status.X"})
    with pytest.raises(ValueError, match=re.escape("not Message.Signal")):
        SignalMap.build("wavesculptor22", db, {"speed_rpm": "bad"})
    assert SignalRef.parse("-A.b*0.5") == SignalRef("A", "b", -0.5)


def test_ubc_dbc_decodes_emulated_mitsuba_frames(shared_data):
    from firmware_mocks.mitsuba import MitsubaDevice
    from firmware_mocks.trajectory import TrackTrajectory

    plant = TrackTrajectory()
    ubc = cantools.database.load_file(str(shared_data / UBC))
    own = MitsubaDevice()
    from_ubc = MitsubaDevice(can_dbc.load_dbc(shared_data / UBC))
    for t in (0.0, 5.0, 30.0):
        m = plant.motor(t)
        for device in (own, from_ubc):
            replies = device.handle(CanFrame(0x08F89540, b"\x07", extended=True), t, plant)
            assert [f.arbitration_id for f in replies] == [0x08850225, 0x08950225, 0x08A50225]
            f0 = ubc.decode_message(replies[0].arbitration_id, replies[0].data)
            assert f0["BatteryVoltage"] == pytest.approx(m.bus_voltage_v, abs=0.25)
            assert f0["MotorRotatingSpeed"] == round(abs(m.rpm))
            assert f0["BatteryCurrent"] == round(abs(m.bus_current_a))
            assert f0["FETTemperature"] == 30
            f1 = ubc.decode_message(replies[1].arbitration_id, replies[1].data)
            assert f1["AcceleratorPosition"] == pytest.approx(100 * min(1, m.throttle), abs=0.25)
            f2 = ubc.decode_message(replies[2].arbitration_id, replies[2].data)
            assert f2["OverHeatLevel"] == 0 and f2["MotorLock"] == 0
    only_frame1 = own.handle(CanFrame(0x08F89540, b"\x02", extended=True), 1.0, plant)
    assert [f.arbitration_id for f in only_frame1] == [0x08950225]
    rtr = own.handle(CanFrame(0x08850225, extended=True, remote=True, dlc=8), 1.0, plant)
    assert len(rtr) == 1 and rtr[0].arbitration_id == 0x08850225
    # The UBC DBC's request signal cannot hold the mask: 0x07 reads as 2
    # (docs/devices/can.md, "Mitsuba M2096D (unverified)").
    assert ubc.decode_message(0x08F89540, b"\x07")["RequestForFrames"] == 2


def test_mitsuba_state_through_the_ubc_dbc(shared_data):
    db = can_dbc.load_dbc(shared_data / UBC)
    smap = SignalMap.build("mitsuba", db, {}, wheel_radius_m=0.28)
    assert "error_flags" not in smap.fields  # the UBC DBC splits the error bits
    dec = MotorDecoder(db, signal_map=smap)
    data = bytes.fromhex("c830480102193228")  # 100 V, 12 A negative, 800 rpm
    state = dec.decode(CanFrame(0x08850225, data, extended=True), 1)[-1].data
    assert state["bus_voltage_v"] == 100 and state["bus_current_a"] == -12
    assert state["speed_rpm"] == 800
    assert state["speed_m_s"] == pytest.approx(800 * 2 * math.pi * 0.28 / 60)
    assert state["heatsink_temp_c"] == 40 and state["phase_current_a"] == 20


def _same_values(fast: dict, slow: dict) -> bool:
    """Equal keys in the same order, equal values of the same type (NaN equals NaN)."""
    if list(fast) != list(slow):
        return False
    for k, a in fast.items():
        b = slow[k]
        if type(a) is not type(b):
            return False
        if not (a == b or (isinstance(a, float) and math.isnan(a) and math.isnan(b))):
            return False
    return True


@functools.cache
def _fast_messages(shared: str) -> list[tuple[str, cantools.database.can.Message, object]]:
    paths = [can_dbc.builtin_dbc_path("wavesculptor22"), can_dbc.builtin_dbc_path("mitsuba"),
             Path(shared) / "can" / "wavesculptor_22.karlding.dbc",
             Path(shared) / "can" / "ubcsolar_brightside_mitsuba.dbc"]
    return [(p.name, m, f) for p in paths for m in can_dbc.load_dbc(p).messages
            if (f := can_dbc.struct_decoder(m)) is not None]


@given(st.data())
def test_struct_decoder_equals_cantools_on_every_message(shared_data, data):
    for name, msg, fast in _fast_messages(str(shared_data)):
        payload = data.draw(st.binary(min_size=msg.length, max_size=8))
        assert _same_values(fast(payload), msg.decode(payload, decode_choices=False)), \
            (name, msg.name, payload.hex())


def test_struct_decoder_covers_the_ws22_and_declines_what_it_cannot_do(shared_data):
    ws22 = can_dbc.load_dbc(can_dbc.builtin_dbc_path("wavesculptor22"))
    declined = [m.name for m in ws22.messages if can_dbc.struct_decoder(m) is None]
    assert declined == ["ActiveMotorChange"]  # a 48-bit text field: cantools decodes it
    ubc = can_dbc.load_dbc(shared_data / "can" / "ubcsolar_brightside_mitsuba.dbc")
    for msg in ubc.messages:
        if msg.is_multiplexed() or any(s.scale != 1 or s.offset != 0 or s.start % 8
                                       for s in msg.signals):
            assert can_dbc.struct_decoder(msg) is None, msg.name
    # a message with a gap and signals out of byte order keeps the DBC's key order
    db = cantools.database.can.Database()
    sigs = [cantools.database.can.Signal("B", 32, 16, is_signed=True),
            cantools.database.can.Signal("A", 0, 8)]
    msg = cantools.database.can.Message(0x123, "Gap", 8, sigs, strict=False)
    db.messages.append(msg)
    db.refresh()
    fast = can_dbc.struct_decoder(msg)
    assert fast is not None
    payload = bytes.fromhex("07000000FEFF0000")
    slow = msg.decode(payload, decode_choices=False)
    assert fast(payload) == slow == {"B": -2, "A": 7} and list(fast(payload)) == list(slow)
