"""`sungate doctor` against the emulators on ptys: each device found, at the baud the
emulated WTGAHRS1 was left at, and the car file it writes reads them all."""

from __future__ import annotations

import json
from collections import Counter

import pytest

from gateway.runtime import config
from tests.integration.conftest import cat, wait_for_ports

pytestmark = pytest.mark.integration


def test_doctor_finds_every_emulated_device_and_its_car_file_works(procs, tmp_path):
    ports_file = tmp_path / "ports.json"
    emu = procs.start("emulate", "--ports", str(ports_file), "--dir", str(tmp_path / "dev"),
                      "--wtgahrs1-baud", "57600")  # not the WTGAHRS1's usual 9600 or 115200
    ports = wait_for_ports(ports_file, emu)
    args = [a for path in ports.values() for a in ("--port", path)]
    res = procs.run("doctor", "--only-given", *args, "--json", "--data", str(tmp_path),
                    timeout=120)
    assert res.returncode == 0, res.stderr
    report = json.loads(res.stdout)
    assert set(report) >= {"serial", "can", "clock", "disk", "config"}
    found = {s["port"]: s for s in report["serial"]}
    assert found[ports["wtgahrs1"]]["device"] == "wtgahrs1"
    assert found[ports["wtgahrs1"]]["baud"] == 57600
    assert found[ports["nmea"]]["device"] == "nmea"
    assert found[ports["daq"]]["device"] == "usb2000"
    assert "serial" in found[ports["daq"]]["detail"]
    assert found[ports["can"]]["device"] == "slcan"
    assert report["clock"]["ok"] is True  # the emulated GPS runs on this machine's clock
    assert report["disk"]["writable"] is True and report["disk"]["free_mb"] > 0
    car = tmp_path / "car.toml"
    car.write_text(report["config"])
    cfg = config.load(car)
    assert cfg.devices.wtgahrs1.baud == 57600 and cfg.devices.can.interface == "slcan"
    run = procs.run("run", "-c", str(car), "--data", str(tmp_path / "data"), "--duration", "4",
                    timeout=90)
    assert run.returncode == 0, run.stderr
    topics = Counter(r["topic"] for r in cat(procs, str(tmp_path / "data")))
    for topic in ("/imu/accel", "/gps/fix", "/daq/volts", "/can/raw"):
        assert topics[topic] > 0, topic


def test_doctor_says_what_it_cannot_open_and_checks_a_car_file(procs, tmp_path):
    bad = tmp_path / "car.toml"
    bad.write_text('[devices.can]\ncontroller = "tesla"\n')
    res = procs.run("doctor", "--only-given", "--port", str(tmp_path / "nothing"),
                    "-c", str(bad), "--data", str(tmp_path), "--listen", "0.05", timeout=60)
    assert res.returncode == 0, res.stderr
    assert f"{tmp_path / 'nothing'}: cannot open" in res.stdout
    assert "devices.can.controller = 'tesla'" in res.stdout
    assert "a car file for what was found" in res.stdout
