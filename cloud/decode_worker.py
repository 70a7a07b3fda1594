"""The decode worker: turns newly durable segment bytes into stored records, off the ACK path.

It runs in a process of its own (the receiver's event loop only hands it a job per
segment that grew), so decoding costs the ingest path nothing but a pickled tuple. Each
job reads a segment from the offset decoding reached to the durable length the receiver
gives, never further, and commits the records, the alert events they raised and the new
offset in one transaction: a record is stored exactly once across crashes and restarts.
A lock file makes sure two workers never decode one data directory at once.
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import logging
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import orjson

from cloud.alerts import AlertConfig, AlertEvent, RecordAlerts
from cloud.decoded_sqlite import SqliteStore
from cloud.decoded_store import Decoded, DecodedStore, Progress
from gateway.mcaplog.reader import SegmentFollower
from gateway.uplink.protocol import check_id, check_segment

log = logging.getLogger(__name__)

LOCK_NAME = ".decoder.lock"  # the receiver's: one receiver decodes a directory
IDLE_FOLLOWER_S = 600.0  # a segment not grown for this long gives its follower back
PR_SET_PDEATHSIG = 1
LOCK_WAIT_S = 10.0  # a dying worker's last transaction, at most


@dataclass(frozen=True, slots=True)
class Job:
    """Decode ``segment`` of ``vehicle`` up to ``length`` (its durable length)."""

    vehicle: str
    segment: str
    length: int
    live: bool = False  # someone watches the vehicle: return the records as JSON


@dataclass(slots=True)
class JobResult:
    """What a job stored, for the receiver's live stream, alerts and metrics."""

    vehicle: str
    segment: str
    offset: int  # decoding reached this byte
    records: int  # stored by this job
    done: bool = False
    error: str | None = None
    live: list[tuple[str, bytes]] = field(default_factory=list)  # (topic, JSON message)
    events: list[AlertEvent] = field(default_factory=list)
    bad_messages: int = 0
    skipped_chunks: int = 0
    decode_s: float = 0.0
    worker_pid: int = 0


class Decoder:
    """Decoding state of one data directory: the store, the followers, the alert rules."""

    def __init__(self, data_dir: Path, alerts: AlertConfig | None,
                 store: DecodedStore | None = None) -> None:
        self.data_dir = Path(data_dir)
        self.store: DecodedStore = store if store is not None else SqliteStore(self.data_dir)
        active = [(a.event.vehicle, a.event.rule) for a in self.store.active_alerts()]
        self.alerts = RecordAlerts(alerts, active) if alerts is not None else None
        # (vehicle, segment) -> (follower, records stored so far, last used, monotonic)
        self._followers: dict[tuple[str, str], tuple[SegmentFollower, int, float]] = {}

    def path(self, vehicle: str, segment: str) -> Path:
        """The segment's file (validated names: never outside the data directory)."""
        check_id(vehicle, "vehicle id")
        return self.data_dir / vehicle / check_segment(segment)

    def run(self, job: Job) -> JobResult:
        """Decode what is new in the job's segment and commit it."""
        t0 = time.perf_counter()
        key = (job.vehicle, job.segment)
        entry = self._followers.get(key)
        if entry is None:
            progress = self.store.progress(job.vehicle, job.segment)
            if progress.done or progress.error:
                return JobResult(job.vehicle, job.segment, progress.offset, 0, progress.done,
                                 progress.error)
            follower = SegmentFollower(self.path(job.vehicle, job.segment), progress.offset)
            total = progress.records
        else:
            follower, total, _ = entry
        messages = follower.read(job.length)
        # t_ns is the measurement time (MCAP publish_time), as in `sungate log cat`
        records = [Decoded(m.topic, m.publish_time_ns, m.data) for m in messages]
        events: list[AlertEvent] = []
        if self.alerts is not None:
            feed = self.alerts.feed
            for r in records:
                events += feed(job.vehicle, r.topic, r.t_ns, r.data)
        progress = Progress(follower.offset, total + len(records), follower.done,
                            follower.error)
        if records or events or follower.done or follower.error or entry is None:
            try:
                self.store.commit(job.vehicle, job.segment, progress, records, events)
            except Exception:  # not stored: the next job re-reads from the stored offset
                self._followers.pop(key, None)
                raise
        if follower.done or follower.error:
            self._followers.pop(key, None)
            if follower.error:
                log.warning("vehicle %s: %s: decoding stopped at byte %d: %s", job.vehicle,
                            job.segment, follower.offset, follower.error)
        else:
            self._followers[key] = (follower, progress.records, time.monotonic())
        self._forget_idle()
        result = JobResult(job.vehicle, job.segment, follower.offset, len(records),
                           follower.done, follower.error, events=events,
                           bad_messages=follower.bad_messages,
                           skipped_chunks=len(follower.skipped))
        if job.live:
            v = job.vehicle
            result.live = [(r.topic, orjson.dumps(
                {"vehicle": v, "topic": r.topic, "t_ns": r.t_ns, "data": r.data},
                option=orjson.OPT_NON_STR_KEYS)) for r in records]
        result.decode_s = time.perf_counter() - t0
        result.worker_pid = os.getpid()
        return result

    def _forget_idle(self) -> None:
        cutoff = time.monotonic() - IDLE_FOLLOWER_S
        for key in [k for k, (_, _, t) in self._followers.items() if t < cutoff]:
            del self._followers[key]

    def close(self) -> None:
        """Close the store."""
        self.store.close()


# -- the worker process ---------------------------------------------------------------------

_decoder: Decoder | None = None
_lock_file: IO[Any] | None = None


def take_lock(data_dir: Path, wait_s: float = 0.0, name: str = LOCK_NAME) -> IO[Any]:
    """A lock file of the data directory, held until closed or the process ends: the
    receiver's (one receiver decodes a directory; ``reindex`` waits for none) or a
    worker's (a worker left by a killed receiver finishes its transaction before its
    successor reads the progress). BlockingIOError when another process still holds it
    after ``wait_s``."""
    f = open(Path(data_dir) / name, "a+")  # noqa: SIM115 - held for the process's life
    end = time.monotonic() + wait_s
    while True:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            return f
        except BlockingIOError:
            if time.monotonic() >= end:
                f.close()
                raise
            time.sleep(0.05)


def worker_lock_name(index: int) -> str:
    """The lock file of decode worker ``index``."""
    return f".decoder-{index}.lock"


def init_worker(data_dir: str, alerts: AlertConfig | None, index: int = 0,
                db_url: str | None = None) -> None:
    """Pool initializer: die with the receiver, take the worker's lock, open the store."""
    global _decoder, _lock_file
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the receiver ends the worker itself
    try:
        _lock_file = take_lock(Path(data_dir), LOCK_WAIT_S, worker_lock_name(index))
    except BlockingIOError:
        raise RuntimeError(f"{data_dir}: decode worker {index} of an earlier receiver "
                           "still runs") from None
    store: DecodedStore | None = None
    if db_url:
        from cloud.decoded_pg import PostgresStore  # a fleet's: only its workers need psycopg

        for attempt in range(30):  # the server may be restarting: the pool retries anyway
            try:
                store = PostgresStore(db_url)
                break
            except ConnectionError:
                if attempt == 29:
                    raise
                time.sleep(1.0)
    _decoder = Decoder(Path(data_dir), alerts, store)
    log.debug("decode worker %d for %s", os.getpid(), data_dir)


def run_job(job: Job) -> JobResult:
    """Pool entry point: one job on the worker's decoder."""
    assert _decoder is not None, "init_worker did not run"
    return _decoder.run(job)


def prune_job(before_ns: int) -> int:
    """Pool entry point: retention."""
    assert _decoder is not None, "init_worker did not run"
    return _decoder.store.prune(before_ns)
