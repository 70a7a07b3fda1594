"""The receiver's side of decoding: which segments grew, handed to the decode worker in turn.

The ACK path only calls :meth:`Indexer.notify` (a dict update); one task sends the worker
a job per grown segment, one at a time, and a segment that grows again while its job
runs is queued once more. A worker that dies (killed, out of memory) is replaced, and
the new one resumes from the offsets the store committed: nothing is decoded twice and
nothing is skipped. After a receiver restart the same happens for every segment whose
durable length is past its decoded offset.
"""

from __future__ import annotations

import asyncio
import logging
import multiprocessing
import zlib
from collections.abc import Callable, Iterable
from concurrent.futures import Executor, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

from cloud.alerts import AlertConfig
from cloud.decode_worker import Job, JobResult, init_worker, prune_job, run_job

log = logging.getLogger(__name__)

Key = tuple[str, str]  # (vehicle, segment)
RESTART_DELAY_S = 1.0


def _context() -> Any:
    """spawn: the worker inherits none of the receiver's threads and sockets, and it is
    the receiver's own child, so it dies with it (PDEATHSIG; a forkserver's children
    outlive a killed receiver and would hold the decoder lock)."""
    return multiprocessing.get_context("spawn")


class _Shard:
    """One decode worker process and the queue of segments waiting for it."""

    def __init__(self, index: int) -> None:
        self.index = index
        self.queue: asyncio.Queue[Key] = asyncio.Queue()
        self.pool: Executor | None = None
        self.task: asyncio.Task[None] | None = None
        self.running: Key | None = None


class Indexer:
    """Decode jobs for one data directory; use on the receiver's event loop.

    With ``workers`` > 1 the vehicles are spread over that many worker processes (by a
    hash of the id, so one vehicle's segments, and its alert state, stay in one worker);
    they share the store, whose writes SQLite serialises.
    """

    def __init__(self, data_dir: Path, alerts: AlertConfig | None,
                 on_result: Callable[[JobResult], None],
                 watching: Callable[[str], bool] = lambda vehicle: False,
                 workers: int = 1, db_url: str | None = None) -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.data_dir = Path(data_dir)
        self.alerts = alerts
        self.on_result = on_result
        self.watching = watching
        self.db_url = db_url  # the workers' decoded store: PostgreSQL, else SQLite in data_dir
        self._target: dict[Key, int] = {}  # durable length to decode to
        self._decoded: dict[Key, int] = {}  # offset decoding reached
        self._finished: set[Key] = set()  # done or stopped for good
        self._queued: set[Key] = set()
        self._shards = [_Shard(i) for i in range(workers)]
        self.jobs = 0
        self.records = 0
        self.decode_s = 0.0
        self.failures = 0
        self.restarts = 0

    def _shard(self, vehicle: str) -> _Shard:
        return self._shards[zlib.crc32(vehicle.encode()) % len(self._shards)]

    # -- from the receiver -----------------------------------------------------------

    def notify(self, vehicle: str, segment: str, length: int) -> None:
        """``segment`` is durable up to ``length``: decode it (soon)."""
        key = (vehicle, segment)
        if key in self._finished or length <= self._target.get(key, -1):
            return
        self._target[key] = length
        self._decoded.setdefault(key, 0)
        self._requeue(key)

    def resume(self, segments: Iterable[tuple[str, str, int]],
               progress: dict[Key, Any]) -> int:
        """After a start: queue every (vehicle, segment, durable length) the store has not
        decoded to its end; how many."""
        n = 0
        for vehicle, segment, length in segments:
            p = progress.get((vehicle, segment))
            if p is not None and (p.done or p.error):
                self._finished.add((vehicle, segment))
                continue
            offset = p.offset if p is not None else 0
            if length > offset:
                self._decoded[(vehicle, segment)] = offset
                self.notify(vehicle, segment, length)
                n += 1
        return n

    @property
    def idle(self) -> bool:
        """No job queued or running (everything notified so far is decoded)."""
        return not self._queued and all(s.running is None for s in self._shards)

    @property
    def workers(self) -> int:
        """How many worker processes decode (at most)."""
        return len(self._shards)

    @property
    def backlog_bytes(self) -> int:
        """Durable bytes not decoded yet."""
        return sum(max(0, t - self._decoded.get(k, 0)) for k, t in self._target.items()
                   if k not in self._finished)

    async def prune(self, before_ns: int) -> int:
        """Retention, run by a worker (the workers own the store's writes)."""
        loop = asyncio.get_running_loop()
        return int(await loop.run_in_executor(self._executor(self._shards[0]), prune_job,
                                              before_ns))

    async def stop(self) -> None:
        """Stop sending jobs; end the workers."""
        tasks = [s.task for s in self._shards if s.task is not None]
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        for shard in self._shards:
            if shard.pool is not None:
                pool, shard.pool = shard.pool, None
                await asyncio.to_thread(pool.shutdown, wait=True, cancel_futures=True)

    # -- the job loops ---------------------------------------------------------------

    def _executor(self, shard: _Shard) -> Executor:
        if shard.pool is None:
            shard.pool = ProcessPoolExecutor(1, mp_context=_context(),
                                             initializer=init_worker,
                                             initargs=(str(self.data_dir), self.alerts,
                                                       shard.index, self.db_url))
        return shard.pool

    async def _run(self, shard: _Shard) -> None:
        loop = asyncio.get_running_loop()
        while True:
            key = await shard.queue.get()
            self._queued.discard(key)
            target = self._target[key]
            job = Job(key[0], key[1], target, self.watching(key[0]))
            shard.running = key
            try:
                result = await loop.run_in_executor(self._executor(shard), run_job, job)
            except BrokenProcessPool:
                log.error("decode worker %d died; starting another (it resumes from the "
                          "stored offsets)", shard.index)
                self.restarts += 1
                broken, shard.pool = shard.pool, None
                if broken is not None:
                    broken.shutdown(wait=False, cancel_futures=True)
                self._requeue(key)
                await asyncio.sleep(RESTART_DELAY_S)
                continue
            except ConnectionError as exc:  # the store is down: again, later
                self.failures += 1
                log.warning("vehicle %s: decoding %s waits for the store: %s", key[0],
                            key[1], exc)
                await asyncio.sleep(RESTART_DELAY_S)
                self._requeue(key)
                continue
            except Exception as exc:  # a bug or an unreadable file: not this segment again
                self.failures += 1
                log.error("vehicle %s: decoding %s failed: %s", key[0], key[1], exc)
                self._finished.add(key)
                continue
            finally:
                shard.running = None
            self.jobs += 1
            self.records += result.records
            self.decode_s += result.decode_s
            self._decoded[key] = result.offset
            if result.done or result.error:
                self._finished.add(key)
                self._target.pop(key, None)
                self._decoded.pop(key, None)
            elif self._target[key] > target:
                self._requeue(key)
            try:
                self.on_result(result)
            except Exception:
                log.exception("handling a decode result failed")

    def _requeue(self, key: Key) -> None:
        if key in self._queued:
            return
        shard = self._shard(key[0])
        self._queued.add(key)
        shard.queue.put_nowait(key)
        if shard.task is None:
            shard.task = asyncio.get_running_loop().create_task(self._run(shard))
