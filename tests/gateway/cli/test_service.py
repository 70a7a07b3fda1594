"""`sungate service install`: the unit and the udev rules, checked by systemd's own tools
where the machine has them."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from gateway.cli.app import main
from gateway.cli.doctor import PortReport
from gateway.cli.service import escape_path, udev_rules, unit_text
from gateway.runtime import config

CAR = ('[vehicle]\nid = "car9"\n'
       '[devices.wtgahrs1]\nport = "/dev/serial/by-id/usb-1a86_USB_Serial-if00-port0"\n'
       '[devices.can]\ninterface = "slcan"\nchannel = "/dev/ttyACM1"\n'
       '[devices.nmea]\nport = "/dev/ttyUSB7"\n')


@pytest.mark.parametrize("path", ["/dev/serial/by-id/usb-1a86_USB_Serial-if00-port0",
                                  "/dev/ttyACM1", "/dev/a b/\u00fc.x", "/.hidden/x-y", "/"])
def test_paths_are_escaped_as_systemd_escape_does(path: str):
    exe = shutil.which("systemd-escape")
    if exe is None:
        pytest.skip("systemd-escape is not installed here")
    want = subprocess.run([exe, "--path", path], capture_output=True, text=True,
                          check=True).stdout.strip()
    assert escape_path(path) == want


def test_the_unit_runs_the_car_file_under_systemd_rules(tmp_path: Path):
    car = tmp_path / "car.toml"
    car.write_text(CAR)
    unit = unit_text(config.load(car), car, user="sungate", data_dir=Path("/var/lib/sg"),
                     watchdog_s=30)
    for line in ("Type=notify", "WatchdogSec=30", "Restart=always", "User=sungate",
                 "SupplementaryGroups=dialout", "ProtectSystem=strict",
                 "ReadWritePaths=/var/lib/sg", "WantedBy=multi-user.target"):
        assert f"\n{line}\n" in unit, line
    assert f"run -c {car} --data /var/lib/sg" in unit
    after = next(ln for ln in unit.splitlines() if ln.startswith("After="))
    assert r"dev-serial-by\x2did-usb\x2d1a86_USB_Serial\x2dif00\x2dport0.device" in after
    assert "dev-ttyACM1.device" in after and "dev-ttyUSB7.device" in after


def test_udev_rules_name_the_usb_devices_of_the_car_file(tmp_path: Path):
    car = tmp_path / "car.toml"
    car.write_text(CAR)
    ports = [PortReport("/dev/ttyUSB7", "", "1a86:7523", "A1B2"),
             PortReport("/dev/ttyACM1", "", "")]
    rules = udev_rules(config.load(car), ports)
    assert ('SUBSYSTEM=="tty", ATTRS{idVendor}=="1a86", ATTRS{idProduct}=="7523", '
            'ATTRS{serial}=="A1B2", SYMLINK+="sungate/nmea", GROUP="dialout", MODE="0660"'
            in rules)
    assert "# can: /dev/ttyACM1 is not a USB serial device here; no rule" in rules


def test_dry_run_prints_and_install_writes_a_unit_systemd_accepts(tmp_path: Path, capsys):
    car = tmp_path / "car.toml"
    car.write_text(CAR)
    assert main(["service", "install", "-c", str(car), "--dry-run"]) == 0
    printed = capsys.readouterr().out
    assert "# /etc/systemd/system/sungate.service" in printed and "Type=notify" in printed
    assert "# /etc/udev/rules.d/70-sungate.rules" in printed
    root = tmp_path / "root"
    assert main(["service", "install", "-c", str(car), "--root", str(root)]) == 0
    out = capsys.readouterr().out
    unit = root / "etc/systemd/system/sungate.service"
    assert unit.read_text() in printed and (root / "etc/udev/rules.d/70-sungate.rules").exists()
    if shutil.which("systemd-analyze"):
        assert "systemd-analyze verify: ok" in out, out


def test_install_needs_a_car_file(capsys):
    assert main(["service", "install", "--dry-run"]) == 2
    assert "give the car file" in capsys.readouterr().err
