"""Disk budget for the log: delete only what the cloud confirmed, refuse before the disk fills.

A segment is *confirmed by a destination* when that destination's uplink has a
byte-identical copy; the uplink then writes a marker beside the segment holding its
sha256: ``seg-NNNNNN.mcap.confirmed.<destination>``, except for the default destination
``cloud``, whose marker is the plain ``seg-NNNNNN.mcap.confirmed`` that single-destination
gateways always wrote (so logs already on cars stay confirmed, and an older sungate still
reads the new ones). When the vehicle's log exceeds its budget the oldest segments that
every *required* destination confirmed are deleted first. Anything else is never
deleted: when nothing more can go and free space falls under the hard floor, the logger
refuses new records and says so on ``/gateway/health``.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger(__name__)

CONFIRMED_SUFFIX = ".confirmed"
DEFAULT_DESTINATION = "cloud"  # the one destination of a plain [uplink] host / --cloud
_TMP = ".tmp"


def confirmation_path(segment: Path, destination: str = DEFAULT_DESTINATION) -> Path:
    """The marker that says ``segment`` is safely at ``destination``."""
    suffix = CONFIRMED_SUFFIX if destination == DEFAULT_DESTINATION else \
        f"{CONFIRMED_SUFFIX}.{destination}"
    return segment.with_name(segment.name + suffix)


def mark_confirmed(segment: Path, sha256: str, destination: str = DEFAULT_DESTINATION) -> None:
    """Record that ``destination`` holds ``segment`` with this sha256 (atomic, fsynced)."""
    marker = confirmation_path(segment, destination)
    tmp = marker.with_name(marker.name + _TMP)
    with open(tmp, "w", encoding="ascii") as f:
        f.write(sha256 + "\n")
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(marker)


def is_confirmed(segment: Path, destination: str = DEFAULT_DESTINATION) -> bool:
    """True when ``destination``'s uplink confirmed ``segment``."""
    return confirmation_path(segment, destination).exists()


def _marker_destination(segment_name: str, file_name: str) -> str | None:
    """The destination a file beside a segment confirms it for, or None (not a marker)."""
    stem = segment_name + CONFIRMED_SUFFIX
    if not file_name.startswith(stem) or file_name.endswith(_TMP):
        return None
    rest = file_name[len(stem):]
    if not rest:
        return DEFAULT_DESTINATION
    name = rest[1:]  # a destination name has no dot (config.DESTINATION_PATTERN)
    return name if rest.startswith(".") and name and "." not in name else None


def confirmations(segment: Path) -> frozenset[str]:
    """Every destination that confirmed ``segment``."""
    try:
        names = os.listdir(segment.parent)
    except FileNotFoundError:
        return frozenset()
    return _confirmed_by(segment.name, names)


def _confirmed_by(segment_name: str, names: Iterable[str]) -> frozenset[str]:
    return frozenset(d for n in names if (d := _marker_destination(segment_name, n)))


def confirmation_markers(segment: Path) -> list[Path]:
    """Every marker of ``segment`` (of any destination, configured now or not)."""
    try:
        names = os.listdir(segment.parent)
    except FileNotFoundError:
        return []
    stem = segment.name + CONFIRMED_SUFFIX
    return [segment.with_name(n) for n in names if n.startswith(stem)]


def remove_segment(segment: Path) -> None:
    """Delete ``segment``, then its markers (a marker without its segment is harmless)."""
    segment.unlink()
    for marker in confirmation_markers(segment):
        marker.unlink(missing_ok=True)


@dataclass(frozen=True, slots=True)
class SegmentFile:
    """One segment on disk, as retention sees it: ``confirmed`` when every required
    destination confirmed it; ``confirmed_by`` names every destination that did."""

    path: Path
    bytes: int
    confirmed: bool
    confirmed_by: frozenset[str] = field(default_factory=frozenset)


def list_segments(vehicle_dir: Path, required: Iterable[str] = (DEFAULT_DESTINATION,)
                  ) -> list[SegmentFile]:
    """Every segment of every session of a vehicle, oldest first (session, then index);
    with no ``required`` destination nothing counts as confirmed."""
    need = frozenset(required)
    out: list[SegmentFile] = []
    if not vehicle_dir.is_dir():
        return out
    for session in sorted(p for p in vehicle_dir.iterdir() if p.is_dir()):
        try:
            names = os.listdir(session)
        except FileNotFoundError:
            continue
        for seg in sorted(session.glob("seg-*.mcap")):
            try:
                size = seg.stat().st_size
            except FileNotFoundError:
                continue
            by = _confirmed_by(seg.name, names)
            out.append(SegmentFile(seg, size, bool(need) and need <= by, by))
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
    """The policy: a budget for the vehicle's log and a hard floor of free space; a segment
    may go only once every destination in ``required`` confirmed it."""

    vehicle_dir: Path
    budget_bytes: int
    floor_free_bytes: int
    free: Callable[[Path], int] = free_bytes
    required: tuple[str, ...] = (DEFAULT_DESTINATION,)

    def enforce(self, keep: frozenset[Path] = frozenset()) -> tuple[list[Path], bool, str]:
        """Delete what may go; return (deleted, refuse_new_data, reason)."""
        segments = list_segments(self.vehicle_dir, self.required)
        deleted: list[Path] = []
        for path in plan_deletions(segments, self.budget_bytes, keep):
            try:
                remove_segment(path)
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
                    remove_segment(s.path)
                    deleted.append(s.path)
                except OSError as exc:
                    log.warning("retention: cannot delete %s: %s", s.path, exc)
                free = self.free(self.vehicle_dir)
        total = sum(s.bytes for s in segments if s.path not in deleted)
        if free < self.floor_free_bytes:
            return deleted, True, (f"{free} B free < floor {self.floor_free_bytes} B and no "
                                   "confirmed segment left to delete: refusing new data")
        if total > self.budget_bytes:
            who = " and ".join(self.required) or "a required destination"
            return deleted, False, (f"log {total} B over budget {self.budget_bytes} B; "
                                    f"waiting for {who} to confirm segments")
        return deleted, False, ""
