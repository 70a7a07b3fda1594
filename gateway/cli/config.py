"""``sungate config --defaults | --check CAR.toml``: the car file's reference, and a check."""

from __future__ import annotations

import argparse
import sys

from gateway.cli.exits import EXIT_OK, UsageError
from gateway.runtime import config
from gateway.runtime.defaults import defaults_toml


def run(args: argparse.Namespace) -> int:
    """Print the annotated defaults, or load a car file and say what it sets."""
    if args.defaults:
        sys.stdout.write(defaults_toml())
        return EXIT_OK
    if args.check:
        cfg = config.load(args.check)  # a bad file is a ConfigError: exit 2, one line
        enabled = [name for name in ("wtgahrs1", "nmea", "can", "daq")
                   if getattr(cfg.devices, name).enabled]
        print(f"{args.check}: ok; vehicle {cfg.vehicle.id}, devices: "
              f"{', '.join(enabled) or 'none'}")
        return EXIT_OK
    raise UsageError("give --defaults or --check CAR.toml")


def configure_parser(p: argparse.ArgumentParser) -> None:
    """``sungate config`` options."""
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--defaults", action="store_true",
                      help="print every key of the car file with its default and meaning, "
                      "as TOML that loads to the built-in reference car")
    what.add_argument("--check", metavar="CAR.toml",
                      help="load a car file and report it, or the first error (exit 2)")
    p.set_defaults(func=run)
