"""What every reliability campaign (docs/RELIABILITY.md, "Campaigns") checks and prints:
a receiver on loopback, the cloud's copy against the car's, the log's sequences."""

from __future__ import annotations

import hashlib
import json
import re
import subprocess
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from gateway.mcaplog.reader import iter_messages
from gateway.mcaplog.repair import is_sealed
from gateway.mcaplog.retention import is_confirmed

TOKEN = "s3cret"


def print_figures(name: str, figures: Mapping[str, object]) -> None:
    """One campaign's figures, one per line (``pytest -s`` shows them)."""
    print(f"\n== {name}")
    for key, value in figures.items():
        print(f"  {key}: {round(value, 3) if isinstance(value, float) else value}")


def write_tokens(path: Path, vehicles: Iterable[str]) -> Path:
    path.write_text("[vehicles]\n" + "".join(f'{v} = "{TOKEN}"\n' for v in vehicles))
    return path


def serve(procs: Any, cloud: Path, tokens: Path, port: int = 0,
          start: Any = None) -> tuple[subprocess.Popen[str], int]:
    """``sungate cloud serve`` on 127.0.0.1:``port`` (0: a free one) once it listens, its
    log lines appended to ``cloud``.log (a pipe nobody reads would fill up and block it);
    ``start(*args, stderr=...)`` starts it (default ``procs.start``)."""
    with open(cloud.with_name(cloud.name + ".log"), "a") as log:
        server = (start or procs.start)("cloud", "serve", "--listen", f"127.0.0.1:{port}",
                                        "--data", str(cloud), "--tokens", str(tokens),
                                        "--heartbeat", "2", stderr=log)
    line = server.stdout.readline()
    assert line, cloud.with_name(cloud.name + ".log").read_text()[-3000:]
    return server, int(json.loads(line)["listen"].rsplit(":", 1)[1])


def start_logged(procs: Any, log: Path, *args: str) -> subprocess.Popen[str]:
    """``procs.start(*args)`` with stderr appended to ``log``."""
    with open(log, "a") as f:
        return procs.start(*args, stderr=f)


def car_file(procs: Any, path: Path, segment_max_s: float) -> Path:
    """The reference car's file (``sungate config --defaults``) with segments rotating
    every ``segment_max_s`` (so segments get sealed and confirmed while a campaign runs)."""
    res = procs.run("config", "--defaults", timeout=120)
    assert res.returncode == 0, res.stderr
    text, n = re.subn(r"(?m)^segment_max_s = .*$", f"segment_max_s = {segment_max_s}",
                      res.stdout)
    assert n == 1, "no logging.segment_max_s in the defaults"
    path.write_text(text)
    return path


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def segments(data: Path, vehicle: str = "car1") -> list[Path]:
    return sorted((data / vehicle).glob("*/seg-*.mcap"))


def identical(car: Path, cloud: Path, vehicle: str = "car1") -> tuple[int, int]:
    """Every car segment sealed, confirmed and byte-identical in the cloud: (count, bytes)."""
    segs = segments(car, vehicle)
    assert segs, f"no segment of {vehicle} under {car}"
    total = 0
    for seg in segs:
        other = cloud / vehicle / seg.parent.name / seg.name
        assert is_sealed(seg), seg
        assert other.exists(), other
        assert sha(other) == sha(seg), seg
        assert is_confirmed(seg), seg
        total += seg.stat().st_size
    return len(segs), total


def cloud_is_a_prefix(car: Path, cloud: Path, vehicle: str = "car1") -> None:
    """Every byte the cloud holds is the car's byte at that offset."""
    for seg in sorted((cloud / vehicle).glob("*/seg-*.mcap")):
        stored = seg.read_bytes()
        mine = car / vehicle / seg.parent.name / seg.name
        assert mine.exists(), f"{seg} has no car copy"
        with open(mine, "rb") as f:
            assert f.read(len(stored)) == stored, seg


def sequences(data: Path, vehicle: str = "car1") -> dict[str, int]:
    """Per session and topic, the sequences in file order across its segments must count
    up by one (nothing lost between flushed records, nothing twice); records per topic."""
    counts: dict[str, int] = {}
    for session in sorted(p for p in (data / vehicle).iterdir() if p.is_dir()):
        last: dict[str, int] = {}
        for seg in sorted(session.glob("seg-*.mcap")):
            for m in iter_messages(seg):
                prev = last.get(m.topic)
                assert prev is None or m.sequence == prev + 1, \
                    f"{seg}: {m.topic} sequence {m.sequence} after {prev}"
                last[m.topic] = m.sequence
                counts[m.topic] = counts.get(m.topic, 0) + 1
    return counts
