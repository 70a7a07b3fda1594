"""Real captures back on ports (`sungate emulate --replay`), read by the real drivers in
`sungate run` exactly as from the live devices."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter

import can
import pytest

from drivers.can_frame import CanFrame, to_message
from tests.integration.conftest import cat, wait_for_ports

pytestmark = pytest.mark.integration

SUNGATE = [sys.executable, "-m", "gateway.cli"]


def _decode(device: str, path) -> list[dict]:
    out = subprocess.run([*SUNGATE, "decode", device, str(path)], capture_output=True,
                         text=True, check=True, timeout=60)
    return [json.loads(line) for line in out.stdout.splitlines()]


def _replay_and_run(procs, tmp_path, replay: str, port_of: str, *extra_emu: str,
                    duration: str = "4") -> list[dict]:
    ports_file = tmp_path / "ports.json"
    others = [f"--no-{d}" for d in ("wtgahrs1", "nmea", "can", "daq") if d != port_of]
    emu = procs.start("emulate", "--ports", str(ports_file), "--dir", str(tmp_path / "dev"),
                      "--replay", replay, *others, *extra_emu)
    ports = wait_for_ports(ports_file, emu)
    assert set(ports) == {port_of}
    res = procs.run("run", "--data", str(tmp_path / "data"), "--vehicle", "car1",
                    "--port", f"{port_of}={ports[port_of]}", "--duration", duration,
                    timeout=90)
    assert res.returncode == 0, res.stderr
    return cat(procs, str(tmp_path / "data"))


def test_a_wit_capture_replayed_reads_as_the_unit(procs, tmp_path, shared_data):
    capture = shared_data / "witmotion" / "wtgahrs2_heyjdp_readme.bin"
    want = {json.dumps(r["data"], sort_keys=True) for r in _decode("wtgahrs1", capture)
            if r["topic"] == "/imu/accel"}
    records = _replay_and_run(procs, tmp_path, f"wtgahrs1={capture}", "wtgahrs1", "--loop")
    got = [r for r in records if r["topic"] == "/imu/accel"]
    assert len(got) >= 5  # the 32-packet capture, looped
    assert {json.dumps(r["data"], sort_keys=True) for r in got} <= want


def test_an_nmea_log_replayed_gives_its_fixes(procs, tmp_path, shared_data):
    capture = shared_data / "nmea" / "bu353s4.log"
    want = {(r["data"]["latitude"], r["data"]["longitude"]) for r in _decode("nmea", capture)
            if r["topic"] == "/gps/fix"}
    records = _replay_and_run(procs, tmp_path, f"nmea={capture}", "nmea", "--loop",
                              "--speed", "4")
    got = {(r["data"]["latitude"], r["data"]["longitude"]) for r in records
           if r["topic"] == "/gps/fix"}
    assert got and got <= want


def test_a_can_log_replayed_through_slcan_gives_its_frames(procs, tmp_path, shared_data):
    rows = (shared_data / "can" / "teamarrow_ws22_canlog_2013-07-18_19-15-03.csv"
            ).read_text().splitlines()[1:401]
    frames = []
    for row in rows:
        cols = [c.strip() for c in row.split(",")]
        frames.append(CanFrame(int(cols[1], 16), int(cols[3], 16).to_bytes(8, "big")[::-1]))
    log = tmp_path / "capture.log"
    writer = can.Logger(str(log))
    for k, frame in enumerate(frames):  # 5 ms apart: 2 s of bus
        writer.on_message_received(to_message(frame, timestamp=1_374_000_000 + k * 0.005,
                                              channel="can0"))
    writer.stop()
    records = _replay_and_run(procs, tmp_path, f"can={log}", "can")
    got = [(int(r["data"]["id"]), r["data"]["data_hex"]) for r in records
           if r["topic"] == "/can/raw"]
    want = [(f.arbitration_id, f.data.hex()) for f in frames]
    assert got == want  # every frame, once, in order: nothing lost or invented
    topics = Counter(r["topic"] for r in records)
    assert any(t.startswith("/motor/") for t in topics)  # decoded as from the controller


def test_a_sungate_logs_raw_channel_replayed_gives_the_same_fixes(procs, tmp_path):
    car = tmp_path / "car.toml"
    car.write_text("[devices.nmea]\nraw = true\n")  # log the bytes as read on /raw/nmea
    first = procs.run("run", "--mock", "-c", str(car), "--data", str(tmp_path / "first"),
                      "--duration", "5", timeout=90)
    assert first.returncode == 0, first.stderr
    recorded = cat(procs, str(tmp_path / "first"))
    want = {(r["data"]["latitude"], r["data"]["longitude"]) for r in recorded
            if r["topic"] == "/gps/fix"}
    assert want and any(r["topic"] == "/raw/nmea" for r in recorded)
    second = tmp_path / "second"
    second.mkdir()
    records = _replay_and_run(procs, second, f"nmea={tmp_path / 'first'}", "nmea",
                              duration="7")
    got = {(r["data"]["latitude"], r["data"]["longitude"]) for r in records
           if r["topic"] == "/gps/fix"}
    assert len(got) >= len(want) // 2 and got <= want  # the drive's own positions again
