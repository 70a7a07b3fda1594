"""``sungate service install [-c CAR.toml] [--dry-run]``: the gateway as a systemd service.

Writes a unit (``Type=notify``: the gateway says READY once logging, pings the watchdog
from its health loop only while the logger is writing, and says STOPPING; ``Restart=
always``; a dedicated user in ``dialout``; ``ProtectSystem=strict`` with only the data
directory writable; started after the car file's devices appear) and udev rules that give
the car file's USB serial devices stable names (``/dev/sungate/<device>``).
"""

from __future__ import annotations

import argparse
import os
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

from gateway.cli.doctor import PortReport, serial_ports
from gateway.cli.exits import EXIT_OK, UsageError
from gateway.runtime import config
from gateway.runtime.config import CarConfig

UNIT_NAME = "sungate.service"
UNIT_DIR = Path("etc/systemd/system")
RULES_PATH = Path("etc/udev/rules.d/70-sungate.rules")
SERIAL_DEVICES = ("wtgahrs1", "nmea", "daq")  # [devices.*] with a serial port


def escape_path(path: str) -> str:
    """``systemd-escape --path``: the unit-name form of a path (``/dev/ttyUSB0`` →
    ``dev-ttyUSB0``)."""
    trimmed = path.strip("/")
    if not trimmed:
        return "-"
    out = []
    for i, ch in enumerate(trimmed):
        if ch == "/":
            out.append("-")
        elif (ch.isascii() and (ch.isalnum() or ch in ":_")) or (ch == "." and i > 0):
            out.append(ch)
        else:
            out += [f"\\x{b:02x}" for b in ch.encode()]
    return "".join(out)


def device_paths(cfg: CarConfig) -> dict[str, str]:
    """The car file's devices that sit on a /dev path: {device: path}."""
    out = {name: getattr(cfg.devices, name).port for name in SERIAL_DEVICES
           if getattr(cfg.devices, name).enabled}
    can = cfg.devices.can
    if can.enabled and can.interface == "slcan":
        out["can"] = can.channel
    return {k: v for k, v in out.items() if v.startswith("/dev/")}


def sungate_command() -> list[str]:
    """How systemd starts this installation of sungate."""
    beside = Path(sys.executable).parent / "sungate"  # the venv this one runs in
    exe = str(beside) if beside.exists() else shutil.which("sungate")
    return [exe] if exe else [sys.executable, "-m", "gateway.cli"]


def unit_text(cfg: CarConfig, car_file: Path, *, user: str, data_dir: Path,
              watchdog_s: int) -> str:
    """The systemd unit of the gateway for the car file ``car_file``."""
    devices = [f"{escape_path(p)}.device" for p in device_paths(cfg).values()]
    command = shlex.join([*sungate_command(), "run", "-c", str(car_file), "--data",
                          str(data_dir)])
    after = " ".join(["network-online.target", "time-sync.target", *devices])
    lines = [
        "# Written by `sungate service install`; see README, \"The gateway as a service\".",
        "[Unit]",
        f"Description=sungate gateway of vehicle {cfg.vehicle.id}",
        f"After={after}",
        "Wants=network-online.target",
    ]
    if devices:
        lines.append(f"Wants={' '.join(devices)}")
    lines += [
        "StartLimitIntervalSec=0",
        "",
        "[Service]",
        "Type=notify",
        "NotifyAccess=main",
        f"ExecStart={command}",
        f"WatchdogSec={watchdog_s}",
        "Restart=always",
        "RestartSec=2",
        "TimeoutStopSec=60",  # the uplink drains up to drain_timeout_s (30 s) on stop
        f"User={user}",
        f"Group={user}",
        "SupplementaryGroups=dialout",
        "ProtectSystem=strict",
        f"ReadWritePaths={data_dir}",
        "ProtectHome=read-only",
        "PrivateTmp=yes",
        "NoNewPrivileges=yes",
        "",
        "[Install]",
        "WantedBy=multi-user.target",
    ]
    return "\n".join(lines) + "\n"


def udev_rules(cfg: CarConfig, ports: list[PortReport]) -> str:
    """Rules naming the car file's USB serial devices ``/dev/sungate/<device>``."""
    by_path: dict[str, PortReport] = {}
    for r in ports:
        for path in (r.port, r.by_id):
            if path:
                by_path[os.path.realpath(path)] = r
    lines = ["# Written by `sungate service install`: stable names for the car's devices.",
             '# Point the car file at /dev/sungate/<device> once they exist.']
    for device, path in device_paths(cfg).items():
        r = by_path.get(os.path.realpath(path))
        if r is None or not r.usb:
            lines.append(f"# {device}: {path} is not a USB serial device here; no rule")
            continue
        vid, pid = r.usb.split(":")
        match = f'SUBSYSTEM=="tty", ATTRS{{idVendor}}=="{vid}", ATTRS{{idProduct}}=="{pid}"'
        if r.serial_number:
            match += f', ATTRS{{serial}}=="{r.serial_number}"'
        lines.append(f'{match}, SYMLINK+="sungate/{device}", GROUP="dialout", MODE="0660"')
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> int:
    """Print (``--dry-run``) or write the unit and the rules."""
    if args.action != "install":
        raise UsageError(f"unknown service action {args.action!r}; allowed: install")
    car_file = Path(args.config).absolute() if args.config else None
    if car_file is None:
        raise UsageError("service install: give the car file (-c CAR.toml)")
    cfg = config.load(car_file)
    unit = unit_text(cfg, car_file, user=args.user, data_dir=Path(args.data),
                     watchdog_s=args.watchdog)
    rules = udev_rules(cfg, serial_ports([]))
    if args.dry_run:
        print(f"# {Path('/') / UNIT_DIR / UNIT_NAME}\n{unit}\n# {Path('/') / RULES_PATH}\n"
              f"{rules}", end="")
        return EXIT_OK
    root = Path(args.root)
    unit_path, rules_path = root / UNIT_DIR / UNIT_NAME, root / RULES_PATH
    for path, text in ((unit_path, unit), (rules_path, rules)):
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
        print(f"wrote {path}")
    verify = verify_unit(unit_path)
    if verify:
        print(verify)
    print(f"next, as root:\n  useradd --system --groups dialout {args.user}\n"
          f"  install -d -o {args.user} -g {args.user} {args.data}\n"
          "  udevadm control --reload && udevadm trigger\n"
          f"  systemctl daemon-reload && systemctl enable --now {UNIT_NAME}")
    return EXIT_OK


def verify_unit(path: Path) -> str:
    """``systemd-analyze verify`` of the unit where systemd is installed ("" elsewhere)."""
    exe = shutil.which("systemd-analyze")
    if exe is None:
        return ""
    res = subprocess.run([exe, "verify", str(path)], capture_output=True, text=True,
                         timeout=60, check=False)
    return f"systemd-analyze verify: {'ok' if res.returncode == 0 else res.stderr.strip()}"


def configure_parser(p: argparse.ArgumentParser) -> None:
    """``sungate service`` options."""
    p.add_argument("action", choices=("install",), help="install: the unit and udev rules")
    p.add_argument("-c", "--config", metavar="CAR.toml", help="the car file the service runs")
    p.add_argument("--dry-run", action="store_true", help="print them instead of writing")
    p.add_argument("--user", default="sungate", help="the service's user (default sungate)")
    p.add_argument("--data", default="/var/lib/sungate", metavar="DIR",
                   help="the log folder, the one writable path (default /var/lib/sungate)")
    p.add_argument("--watchdog", type=int, default=30, metavar="S",
                   help="WatchdogSec: restart when the log stops growing this long (30)")
    p.add_argument("--root", default="/", metavar="DIR",
                   help="install under this root (default /; for images and tests)")
    p.set_defaults(func=run)
