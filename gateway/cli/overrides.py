"""Command-line options as car-config overrides: ports, the cloud, the vehicle id."""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

from gateway.cli.exits import UsageError
from gateway.core.address import parse_host_port
from gateway.mcaplog.retention import DEFAULT_DESTINATION
from gateway.runtime import config
from gateway.runtime.config import CarConfig, DestinationConfig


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


def uplink_overrides(args: argparse.Namespace, cfg: CarConfig | None = None
                     ) -> dict[str, Any]:
    """``--cloud ... --token T --cafile CA --drain-timeout S`` as config overrides.

    One ``--cloud HOST:PORT[,HOST:PORT...]`` sets ``[uplink]`` host, port and alternates
    (receivers of one destination, tried in turn); given several times (or as
    ``NAME=HOST:PORT...``), the destinations are exactly those, in order: each keeps the
    settings of the car file's destination of its name, the i-th named like the file's
    i-th destination, else ``cloud``, ``cloud-2``, ...
    """
    out: dict[str, Any] = {}
    clouds = getattr(args, "cloud", None) or []
    clouds = [clouds] if isinstance(clouds, str) else list(clouds)
    file_dests = cfg.uplink.destinations if cfg is not None else ()
    if len(clouds) == 1 and "=" not in clouds[0] and not file_dests:
        (out["uplink.host"], out["uplink.port"]), more = _receivers(clouds[0])
        out["uplink.alternates"] = ",".join(f"{h}:{p}" for h, p in more)
    elif clouds:
        out["uplink.destinations"] = _cloud_destinations(clouds, file_dests)
        out["uplink.host"], out["uplink.alternates"] = "", ""
    for opt, key in (("token", "uplink.token"), ("cafile", "uplink.cafile"),
                     ("drain_timeout", "uplink.drain_timeout_s")):
        if getattr(args, opt, None) is not None:
            out[key] = getattr(args, opt)
    return out


def _receivers(value: str) -> tuple[tuple[str, int], list[tuple[str, int]]]:
    """The first receiver and the alternates of one ``--cloud`` value."""
    try:
        first, *more = [parse_host_port(x.strip()) for x in value.split(",")]
    except ValueError:
        raise UsageError(f"--cloud {value!r}: expected [NAME=]HOST:PORT[,HOST:PORT...]"
                         ) from None
    return first, more


def _cloud_destinations(values: list[str], file_dests: tuple[DestinationConfig, ...]
                        ) -> tuple[DestinationConfig, ...]:
    """The destinations of repeated ``--cloud [NAME=]HOST:PORT[,...]`` options."""
    by_name = {d.name: d for d in file_dests}
    out: list[DestinationConfig] = []
    for i, value in enumerate(values):
        name, sep, addresses = value.rpartition("=")
        if not sep:
            name = file_dests[i].name if i < len(file_dests) else \
                DEFAULT_DESTINATION if i == 0 else f"{DEFAULT_DESTINATION}-{i + 1}"
        if any(d.name == name for d in out):
            raise UsageError(f"--cloud {value!r}: a second destination named {name!r}; "
                             "name each one: --cloud NAME=HOST:PORT")
        (host, port), more = _receivers(addresses)
        base = by_name.get(name) or DestinationConfig(name=name)
        out.append(dataclasses.replace(base, name=name, host=host, port=port,
                                       alternates=",".join(f"{h}:{p}" for h, p in more)))
    return tuple(out)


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
    overrides.update(uplink_overrides(args, cfg))
    if getattr(args, "foxglove", None):
        overrides["live.foxglove"] = args.foxglove
    if getattr(args, "nmea_rate", None):  # the driver expects what the emulator sends
        overrides["devices.nmea.rate_hz"] = args.nmea_rate
    return config.with_overrides(cfg, **overrides) if overrides else cfg
