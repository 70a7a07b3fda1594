"""``sungate log play PATH... --foxglove HOST:PORT [--speed X]``: a drive, again, live.

The logged records go to a Foxglove WebSocket server (the same live view as ``sungate
run --foxglove``) in measurement-time order with their recorded timing, ``--speed`` times
faster; each message keeps its measurement time.
"""

from __future__ import annotations

import argparse
import heapq
import time
from collections.abc import Iterator
from pathlib import Path

from gateway.cli.arguments import positive_float
from gateway.cli.exits import EXIT_OK, UsageError
from gateway.cli.signals import stop_on_signals
from gateway.core.record import Record
from gateway.mcaplog.reader import iter_messages


def records_in_time_order(files: list[Path]) -> Iterator[Record]:
    """Every message of ``files`` as a Record, merged by measurement time."""
    def one(path: Path) -> Iterator[tuple[int, int, Record]]:
        msgs = sorted(iter_messages(path, on_tear=lambda _t: None),
                      key=lambda m: m.publish_time_ns)
        for i, m in enumerate(msgs):
            yield m.publish_time_ns, i, Record(m.topic, m.publish_time_ns, m.data)

    for _t, _i, record in heapq.merge(*(one(p) for p in files), key=lambda x: (x[0], x[1])):
        yield record


def run_play(args: argparse.Namespace, files: list[Path]) -> int:
    """Serve the records at their pace until the end (or a signal)."""
    # imported here: only this subcommand of the log tools loads the Foxglove SDK
    from gateway.runtime.live_view import LAYOUT, FoxgloveSink, parse_address

    try:
        host, port = parse_address(args.foxglove)
    except ValueError as exc:
        raise UsageError(f"--foxglove: {exc}") from None
    sink = FoxgloveSink(host, port, server_name="sungate log play")
    sink.start()
    print(f"ws://{host}:{sink.port}  (layout: {LAYOUT})", flush=True)
    sent = 0
    try:
        with stop_on_signals() as stop:
            if stop.wait(args.delay):
                return EXIT_OK
            start_wall = time.monotonic()
            first: int | None = None
            for record in records_in_time_order(files):
                first = record.t_ns if first is None else first
                due = start_wall + (record.t_ns - first) / 1e9 / args.speed
                if (wait := due - time.monotonic()) > 0 and stop.wait(wait):
                    break
                sink.handle(record)
                sent += 1
            print(f"played {sent} records", flush=True)
            stop.wait(args.linger)
    finally:
        sink.stop()
    return EXIT_OK


def configure_parser(p: argparse.ArgumentParser) -> None:
    """``sungate log play`` options (PATH arguments are added by the log tools)."""
    p.add_argument("--foxglove", required=True, metavar="HOST:PORT",
                   help="serve on this address (port 0: a free one, printed)")
    p.add_argument("--speed", type=positive_float, default=1.0, metavar="X",
                   help="play X times faster than recorded (default 1)")
    p.add_argument("--delay", type=float, default=2.0, metavar="S",
                   help="wait S seconds before playing, for a viewer to connect (default 2)")
    p.add_argument("--linger", type=float, default=2.0, metavar="S",
                   help="keep serving S seconds after the end (default 2)")
