"""``sungate doctor [--port PATH]... [--json]``: find the car's devices and check the car.

Lists the serial ports (pyserial's ``list_ports``: path, ``/dev/serial/by-id`` name, USB
VID:PID, serial number) and any ``--port`` given, and asks each what speaks on it: it
listens at every baud the WTGAHRS1 can use for WIT packets, NMEA sentences or DAQ stream
frames, and asks a silent port the read-only questions of :data:`drivers.identify.QUERIES`
(the DAQ board's serial number, an slcan adapter's version). No device setting is
changed. Then the CAN interfaces (socketcan links), the clock (GPS time against system
time when a GPS answered), the data disk (free space, write + fsync rate) and the car
file; the report ends with a car TOML of what was found, on stable by-id paths.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import serial
from serial.tools import list_ports

from drivers.identify import QUERIES, Found, Listener
from drivers.serial_link import LINK_ERRORS, open_serial
from drivers.wtgahrs1 import PROBE_ORDER
from gateway.cli.arguments import positive_float
from gateway.cli.exits import EXIT_OK
from gateway.core.errors import ConfigError
from gateway.runtime import config

BY_ID = Path("/dev/serial/by-id")
QUERY_BAUD = 115200  # USB CDC devices (the DAQ board, slcan adapters) ignore the baud
SOCKETCAN_TYPE = "280"  # ARPHRD_CAN in /sys/class/net/*/type
#: python-can interfaces that find their USB adapters without opening them (socketcan is
#: read from /sys; serial, virtual and udp "configs" are not devices).
DETECTABLE = ("pcan", "kvaser", "gs_usb", "cantact", "ixxat", "vector")


@dataclass
class PortReport:
    """One serial port and what answered on it."""

    port: str
    by_id: str = ""
    usb: str = ""  # VID:PID
    serial_number: str = ""
    device: str | None = None
    baud: int | None = None
    detail: str = ""

    def to_json(self) -> dict[str, Any]:
        """The CONTRACT's ``serial`` entry, with where the port is."""
        return {"port": self.port, "device": self.device, "baud": self.baud,
                "detail": self.detail, "by_id": self.by_id, "usb": self.usb,
                "serial_number": self.serial_number}


def _by_id_names() -> dict[str, str]:
    """``/dev/ttyUSB0`` → its ``/dev/serial/by-id/...`` name."""
    out: dict[str, str] = {}
    with contextlib.suppress(OSError):
        for link in BY_ID.iterdir():
            out[os.path.realpath(link)] = str(link)
    return out


def serial_ports(extra: Iterable[str]) -> list[PortReport]:
    """The system's serial ports (USB ones first) and the ``--port`` paths given."""
    names = _by_id_names()
    reports: dict[str, PortReport] = {}
    for info in sorted(list_ports.comports(), key=lambda i: (i.vid is None, i.device)):
        usb = f"{info.vid:04x}:{info.pid:04x}" if info.vid is not None else ""
        reports[info.device] = PortReport(info.device, names.get(info.device, ""), usb,
                                          info.serial_number or "")
    for path in extra:
        real = os.path.realpath(path)
        if path not in reports and real not in reports:
            reports[path] = PortReport(path, names.get(real, ""))
    return list(reports.values())


def _listen(link: serial.SerialBase, listener: Listener, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        data = link.read(4096)
        if data:
            listener.feed(data, time.time_ns())


def probe(port: str, listen_s: float, bauds: Iterable[int] = PROBE_ORDER
          ) -> tuple[Found | None, int | None, Listener | None, str]:
    """(what answered, at which baud, its listener, an error) for one port."""
    last: Listener | None = None
    for baud in bauds:
        try:
            link = open_serial(port, baud, 0.05)
        except LINK_ERRORS as exc:
            return None, None, None, f"cannot open: {exc}"
        try:
            last = Listener()
            link.reset_input_buffer()
            _listen(link, last, listen_s)
            found = last.verdict()
            if found is not None:
                return found, baud, last, ""
        finally:
            with contextlib.suppress(*LINK_ERRORS):
                link.close()
    try:
        link = open_serial(port, QUERY_BAUD, 0.05)
    except LINK_ERRORS as exc:
        return None, None, last, f"cannot open: {exc}"
    try:
        for _device, question in QUERIES:
            asked = Listener()
            link.reset_input_buffer()
            link.write(question)
            link.flush()
            _listen(link, asked, listen_s)
            found = asked.verdict()
            if found is not None:
                return found, QUERY_BAUD, asked, ""
    except LINK_ERRORS as exc:
        return None, None, last, f"write failed: {exc}"
    finally:
        with contextlib.suppress(*LINK_ERRORS):
            link.close()
    heard = last.heard if last is not None else 0
    return None, None, last, f"nothing recognised ({heard} bytes at the last baud)"


def can_interfaces() -> list[dict[str, Any]]:
    """SocketCAN links (``ip link`` type can) with their state, and the USB adapters
    python-can can detect through their vendors' libraries (:data:`DETECTABLE`)."""
    out: list[dict[str, Any]] = []
    with contextlib.suppress(OSError):
        for net in sorted(Path("/sys/class/net").iterdir()):
            try:
                if (net / "type").read_text().strip() != SOCKETCAN_TYPE:
                    continue
                state = (net / "operstate").read_text().strip()
            except OSError:
                continue
            out.append({"interface": "socketcan", "channel": net.name, "state": state})
    previous = logging.root.manager.disable
    logging.disable(logging.WARNING)  # a vendor library that is not installed says so loudly
    try:
        found = can.detect_available_configs(interfaces=list(DETECTABLE))
    except Exception as exc:  # a broken vendor library must not end the doctor
        found = []
        out.append({"interface": "python-can", "channel": "", "state": f"detection failed: "
                    f"{exc}"})
    finally:
        logging.disable(previous)
    for cfg in found:
        out.append({"interface": str(cfg.get("interface")), "channel": str(cfg.get("channel")),
                    "state": "detected"})
    return out


def clock_check(listeners: Iterable[Listener]) -> dict[str, Any]:
    """GPS UTC against system time, from the newest RMC a GPS gave."""
    for listener in listeners:
        if listener.gps_utc_ns is not None and listener.gps_seen_ns is not None:
            offset = (listener.gps_seen_ns - listener.gps_utc_ns) / 1e9
            return {"gps_utc_ns": listener.gps_utc_ns, "system_ns": listener.gps_seen_ns,
                    "system_minus_gps_s": round(offset, 3),
                    "ok": abs(offset) < 2.0,
                    "note": "the gateway disciplines its clock to GPS time when they differ"}
    return {"gps_utc_ns": None, "ok": None, "note": "no GPS with a fix answered"}


def disk_check(data_dir: Path, test_bytes: int = 1 << 20) -> dict[str, Any]:
    """Free space where the log goes, and the write + fsync rate of a small test file."""
    target = data_dir if data_dir.exists() else next(
        (p for p in data_dir.absolute().parents if p.exists()), Path("/"))
    usage = shutil.disk_usage(target)
    out: dict[str, Any] = {"path": str(data_dir), "free_mb": round(usage.free / 2**20, 1),
                           "total_mb": round(usage.total / 2**20, 1)}
    piece = os.urandom(64 * 1024)
    try:
        with tempfile.NamedTemporaryFile(dir=target, prefix=".sungate-doctor-") as f:
            t0 = time.perf_counter()
            written = 0
            fsyncs = 0
            while written < test_bytes:
                f.write(piece)
                f.flush()
                os.fsync(f.fileno())
                written += len(piece)
                fsyncs += 1
            elapsed = max(time.perf_counter() - t0, 1e-9)
        out.update(write_mb_s=round(written / 2**20 / elapsed, 1),
                   fsyncs_per_s=round(fsyncs / elapsed, 1), writable=True)
    except OSError as exc:
        out.update(writable=False, error=str(exc))
    return out


def car_toml(found: Iterable[PortReport], can: Iterable[dict[str, Any]]) -> str:
    """A car file for what was found, on the stable by-id paths where there are any."""
    lines = ['[vehicle]', 'id = "car1"  # your car\'s id', '']
    for r in found:
        path = r.by_id or r.port
        if r.device == "wtgahrs1":
            lines += ["[devices.wtgahrs1]", f'port = "{path}"', f"baud = {r.baud}", ""]
        elif r.device == "nmea":
            lines += ["[devices.nmea]", f'port = "{path}"', f"baud = {r.baud}", ""]
        elif r.device == "usb2000":
            lines += ["[devices.daq]", 'backend = "stream"', f'port = "{path}"', ""]
        elif r.device == "slcan":
            lines += ["[devices.can]", 'interface = "slcan"', f'channel = "{path}"', ""]
    if not any(r.device == "slcan" for r in found):
        for link in can:
            lines += ["[devices.can]", 'interface = "socketcan"', f'channel = "{link["channel"]}"',
                      ""]
            break
    return "\n".join(lines).rstrip() + "\n"


def run(args: argparse.Namespace) -> int:
    """Probe, check, report."""
    ports = serial_ports(args.port or [])
    if args.only_given:
        ports = [r for r in ports if r.port in (args.port or [])]
    listeners: list[Listener] = []
    for r in ports:
        found, baud, listener, error = probe(r.port, args.listen)
        if listener is not None:
            listeners.append(listener)
        if found is not None:
            r.device, r.baud, r.detail = found.device, baud, found.detail
        else:
            r.detail = error
    can = can_interfaces()
    report: dict[str, Any] = {
        "serial": [r.to_json() for r in ports], "can": can, "clock": clock_check(listeners),
        "disk": disk_check(Path(args.data)),
        "config": car_toml([r for r in ports if r.device], can)}
    if args.config:
        try:
            cfg = config.load(args.config)
            named = [n for n in ("wtgahrs1", "nmea", "can", "daq")
                     if getattr(cfg.devices, n).enabled]
            report["car_file"] = {"path": args.config, "ok": True, "devices": named}
        except ConfigError as exc:
            report["car_file"] = {"path": args.config, "ok": False, "error": str(exc)}
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        _print_report(report, sys.stdout)
    return EXIT_OK


def _print_report(report: dict[str, Any], out: Any) -> None:
    print("serial ports:", file=out)
    if not report["serial"]:
        print("  none found (give --port PATH for a port the system does not list)", file=out)
    for s in report["serial"]:
        name = f" ({s['by_id']})" if s["by_id"] else ""
        usb = f" usb {s['usb']}" if s["usb"] else ""
        what = f"{s['device']} at {s['baud']} baud: {s['detail']}" if s["device"] \
            else s["detail"]
        print(f"  {s['port']}{name}{usb}: {what}", file=out)
    print("CAN interfaces:", file=out)
    for c in report["can"] or [{"interface": "none", "channel": "-", "state": ""}]:
        print(f"  {c['interface']} {c['channel']} {c['state']}".rstrip(), file=out)
    clock = report["clock"]
    if clock["gps_utc_ns"] is None:
        print(f"clock: {clock['note']}", file=out)
    else:
        print(f"clock: system - GPS = {clock['system_minus_gps_s']:+.3f} s "
              f"({'ok' if clock['ok'] else 'WRONG: check the system time'})", file=out)
    d = report["disk"]
    speed = f", {d['write_mb_s']} MB/s with fsync, {d['fsyncs_per_s']} fsyncs/s" \
        if d.get("writable") else f", NOT writable: {d.get('error')}"
    print(f"disk: {d['path']}: {d['free_mb']} MB free of {d['total_mb']}{speed}", file=out)
    if "car_file" in report:
        c = report["car_file"]
        state = f"ok, devices: {', '.join(c['devices']) or 'none'}" if c["ok"] else c["error"]
        print(f"car file {c['path']}: {state}", file=out)
    print("\na car file for what was found:\n", file=out)
    print(report["config"], end="", file=out)


def configure_parser(p: argparse.ArgumentParser) -> None:
    """``sungate doctor`` options."""
    p.add_argument("--port", action="append", metavar="PATH",
                   help="also probe this port (a pty, a port the system does not list); "
                   "repeatable")
    p.add_argument("--only-given", action="store_true",
                   help="probe only the --port paths, not the system's serial ports")
    p.add_argument("--json", action="store_true", help="the report as JSON")
    p.add_argument("-c", "--config", metavar="CAR.toml", help="also check this car file")
    p.add_argument("--data", default="data", metavar="DIR",
                   help="where the log would go (free space, write + fsync rate)")
    p.add_argument("--listen", type=positive_float, default=0.4, metavar="S",
                   help="seconds to listen at each baud (default 0.4)")
    p.set_defaults(func=run)
