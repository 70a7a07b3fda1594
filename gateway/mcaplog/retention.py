"""Disk budget for the log: delete only what the cloud confirmed, refuse before the disk fills.

A segment is *confirmed* when the uplink has a byte-identical copy in the cloud; the
uplink then writes a marker beside it (``seg-NNNNNN.mcap.confirmed`` holding the
sha256). When the vehicle's log exceeds its budget the oldest confirmed segments are
deleted first. Unconfirmed data is never deleted: when nothing more can go and free
space falls under the hard floor, the logger refuses new records and says so on
``/gateway/health``.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger(__name__)

CONFIRMED_SUFFIX = ".confirmed"


def confirmation_path(segment: Path) -> Path:
    """The marker that says ``segment`` is safely in the cloud."""
    return segment.with_name(segment.name + CONFIRMED_SUFFIX)


def mark_confirmed(segment: Path, sha256: str) -> None:
    """Record that the cloud holds ``segment`` with this sha256 (atomic, fsynced)."""
    marker = confirmation_path(segment)
    tmp = marker.with_name(marker.name + ".tmp")
    with open(tmp, "w", encoding="ascii") as f:
        f.write(sha256 + "\n")
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(marker)


def is_confirmed(segment: Path) -> bool:
    """True when the uplink confirmed ``segment``."""
    return confirmation_path(segment).exists()


@dataclass(frozen=True, slots=True)
class SegmentFile:
    """One segment on disk, as retention sees it."""

    path: Path
    bytes: int
    confirmed: bool


def list_segments(vehicle_dir: Path) -> list[SegmentFile]:
    """Every segment of every session of a vehicle, oldest first (session, then index)."""
    out: list[SegmentFile] = []
    if not vehicle_dir.is_dir():
        return out
    for session in sorted(p for p in vehicle_dir.iterdir() if p.is_dir()):
        for seg in sorted(session.glob("seg-*.mcap")):
            try:
                size = seg.stat().st_size
            except FileNotFoundError:
                continue
            out.append(SegmentFile(seg, size, is_confirmed(seg)))
    return out


def plan_deletions(segments: list[SegmentFile], budget_bytes: int,
                   keep: frozenset[Path] = frozenset()) -> list[Path]:
    """Confirmed segments to delete, oldest first, until the total fits ``budget_bytes``."""
    total = sum(s.bytes for s in segments)
    plan: list[Path] = []
    for s in segments:
        if total <= budget_bytes:
            break
        if s.confirmed and s.path not in keep:
            plan.append(s.path)
            total -= s.bytes
    return plan


def free_bytes(path: Path) -> int:
    """Bytes available to an unprivileged writer on the file system holding ``path``."""
    st = os.statvfs(path)
    return st.f_bavail * st.f_frsize


@dataclass
class Retention:
    """The policy: a budget for the vehicle's log and a hard floor of free space."""

    vehicle_dir: Path
    budget_bytes: int
    floor_free_bytes: int
    free: Callable[[Path], int] = free_bytes

    def enforce(self, keep: frozenset[Path] = frozenset()) -> tuple[list[Path], bool, str]:
        """Delete what may go; return (deleted, refuse_new_data, reason)."""
        segments = list_segments(self.vehicle_dir)
        deleted: list[Path] = []
        for path in plan_deletions(segments, self.budget_bytes, keep):
            try:
                path.unlink()
                confirmation_path(path).unlink(missing_ok=True)
                deleted.append(path)
                log.info("retention: deleted confirmed segment %s", path)
            except OSError as exc:
                log.warning("retention: cannot delete %s: %s", path, exc)
        free = self.free(self.vehicle_dir)
        for s in segments:  # under the floor: confirmed data goes even within budget
            if free >= self.floor_free_bytes:
                break
            if s.confirmed and s.path not in keep and s.path not in deleted:
                try:
                    s.path.unlink()
                    confirmation_path(s.path).unlink(missing_ok=True)
                    deleted.append(s.path)
                except OSError as exc:
                    log.warning("retention: cannot delete %s: %s", s.path, exc)
                free = self.free(self.vehicle_dir)
        total = sum(s.bytes for s in segments if s.path not in deleted)
        if free < self.floor_free_bytes:
            return deleted, True, (f"{free} B free < floor {self.floor_free_bytes} B and no "
                                   "confirmed segment left to delete: refusing new data")
        if total > self.budget_bytes:
            return deleted, False, (f"log {total} B over budget {self.budget_bytes} B; "
                                    "waiting for the cloud to confirm segments")
        return deleted, False, ""
