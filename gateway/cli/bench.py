"""``sungate bench [NAME...]``: run bench/bench_NAME.py from the source checkout."""

from __future__ import annotations

import argparse
import runpy
import sys
from pathlib import Path

from gateway.cli.exits import EXIT_OK, UsageError


def bench_dir() -> Path | None:
    """bench/ of the working directory or of the checkout this package is in."""
    for base in (Path.cwd(), Path(__file__).resolve().parents[2]):
        if (base / "bench").is_dir():
            return base / "bench"
    return None


def run(args: argparse.Namespace) -> int:
    """Run benchmarks from bench/ and print their figures."""
    bench = bench_dir()
    if bench is None:
        raise UsageError("no bench/ folder found (run from a source checkout)")
    available = sorted(p.stem.removeprefix("bench_") for p in bench.glob("bench_*.py"))
    names = args.names or available
    for name in names:
        if name not in available:
            raise UsageError(f"unknown benchmark {name!r}; available: {', '.join(available)}")
    for name in names:
        print(f"== bench {name}", flush=True)
        sys.argv = [f"bench_{name}.py"]
        runpy.run_path(str(bench / f"bench_{name}.py"), run_name="__main__")
    return EXIT_OK


def configure_parser(p: argparse.ArgumentParser) -> None:
    """``sungate bench`` options."""
    p.add_argument("names", nargs="*", metavar="NAME", help="benchmarks (default: all)")
    p.set_defaults(func=run)
