"""Where segments live and what they are called: ids, session folders, segment names.

``<data>/<vehicle_id>/<session_id>/seg-<NNNNNN>.mcap``, written by the sink, read by the
reader, the uplink and the cloud (CONTRACT.md, "File layout").
"""

from __future__ import annotations

import datetime
import hashlib
import importlib.metadata
import os
import re
from pathlib import Path

from gateway.core.clock import NS_PER_S
from gateway.core.errors import ConfigError

ID_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
SEGMENT_GLOB = "seg-*.mcap"
SEGMENT_RE = re.compile(r"seg-(\d{6})\.mcap")
SEGMENT_METADATA = "sungate.segment"
TOPICS_METADATA = "sungate.topics"


def file_sha256(path: Path) -> str:
    """Hex sha256 of a file, read in 1 MiB pieces."""
    h = hashlib.sha256()
    with Path(path).open("rb") as f:
        while block := f.read(1 << 20):
            h.update(block)
    return h.hexdigest()


def check_id(value: str, what: str) -> str:
    """Return ``value`` if it is a valid vehicle/session id, else raise ConfigError."""
    if not isinstance(value, str) or ID_PATTERN.fullmatch(value) is None:
        raise ConfigError(
            f"{what} {value!r} is not allowed: it must match {ID_PATTERN.pattern}"
        )
    return value


def new_session_id(utc_ns: int, *, suffix: str | None = None) -> str:
    """A session id such as ``20261213T201500Z-3fa9``: UTC second plus 4 random hex digits,
    so two gateway starts in the same second still get different directories."""
    stamp = datetime.datetime.fromtimestamp(utc_ns // NS_PER_S, datetime.UTC)
    tail = suffix if suffix is not None else os.urandom(2).hex()
    return check_id(f"{stamp:%Y%m%dT%H%M%SZ}-{tail}", "session_id")


def session_dir(data_dir: Path, vehicle_id: str, session_id: str) -> Path:
    """``<data>/<vehicle_id>/<session_id>``, after checking both ids."""
    check_id(vehicle_id, "vehicle_id")
    check_id(session_id, "session_id")
    return Path(data_dir) / vehicle_id / session_id


def segment_path(directory: Path, index: int) -> Path:
    """The path of segment ``index`` (1-based) in a session directory."""
    return Path(directory) / f"seg-{index:06d}.mcap"


def software_version() -> str:
    """The installed sungate version, or ``"unknown"`` when running from a bare tree."""
    try:
        return importlib.metadata.version("sungate")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def fsync_dir(directory: Path) -> None:
    """fsync a directory so a file created or renamed in it survives a power cut."""
    fd = os.open(directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def highest_index(directory: Path) -> int:
    """The highest segment index already present in ``directory`` (0 when none)."""
    if not directory.is_dir():
        return 0
    found = [int(m.group(1)) for p in directory.iterdir() if (m := SEGMENT_RE.fullmatch(p.name))]
    return max(found, default=0)
