"""Command-line options as car-config overrides: ports, the cloud, the vehicle id."""

from __future__ import annotations

import argparse
from typing import Any

from gateway.cli.exits import UsageError
from gateway.core.address import parse_host_port
from gateway.runtime import config
from gateway.runtime.config import CarConfig


def port_overrides(device: str, path: str, *, mock: bool = False) -> dict[str, Any]:
    """Config overrides that point ``device`` at ``path`` (CAN: an slcan adapter there)
    and read it."""
    if device != "can":
        return {f"devices.{device}.port": path, f"devices.{device}.enabled": True}
    out: dict[str, Any] = {"devices.can.interface": "slcan", "devices.can.channel": path,
                           "devices.can.enabled": True}
    if mock:  # the emulated adapter needs no settle time after opening
        out["devices.can.sleep_after_open_s"] = 0.0
    return out


def uplink_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """``--cloud HOST:PORT --token T --cafile CA --drain-timeout S`` as config overrides."""
    out: dict[str, Any] = {}
    cloud = getattr(args, "cloud", None)
    if cloud:
        first, *more = [x.strip() for x in cloud.split(",")]
        try:
            out["uplink.host"], out["uplink.port"] = parse_host_port(first)
            for item in more:
                parse_host_port(item)
        except ValueError:
            raise UsageError(f"--cloud {cloud!r}: expected HOST:PORT[,HOST:PORT...]") from None
        out["uplink.alternates"] = ",".join(more)
    for opt, key in (("token", "uplink.token"), ("cafile", "uplink.cafile"),
                     ("drain_timeout", "uplink.drain_timeout_s")):
        if getattr(args, opt, None) is not None:
            out[key] = getattr(args, opt)
    return out


def gateway_config(args: argparse.Namespace, *, mock: bool = False) -> CarConfig:
    """The car file of ``-c`` with the command line's overrides. Without a file, a mock run
    is the reference car (every device emulated) and a real run reads only the devices
    ``--port`` names: a real car's devices are what its file or command line says."""
    cfg = config.load(args.config)
    if args.config is None and not mock:
        cfg = config.without_devices(cfg)
    overrides: dict[str, Any] = {}
    if args.vehicle:
        overrides["vehicle.id"] = args.vehicle
    for item in args.port or []:
        device, sep, path = item.partition("=")
        if not sep:
            raise UsageError(f"--port {item!r}: expected DEVICE=PATH")
        overrides.update(port_overrides(device, path))
    overrides.update(uplink_overrides(args))
    if getattr(args, "foxglove", None):
        overrides["live.foxglove"] = args.foxglove
    if getattr(args, "nmea_rate", None):  # the driver expects what the emulator sends
        overrides["devices.nmea.rate_hz"] = args.nmea_rate
    return config.with_overrides(cfg, **overrides) if overrides else cfg
