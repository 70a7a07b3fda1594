"""``sungate decode DEVICE FILE``: a raw capture as JSON records, with decode stats."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from drivers import motor_can, nmea, wtgahrs1
from drivers.daq import capture as daq_capture
from gateway.cli.exits import EXIT_OK, UsageError
from gateway.core.record import Record

# A device's capture decoder: bytes -> (records, stats).
DECODERS: dict[str, Callable[[bytes], tuple[Iterable[Record], dict[str, Any]]]] = {
    "wtgahrs1": wtgahrs1.decode_capture,
    "nmea": nmea.decode_capture,
    "daq": daq_capture.decode_capture,
}


def run(args: argparse.Namespace) -> int:
    """Decode a raw capture: JSON records on stdout, JSON stats on stderr."""
    if args.device == "can":
        if args.file == "-":
            raise UsageError("decode can: needs a file (the log format comes from its suffix)")
        records, stats = motor_can.decode_capture(args.file, args.dbc, args.base_address)
    else:
        records, stats = DECODERS[args.device](_read_input(args.file))
    out = sys.stdout
    for rec in records:
        out.write(rec.to_json())
        out.write("\n")
    out.flush()
    print(json.dumps(stats), file=sys.stderr)
    return EXIT_OK


def _read_input(name: str) -> bytes:
    if name == "-":
        return sys.stdin.buffer.read()
    path = Path(name)
    try:
        return path.read_bytes()
    except OSError as exc:
        raise UsageError(f"{path}: cannot read: {exc.strerror or exc}") from None


def can_address(text: str) -> int:
    """An integer in any base Python reads (0x400 or 1024)."""
    try:
        return int(text, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer (0x400 or 1024): {text!r}") from None


def configure_parser(p: argparse.ArgumentParser) -> None:
    """``sungate decode`` options."""
    p.add_argument("device", choices=(*DECODERS, "can"),
                   help="wtgahrs1: WIT binary packets; nmea: NMEA 0183 text; can: a python-can "
                   "log (.log candump, .asc, .blf, .csv, .trc); daq: the DAQ stream protocol's "
                   "device-to-host bytes")
    p.add_argument("file", metavar="FILE", help="the capture ('-' for stdin, not for can)")
    p.add_argument("--dbc", metavar="F", help="can: decode with this DBC (default: the "
                   "built-in WaveSculptor22 DBC at base 0x400)")
    p.add_argument("--base-address", type=can_address, metavar="N",
                   help="can: the WaveSculptor22 base address on the wire (e.g. 0x600); with "
                   "--dbc it moves that DBC's lowest 32-id window there")
    p.set_defaults(func=run)
