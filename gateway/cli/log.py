"""``sungate log info|cat|export|recover|verify|raw``: the tools for segment files.

They read torn (crashed) segments too.

Exit status 0 when every path was read (a torn tail is not an error: what is readable
is shown and the tear is noted on stderr); 2 with a one-line reason naming the file
(and byte offset) for a missing path or a file that is not MCAP.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import csv
import datetime
import functools
import json
import os
import re
import sys
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, TextIO

from gateway.cli.exits import EXIT_FAILURE, EXIT_OK, fail
from gateway.cli.paths import BadPath, expand_paths
from gateway.cli.play import configure_parser as configure_play
from gateway.cli.play import run_play
from gateway.core.errors import LogError
from gateway.core.record import Record
from gateway.mcaplog.layout import SEGMENT_GLOB
from gateway.mcaplog.reader import SegmentInfo, Tear, iter_messages, segment_info
from gateway.mcaplog.repair import repair, verify

PROG = "sungate log"
_NS_PER_S = 1_000_000_000
_EPOCH = datetime.datetime(1970, 1, 1, tzinfo=datetime.UTC)
_FRACTION = re.compile(r"(?<=\d\d:\d\d:\d\d)[.,](\d+)")


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Add the subcommands to the ``sungate log`` parser."""
    sub = parser.add_subparsers(dest="log_command", metavar="COMMAND", required=True)

    info = sub.add_parser(
        "info",
        help="per segment: sealed or torn, size, time range, topics with counts",
        description=(
            "Describe segment files: sealed (summary and footer present) or torn (a "
            "writer that did not finish; counted over its readable prefix), size, time "
            "range (UTC, by log time), and each topic with its schema and message count."
        ),
    )
    _add_paths(info)
    info.add_argument("--json", action="store_true", help="print one JSON document instead")
    info.set_defaults(func=run_info)

    cat = sub.add_parser(
        "cat",
        help="print messages as JSON lines {topic, t_ns, data}",
        description=(
            "Print every readable message as one JSON line {\"topic\", \"t_ns\", \"data\"}, "
            "t_ns being the measurement time (MCAP publish_time); files in the order given "
            "(directories in name order), messages by log time within a file. Torn files "
            "print what is readable; the tear is noted on stderr."
        ),
    )
    _add_paths(cat)
    cat.add_argument(
        "--topic", action="append", default=[], metavar="T",
        help="only this topic (repeatable); a value ending in '/' is a prefix, e.g. /imu/",
    )
    cat.add_argument(
        "--since", type=parse_time_ns, metavar="TIME",
        help="only t_ns >= TIME (integer UTC ns or ISO 8601, UTC unless an offset is given)",
    )
    cat.add_argument(
        "--until", type=parse_time_ns, metavar="TIME",
        help="only t_ns < TIME (integer UTC ns or ISO 8601)",
    )
    cat.set_defaults(func=run_cat)

    export = sub.add_parser(
        "export", help="write one CSV file per topic",
        description="Export messages to CSV, one file per topic (name: the topic with '/' "
        "as '_'), columns t_ns, log_time_ns, then the data fields (nested fields dotted, "
        "lists as JSON). Reads torn files too.")
    _add_paths(export)
    export.add_argument("-o", "--output", required=True, type=Path, metavar="DIR",
                        help="folder for the CSV files (created if missing)")
    export.add_argument("--topic", action="append", default=[], metavar="T",
                        help="only this topic (repeatable; a trailing '/' is a prefix)")
    export.set_defaults(func=run_export)

    recover = sub.add_parser(
        "recover", help="seal torn segments in place (keep every complete chunk)",
        description="Seal torn segments in place: keep every complete, CRC-valid record, "
        "cut the torn tail, append a rebuilt summary and footer so any MCAP reader opens "
        "the file. Bytes before the cut are never rewritten. Sealed files are left alone. "
        "The gateway does this by itself at start (logging.recover_on_start).")
    _add_paths(recover)
    recover.add_argument("--dry-run", action="store_true", help="report, change nothing")
    recover.add_argument("--json", action="store_true", help="one JSON object per segment")
    recover.set_defaults(func=run_recover)

    verify = sub.add_parser(
        "verify", help="check segments: sealed, CRCs, counts, schemas, sequences",
        description="Verify segments: sealed with a valid summary CRC, chunk CRCs, "
        "statistics equal to what is read, messages decode with their catalogue fields, "
        "sequences never repeat. Exit 0 when all are sound, 1 when any is not.")
    _add_paths(verify)
    verify.set_defaults(func=run_verify)

    raw = sub.add_parser(
        "raw", help="extract a device's raw bytes (/raw/DEVICE) to a file",
        description="Concatenate the raw bytes a device driver logged on /raw/DEVICE "
        "(enable with devices.DEVICE.raw = true) into FILE, for `sungate decode`.")
    _add_paths(raw)
    raw.add_argument("--device", required=True, help="device name, e.g. wtgahrs1")
    raw.add_argument("-o", "--output", required=True, type=Path, metavar="FILE")
    raw.set_defaults(func=run_raw)

    play = sub.add_parser(
        "play", help="replay logs live to Foxglove, with their recorded timing",
        description="Serves the logged records on a Foxglove WebSocket server (the live "
        "view of `sungate run --foxglove`) in measurement-time order, with their recorded "
        "timing scaled by --speed. Open Foxglove, connect to the printed address and "
        "import the car's layout (its path is printed too).")
    _add_paths(play)
    configure_play(play)
    play.set_defaults(func=_on_files("play")(run_play))


def _add_paths(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "paths", nargs="+", type=Path, metavar="PATH",
        help=f"a segment file, or a directory searched recursively for {SEGMENT_GLOB}",
    )


# -- arguments ---------------------------------------------------------------------------


def parse_time_ns(text: str) -> int:
    """An integer of UTC ns, or an ISO 8601 time (naive = UTC) to UTC ns, exactly."""
    text = text.strip()
    if re.fullmatch(r"[+-]?\d+", text):
        return int(text)
    extra_ns = 0
    match = _FRACTION.search(text)
    if match:  # keep nanoseconds: datetime stops at microseconds
        digits = match.group(1)
        extra_ns = int(digits[:9].ljust(9, "0"))
        text = text[: match.start()] + text[match.end():]
    try:
        moment = datetime.datetime.fromisoformat(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is neither integer nanoseconds nor an ISO 8601 time"
        ) from None
    if moment.tzinfo is None:
        moment = moment.replace(tzinfo=datetime.UTC)
    delta = moment - _EPOCH
    return (delta.days * 86_400 + delta.seconds) * _NS_PER_S + delta.microseconds * 1000 + extra_ns


def format_utc(t_ns: int | None) -> str:
    """UTC ISO 8601 with nanoseconds, e.g. ``2026-12-13T20:15:00.000000001Z``."""
    if t_ns is None:
        return "-"
    seconds, ns = divmod(t_ns, _NS_PER_S)
    moment = _EPOCH + datetime.timedelta(seconds=seconds)
    return f"{moment:%Y-%m-%dT%H:%M:%S}.{ns:09d}Z"


def topic_matcher(patterns: Sequence[str]) -> Callable[[str], bool] | None:
    """None for no filter; else exact topics, and prefixes for patterns ending in '/'."""
    if not patterns:
        return None
    exact = frozenset(p for p in patterns if not p.endswith("/"))
    prefixes = tuple(p for p in patterns if p.endswith("/"))
    return lambda topic: topic in exact or topic.startswith(prefixes)


def _fail(command: str, message: str) -> int:
    return fail(f"{PROG} {command}", message)


def _on_files(command: str) -> Callable[[Callable[[argparse.Namespace, list[Path]], int]],
                                        Callable[[argparse.Namespace], int]]:
    """Give a subcommand its expanded PATH arguments; a bad path is exit 2, said once."""
    def wrap(fn: Callable[[argparse.Namespace, list[Path]], int]
             ) -> Callable[[argparse.Namespace], int]:
        @functools.wraps(fn)
        def run(args: argparse.Namespace) -> int:
            try:
                files = expand_paths(args.paths)
            except BadPath as exc:
                return _fail(command, str(exc))
            return fn(args, files)
        return run
    return wrap


# -- info -----------------------------------------------------------------------------------


@_on_files("info")
def run_info(args: argparse.Namespace, files: list[Path]) -> int:
    """``sungate log info``: describe each segment; exit 0, or 2 on a bad path."""
    status = EXIT_OK
    infos: list[SegmentInfo] = []
    out = sys.stdout
    for path in files:
        try:
            info = segment_info(path)
        except LogError as exc:
            status = _fail("info", str(exc))
            continue
        if args.json:
            infos.append(info)
        else:
            _print_info(info, out)
        if not info.sealed:
            print(f"{PROG} info: {path}: torn at byte {info.torn_offset}: {info.torn_reason}",
                  file=sys.stderr)
    if args.json:
        json.dump({"segments": [_info_json(i) for i in infos]}, out, indent=2)
        out.write("\n")
    return status


def _info_json(info: SegmentInfo) -> dict[str, object]:
    obj = info.to_json_obj()
    obj["first_log_time_utc"] = format_utc(info.first_log_time_ns) if info.message_count else None
    obj["last_log_time_utc"] = format_utc(info.last_log_time_ns) if info.message_count else None
    return obj


def _print_info(info: SegmentInfo, out: TextIO) -> None:
    state = "sealed" if info.sealed else f"TORN at byte {info.torn_offset}: {info.torn_reason}"
    out.write(f"{info.path}\n")
    out.write(f"  state:    {state}\n")
    readable = "" if info.sealed else f" ({info.readable_bytes} readable)"
    out.write(f"  bytes:    {info.bytes}{readable}\n")
    if info.message_count:
        span_s = (info.last_log_time_ns - info.first_log_time_ns) / _NS_PER_S  # type: ignore[operator]
        out.write(f"  time:     {format_utc(info.first_log_time_ns)} .. "
                  f"{format_utc(info.last_log_time_ns)} ({span_s:.3f} s)\n")
    else:
        out.write("  time:     - (no messages)\n")
    out.write(f"  messages: {info.message_count} in {info.chunk_count} chunks\n")
    if info.orphaned_messages:
        out.write(f"  orphaned: {info.orphaned_messages} messages without a channel record\n")
    segment = info.metadata.get("sungate.segment", {})
    if segment:
        out.write(f"  vehicle:  {segment.get('vehicle_id', '?')}  session: "
                  f"{segment.get('session_id', '?')}  segment: {segment.get('segment', '?')}  "
                  f"software: {segment.get('software_version', '?')}\n")
    if info.attachments:
        out.write(f"  attached: {', '.join(info.attachments)}\n")
    if info.message_counts:
        width = max(len(t) for t in info.message_counts)
        swidth = max(len(info.topic_schemas.get(t, "") or "-") for t in info.message_counts)
        out.write("  topics:\n")
        for topic, count in sorted(info.message_counts.items()):
            schema = info.topic_schemas.get(topic, "") or "-"
            out.write(f"    {topic:<{width}}  {schema:<{swidth}}  {count:>9}\n")


# -- cat --------------------------------------------------------------------------------------


@_on_files("cat")
def run_cat(args: argparse.Namespace, files: list[Path]) -> int:
    """``sungate log cat``: JSON lines {topic, t_ns, data}; exit 0, or 2 on a bad path."""
    matches = topic_matcher(args.topic)
    since, until = args.since, args.until

    def select(topic: str, _log_ns: int, publish_ns: int) -> bool:
        if matches is not None and not matches(topic):
            return False
        if since is not None and publish_ns < since:
            return False
        return until is None or publish_ns < until

    status = EXIT_OK
    out = sys.stdout
    try:
        for path in files:
            try:
                for line in _cat_lines(path, select):
                    out.write(line)
            except LogError as exc:
                status = _fail("cat", str(exc))
        out.flush()
    except BrokenPipeError:
        # The reader (head, less) went away: stop quietly, as cat does.
        with contextlib.suppress(OSError, ValueError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return status
    return status


def _cat_lines(path: Path, select: Callable[[str, int, int], bool]) -> Iterator[str]:
    count = 0

    def torn(tear: Tear) -> None:
        print(f"{PROG} cat: {path}: torn at byte {tear.offset}: {tear.reason}; "
              f"{count} messages printed", file=sys.stderr)

    for message in iter_messages(path, log_time_order=True, select=select, on_tear=torn):
        count += 1
        yield Record(message.topic, message.publish_time_ns, message.data).to_json() + "\n"


# -- export, recover, verify, raw -------------------------------------------------------------


def _flatten(data: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in data.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(_flatten(value, name + "."))
        elif isinstance(value, (list, tuple)):
            out[name] = json.dumps(value, separators=(",", ":"))
        else:
            out[name] = value
    return out


def csv_name(topic: str) -> str:
    """File name of a topic's CSV: ``/imu/accel`` → ``imu_accel.csv``."""
    return (topic.strip("/").replace("/", "_") or "root") + ".csv"


@_on_files("export")
def run_export(args: argparse.Namespace, files: list[Path]) -> int:
    """``sungate log export``: one CSV per topic; exit 0, or 2 on a bad path."""
    matches = topic_matcher(args.topic)

    def select(topic: str, _log: int, _pub: int) -> bool:
        return matches is None or matches(topic)

    columns: dict[str, dict[str, None]] = {}
    status = EXIT_OK
    for path in files:  # pass 1: the union of fields per topic, in order of appearance
        try:
            for m in iter_messages(path, select=select, on_tear=lambda _t: None):
                cols = columns.setdefault(m.topic, {})
                for key in _flatten(m.data):
                    cols.setdefault(key, None)
        except LogError as exc:
            status = _fail("export", str(exc))
    args.output.mkdir(parents=True, exist_ok=True)
    writers: dict[str, tuple[Any, Any]] = {}
    counts: dict[str, int] = {}
    try:
        for path in files:
            try:
                for m in iter_messages(path, log_time_order=True, select=select,
                                       on_tear=lambda _t: None):
                    if m.topic not in writers:
                        f = (args.output / csv_name(m.topic)).open("w", newline="")
                        w = csv.DictWriter(f, ["t_ns", "log_time_ns", *columns[m.topic]])
                        w.writeheader()
                        writers[m.topic] = (f, w)
                    row = _flatten(m.data)
                    row["t_ns"] = m.publish_time_ns
                    row["log_time_ns"] = m.log_time_ns
                    writers[m.topic][1].writerow(row)
                    counts[m.topic] = counts.get(m.topic, 0) + 1
            except LogError:
                continue  # reported in pass 1
    finally:
        for f, _w in writers.values():
            f.close()
    for topic, n in sorted(counts.items()):
        print(f"{args.output / csv_name(topic)}: {n} rows ({topic})")
    return status


@_on_files("recover")
def run_recover(args: argparse.Namespace, files: list[Path]) -> int:
    """``sungate log recover``: seal torn segments; exit 0, 1 if one could not be."""
    status = EXIT_OK
    for path in files:
        try:
            rep = repair(path, dry_run=args.dry_run)
        except LogError as exc:
            print(f"{PROG} recover: {exc}", file=sys.stderr)
            status = EXIT_FAILURE
            continue
        if args.json:
            print(json.dumps(rep.to_json_obj()))
        elif rep.sealed_before:
            print(f"{path}: already sealed, left alone")
        else:
            verb = "would keep" if args.dry_run else "sealed: kept"
            print(f"{path}: {verb} {rep.kept_bytes} of {rep.original_bytes} bytes, "
                  f"{rep.messages} messages in {rep.chunks} chunks; cut "
                  f"{rep.dropped_tail_bytes} B ({rep.reason})")
            for c in rep.skipped_chunks:
                print(f"  left out a corrupt chunk at byte {c.offset} ({c.length} B, "
                      f"{c.lost_messages} messages): {c.reason}")
    return status


@_on_files("verify")
def run_verify(args: argparse.Namespace, files: list[Path]) -> int:
    """``sungate log verify``: exit 0 when every segment is sound, 1 otherwise."""
    bad = 0
    for path in files:
        problems = verify(path)
        if problems:
            bad += 1
            for problem in problems:
                print(problem)
        else:
            print(f"{path}: ok")
    print(f"{len(files) - bad} of {len(files)} segments sound")
    return EXIT_FAILURE if bad else EXIT_OK


@_on_files("raw")
def run_raw(args: argparse.Namespace, files: list[Path]) -> int:
    """``sungate log raw``: the device's raw bytes, in log order, into one file."""
    topic = f"/raw/{args.device}"
    n_bytes = n_chunks = 0
    with args.output.open("wb") as out:
        for path in files:
            for m in iter_messages(path, log_time_order=True,
                                   select=lambda t, _l, _p: t == topic, on_tear=lambda _t: None):
                data = base64.b64decode(m.data["data_b64"])
                out.write(data)
                n_bytes += len(data)
                n_chunks += 1
    print(f"{args.output}: {n_bytes} bytes from {n_chunks} reads on {topic}")
    return EXIT_OK if n_chunks else _fail("raw", f"no {topic} messages in the given logs")


# -- standalone -------------------------------------------------------------------------------


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m gateway.cli.log info|cat PATH...`` (the same as ``sungate log``)."""
    parser = argparse.ArgumentParser(prog=PROG, description="Inspect sungate MCAP segments.")
    configure_parser(parser)
    args = parser.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
