"""Captures to replay (``sungate emulate --replay DEVICE=FILE``, the pytest fixture's
``replay=``): a device's recorded bytes or CAN frames, each with its time in seconds from
the capture's start.

A sungate log (a segment, or a folder of them) gives ``/raw/DEVICE`` (the driver's bytes
as read, with their times) or, for ``can``, ``/can/raw``; a python-can log (``.log``
candump, ``.asc``, ``.blf``, ``.csv``, ``.trc``) gives CAN frames with their timestamps;
any other file is a device's plain bytes, paced at the port's baud (10 bits a byte).
"""

from __future__ import annotations

import base64
from pathlib import Path

from drivers.can_frame import CanFrame
from drivers.motor_can import LOG_SUFFIXES, iter_can_log
from firmware_mocks.replay import Chunk, TimedFrame
from gateway.cli.exits import UsageError
from gateway.cli.paths import expand_paths
from gateway.mcaplog.reader import iter_messages

REPLAYABLE = ("wtgahrs1", "nmea", "daq", "can")
PLAIN_CHUNK = 64  # bytes of a plain file sent together (a USB serial packet)
DEFAULT_BAUD = {"wtgahrs1": 115200, "nmea": 38400, "daq": 115200}


def parse_replay(text: str) -> tuple[str, Path]:
    """``DEVICE=FILE``."""
    device, sep, path = text.partition("=")
    if not sep or not path:
        raise UsageError(f"--replay {text!r}: expected DEVICE=FILE")
    if device not in REPLAYABLE:
        raise UsageError(f"--replay {text!r}: DEVICE is one of {', '.join(REPLAYABLE)}")
    if not Path(path).exists():
        raise UsageError(f"--replay {text!r}: {path}: no such file or directory")
    return device, Path(path)


def _is_log(path: Path) -> bool:
    return path.is_dir() or path.suffix == ".mcap"


def _is_can_log(path: Path) -> bool:
    names = [s.lower() for s in path.suffixes]
    return bool(names) and (names[-1] in LOG_SUFFIXES or
                            (names[-1] == ".gz" and len(names) > 1 and names[-2] in LOG_SUFFIXES))


def byte_chunks(device: str, path: Path, baud: int | None = None) -> list[Chunk]:
    """A serial device's capture as timed chunks."""
    if _is_log(path):
        topic = f"/raw/{device}"
        out: list[Chunk] = []
        t0: int | None = None
        for seg in expand_paths([path]):
            for m in iter_messages(seg, log_time_order=True, topics=[topic],
                                   on_tear=lambda _t: None):
                t0 = m.publish_time_ns if t0 is None else t0
                out.append(((m.publish_time_ns - t0) / 1e9,
                            base64.b64decode(m.data["data_b64"])))
        if not out:
            raise UsageError(f"{path}: no {topic} messages (log with devices.{device}.raw)")
        return out
    data = path.read_bytes()
    if not data:
        raise UsageError(f"{path}: empty")
    per_byte_s = 10.0 / (baud or DEFAULT_BAUD.get(device, 115200))
    return [(i * per_byte_s, data[i:i + PLAIN_CHUNK]) for i in range(0, len(data), PLAIN_CHUNK)]


def can_frames(path: Path) -> list[TimedFrame]:
    """A CAN capture as timed frames."""
    out: list[TimedFrame] = []
    if _is_log(path):
        t0: int | None = None
        for seg in expand_paths([path]):
            for m in iter_messages(seg, log_time_order=True, topics=["/can/raw"],
                                   on_tear=lambda _t: None):
                d = m.data
                if d.get("error"):
                    continue
                t0 = m.publish_time_ns if t0 is None else t0
                data = b"" if d.get("remote") else bytes.fromhex(d["data_hex"])
                out.append(((m.publish_time_ns - t0) / 1e9, CanFrame(
                    int(d["id"]), data, bool(d.get("extended")), bool(d.get("remote")),
                    False, int(d.get("dlc", len(data))))))
        if not out:
            raise UsageError(f"{path}: no /can/raw messages")
        return out
    if not _is_can_log(path):
        raise UsageError(f"{path}: a CAN replay needs a sungate log or a python-can log "
                         f"({', '.join(LOG_SUFFIXES)})")
    first: float | None = None
    for msg, frame in iter_can_log(path):
        if frame.error:
            continue
        stamp = float(msg.timestamp or 0.0)
        first = stamp if first is None else first
        out.append((max(0.0, stamp - first), frame))
    if not out:
        raise UsageError(f"{path}: no CAN frames")
    out.sort(key=lambda tf: tf[0])
    return out
