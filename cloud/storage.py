"""The cloud's copy of each vehicle's segments: append at the durable length, fsync, verify.

Files live at ``<data>/<vehicle>/<session>/seg-NNNNNN.mcap``, the car's own relative
path, so a fully shipped segment is byte-identical on both sides. The length this store
reports (in WELCOME, ACK, and before SEALED) is the *synced* length: what the last
successful fsync covered in this process. A file met for the first time (after a
restart) is fsynced, with its directories, before its length is believed, so bytes a
killed receiver left in the page cache are made durable before anything is acked on
them; a failed fsync truncates the file back to its synced length (fsyncgate: a retried
fsync may "succeed" on pages that never reached the disk).
"""

from __future__ import annotations

import hashlib
import logging
import os
from pathlib import Path

from gateway.core.errors import ProtocolError
from gateway.uplink.protocol import check_id, check_segment

log = logging.getLogger(__name__)


class OffsetError(ProtocolError):
    """An APPEND at an offset the cloud cannot accept (a gap, or different bytes)."""


class LimitError(ProtocolError):
    """A vehicle's disk quota would be exceeded."""


def _fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_file(path: Path) -> int:
    """fsync ``path``; its length."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
        return os.fstat(fd).st_size
    finally:
        os.close(fd)


class VehicleStore:
    """One vehicle's directory; not thread-safe (the receiver serialises per vehicle)."""

    def __init__(self, root: Path, vehicle: str, *, max_bytes: int | None = None) -> None:
        self.vehicle = check_id(vehicle, "vehicle id")
        self.directory = Path(root) / self.vehicle
        self.max_bytes = max_bytes
        self._used: int | None = None
        self._synced: dict[str, int] = {}  # key -> length covered by a successful fsync
        self._poisoned: dict[str, str] = {}  # key -> why it may not be written any more

    def path(self, key: str) -> Path:
        """The file of segment ``key`` (validated: never outside the vehicle directory)."""
        session, name = check_segment(key).split("/")
        return self.directory / check_id(session, "session id") / name

    def length(self, key: str) -> int:
        """Durable (synced) length of ``key`` in the cloud (0 when absent).

        The first time a key is met, its file and directories are fsynced first: bytes
        an earlier, killed process wrote but did not sync become durable before they are
        reported. OSError when that fsync fails or the key is poisoned.
        """
        synced = self._synced.get(key)
        if synced is not None:
            return synced
        why = self._poisoned.get(key)
        if why:
            raise OSError(f"{key}: {why}")
        path = self.path(key)
        try:
            size = _fsync_file(path)
        except FileNotFoundError:
            return 0
        for directory in (path.parent, path.parent.parent, path.parent.parent.parent):
            _fsync_dir(directory)  # the entries that name it, up to the data root
        self._synced[key] = size
        return size

    def used_bytes(self) -> int:
        """Bytes this vehicle holds in the cloud (computed once, then tracked)."""
        if self._used is None:
            self._used = sum(p.stat().st_size for p in self.directory.glob("*/seg-*.mcap")) \
                if self.directory.is_dir() else 0
        return self._used

    def keys(self) -> dict[str, int]:
        """Every segment this vehicle holds, with its length."""
        out: dict[str, int] = {}
        if self.directory.is_dir():
            for p in sorted(self.directory.glob("*/seg-*.mcap")):
                out[f"{p.parent.name}/{p.name}"] = p.stat().st_size
        return out

    def append(self, key: str, offset: int, data: bytes) -> tuple[int, int]:
        """Store ``data`` at ``offset``; return (durable length, bytes newly written).

        Accepted when ``offset`` is the current length, or when the bytes overlap what is
        stored and agree with it (a resend: only the new tail, if any, is written).
        """
        path = self.path(key)
        current = self.length(key)
        if offset > current:
            raise OffsetError(f"{key}: APPEND at offset {offset} but the cloud holds "
                              f"{current} B (gap)")
        overlap = min(current - offset, len(data))
        if overlap:
            with open(path, "rb") as f:
                f.seek(offset)
                stored = f.read(overlap)
            if stored != data[:overlap]:
                raise OffsetError(f"{key}: APPEND at offset {offset} differs from the "
                                  f"{overlap} B the cloud already holds there")
        tail = data[overlap:]
        if not tail:
            return current, 0
        if self.max_bytes is not None and self.used_bytes() + len(tail) > self.max_bytes:
            raise LimitError(f"vehicle {self.vehicle}: disk quota of {self.max_bytes} B "
                             f"would be exceeded")
        new_file = current == 0 and not path.exists()
        if new_file:
            created = [d for d in (path.parent.parent, path.parent) if not d.is_dir()]
            path.parent.mkdir(parents=True, exist_ok=True)
            for d in created:  # a new directory's entry lives in its parent
                _fsync_dir(d.parent)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT, 0o644)
        try:
            try:
                if os.fstat(fd).st_size != current:  # bytes past the synced length
                    os.ftruncate(fd, current)
                written = 0
                while written < len(tail):
                    written += os.pwrite(fd, tail[written:], current + written)
                os.fsync(fd)
            except OSError as exc:
                self._undo(key, fd, current, exc)
                raise  # nothing is acked
        finally:
            os.close(fd)
        if new_file:
            _fsync_dir(path.parent)
        self._synced[key] = current + len(tail)
        self._used = self.used_bytes() + len(tail)
        return current + len(tail), len(tail)

    def _undo(self, key: str, fd: int, synced: int, exc: OSError) -> None:
        """After a failed write or fsync: cut the file back to its synced length, so no
        byte whose durability is unknown is ever reported; poison the key if even that
        fails (a retried fsync proves nothing)."""
        log.error("vehicle %s: %s: write/fsync failed (%s); truncating to the synced "
                  "%d B", self.vehicle, key, exc, synced)
        self._synced.pop(key, None)
        try:
            os.ftruncate(fd, synced)
            os.fsync(fd)
        except OSError as again:
            self._poisoned[key] = (f"fsync failed ({exc}) and truncating back to {synced} B "
                                   f"failed too ({again}); restart the receiver")
            log.error("vehicle %s: %s", self.vehicle, self._poisoned[key])
            return
        self._synced[key] = synced

    def verify(self, key: str, length: int, sha256: str) -> str:
        """"" when the stored copy has exactly this length and digest, else the reason."""
        current = self.length(key)
        if current != length:
            return f"length mismatch: cloud holds {current} B, seal says {length} B"
        digest = _sha256(self.path(key), length)
        if digest != sha256:
            return f"sha256 mismatch: cloud copy is {digest}"
        return ""


def compare(car_vehicle_dir: Path, cloud_vehicle_dir: Path) -> dict[str, object]:
    """The demo summary's ``uplink`` object: segments and bytes of the car's log, and
    whether the cloud holds every one of them byte-identical."""
    segments = sorted(Path(car_vehicle_dir).glob("*/seg-*.mcap"))
    identical = bool(segments)
    total = 0
    for seg in segments:
        total += seg.stat().st_size
        other = Path(cloud_vehicle_dir) / seg.parent.name / seg.name
        if not other.is_file() or other.stat().st_size != seg.stat().st_size or \
                _sha256(other) != _sha256(seg):
            identical = False
    return {"segments": len(segments), "bytes": total, "identical": identical}


def _sha256(path: Path, length: int | None = None) -> str:
    """sha256 of the file (of its first ``length`` bytes when given)."""
    h = hashlib.sha256()
    left = length
    with open(path, "rb") as f:
        while block := f.read(1 << 20 if left is None else min(1 << 20, left)):
            h.update(block)
            if left is not None:
                left -= len(block)
    return h.hexdigest()
