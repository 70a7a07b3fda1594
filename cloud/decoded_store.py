"""The decoded store's interface: what the cloud keeps of each record once decoded.

The MCAP copies stay the truth; the store is an index built from them (``sungate cloud
reindex`` rebuilds it). Each commit is atomic with the byte offset decoding reached in its
segment, so a record is stored exactly once however the receiver stops. SQLite is the
embedded backend (:mod:`cloud.decoded_sqlite`); the fleet adds PostgreSQL behind the same
interface and the same tests.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from cloud.alerts import AlertEvent

DEFAULT_MAX_POINTS = 2000
MAX_POINTS_LIMIT = 100_000
FIELD_DEPTH = 3  # nested objects are flattened to dotted names this deep


class NotFound(LookupError):
    """An unknown vehicle, topic or field (the API answers 404 naming it)."""


class StoreUnavailable(ConnectionError):
    """A shared store (PostgreSQL) cannot be reached or did not answer in time; the next
    call tries again. The receiver's cue to stop ACKing (back-pressure, not loss)."""


@dataclass(frozen=True, slots=True)
class Decoded:
    """One decoded record of a vehicle."""

    topic: str
    t_ns: int
    data: Mapping[str, Any]


@dataclass(frozen=True, slots=True)
class Progress:
    """How far decoding has gone in one segment file."""

    offset: int = 0  # end of the last decoded MCAP record: bytes before it are stored
    records: int = 0
    done: bool = False  # the footer was read
    error: str | None = None  # decoding stopped here for good (garbled framing)


@dataclass(frozen=True, slots=True)
class Series:
    """The answer of a ``series`` query: exact values, or one entry per time bucket.

    Bucketed: the range [from_ns, to_ns] is cut into ``max_points`` buckets of
    ``bucket_ns``; each non-empty bucket gives its start (``t_ns``), the mean (``values``),
    ``min``, ``max`` and ``count``. Exact: ``min``/``max``/``count`` are None.
    """

    topic: str
    field: str
    t_ns: list[int]
    values: list[float]
    bucketed: bool
    bucket_ns: int | None = None
    min: list[float] | None = None
    max: list[float] | None = None
    count: list[int] | None = None

    def to_obj(self) -> dict[str, Any]:
        """The API's JSON object."""
        out: dict[str, Any] = {"topic": self.topic, "field": self.field, "t_ns": self.t_ns,
                               "values": self.values, "bucketed": self.bucketed}
        if self.bucketed:
            out.update(aggregate="mean", bucket_ns=self.bucket_ns, min=self.min,
                       max=self.max, count=self.count)
        return out


@dataclass(frozen=True, slots=True)
class StoredAlert:
    """An alert event as stored, with its id (events are never rewritten)."""

    id: int
    event: AlertEvent

    def to_obj(self) -> dict[str, Any]:
        """JSON form: the event's fields and the id."""
        return {"id": self.id, **self.event.to_obj()}


ALL_TIME = (-(2**63), 2**63 - 1)  # the bounds of a range not given


def bucket_width(start: int, end: int, max_points: int) -> int:
    """The width of ``max_points`` equal buckets covering [start, end] (ceil, >= 1 ns)."""
    return max(1, -(-(end - start + 1) // max_points))


def bucketed(topic: str, field: str, start: int, width: int,
             rows: Sequence[Sequence[Any]]) -> Series:
    """A bucketed Series from (bucket index, mean, min, max, count) rows."""
    return Series(topic, field, [start + int(r[0]) * width for r in rows],
                  [float(r[1]) for r in rows], True, width, [float(r[2]) for r in rows],
                  [float(r[3]) for r in rows], [int(r[4]) for r in rows])


def not_found(vehicle: str, topic: str, field: str, vehicle_known: bool,
              topic_known: bool) -> NotFound:
    """What a series query names as unknown: the vehicle, else the topic, else the field."""
    if not vehicle_known:
        return NotFound(f"vehicle {vehicle!r} has no decoded series")
    if not topic_known:
        return NotFound(f"topic {topic!r}: no series of vehicle {vehicle!r}")
    return NotFound(f"field {field!r}: topic {topic!r} has no such numeric field")


def skipped_topic(topic: str) -> bool:
    """Raw device bytes and raw CAN frames have no series (their decoded topics have)."""
    return topic.startswith("/raw/") or topic == "/can/raw"


def numeric_fields(data: Mapping[str, Any], prefix: str = "", depth: int = 0
                   ) -> Iterator[tuple[str, float]]:
    """The record's numbers as (dotted field name, value): finite ints and floats, bools as
    0/1, nested objects flattened (``devices.daq.errors``); lists and strings are left out."""
    for key, value in data.items():
        kind = type(value)
        if kind is float:
            if math.isfinite(value):
                yield prefix + key, value
        elif kind is int:
            yield prefix + key, float(value)
        elif kind is bool:
            yield prefix + key, 1.0 if value else 0.0
        elif kind is dict and depth + 1 < FIELD_DEPTH:
            yield from numeric_fields(value, f"{prefix}{key}.", depth + 1)


class DecodedStore(Protocol):
    """What the receiver, the decode worker and the API need of a decoded store."""

    def progress(self, vehicle: str, segment: str) -> Progress:
        """How far ``segment`` is decoded (a fresh Progress when never)."""
        ...

    def all_progress(self) -> dict[tuple[str, str], Progress]:
        """Every segment's progress, keyed by (vehicle, segment)."""
        ...

    def commit(self, vehicle: str, segment: str, progress: Progress,
               records: Sequence[Decoded], events: Sequence[AlertEvent] = ()) -> None:
        """Store the records and alert events decoded from ``segment`` and its new
        progress, all or nothing."""
        ...

    def add_events(self, events: Sequence[AlertEvent]) -> None:
        """Store alert events raised outside decoding (the receiver's offline rule)."""
        ...

    def vehicles(self) -> list[str]:
        """Vehicles with decoded records."""
        ...

    def record_counts(self) -> dict[str, int]:
        """Records stored per vehicle."""
        ...

    def sessions(self, vehicle: str) -> list[dict[str, Any]]:
        """``[{"session", "from_ns", "to_ns", "segments", "records"}]``, oldest first."""
        ...

    def latest(self, vehicle: str) -> dict[str, dict[str, Any]]:
        """The newest record of every topic: ``{topic: {"t_ns", "data"}}``."""
        ...

    def fields(self, vehicle: str) -> dict[str, list[str]]:
        """Every topic with series and its numeric fields."""
        ...

    def series(self, vehicle: str, topic: str, field: str, from_ns: int | None = None,
               to_ns: int | None = None, max_points: int = DEFAULT_MAX_POINTS) -> Series:
        """Values of one field in [from_ns, to_ns] (inclusive); NotFound names what is
        unknown."""
        ...

    def alerts(self, vehicle: str | None = None, limit: int = 200) -> list[StoredAlert]:
        """The newest alert events (of one vehicle or all), oldest first."""
        ...

    def active_alerts(self) -> list[StoredAlert]:
        """The raise events not cleared since."""
        ...

    def prune(self, before_ns: int) -> int:
        """Drop series points older than ``before_ns`` (retention); how many went."""
        ...

    def clear(self) -> None:
        """Forget everything (before a reindex)."""
        ...

    def close(self) -> None:
        """Release the store."""
        ...
