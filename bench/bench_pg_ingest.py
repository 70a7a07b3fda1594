"""PostgreSQL decoded-store ingest: records/s committed by ``PostgresStore.commit``, the
old INSERT path (executemany) against COPY into the staging table.

Prints figures; not a pass/fail test. Commits hold what a decode job holds: the
reference car's full mix (bench_logger.full_load: WTGAHRS1, GPS, DAQ blocks and their
engineering topics, WS22 CAN raw + decoded, health; 401 records per data-second) for
one data-second per commit (live, a job per 1 s flush) and 60 data-seconds (catch-up
after an outage, a reindex). The server is a fresh one of its own with PostgreSQL's
default durability (fsync, synchronous_commit on) unless ``--url`` names another.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # bench/'s own helpers
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # tests.pg_server
from bench_logger import full_load

from cloud.decoded_pg import PostgresStore
from cloud.decoded_store import Decoded, Progress, numeric_fields, skipped_topic


def batches(seconds: int, per_commit_s: int, offset_s: int = 0) -> list[list[Decoded]]:
    """``seconds`` of the reference car as Decoded batches of ``per_commit_s`` each."""
    recs = full_load(seconds)
    shift = offset_s * 1_000_000_000
    out: list[list[Decoded]] = []
    per = len(recs) // seconds * per_commit_s
    for i in range(0, len(recs), per):
        out.append([Decoded(r.topic, r.t_ns + shift, r.data) for r in recs[i:i + per]])
    return out


def points_of(batch: list[Decoded]) -> int:
    """The series points a batch stores."""
    return sum(len(list(numeric_fields(r.data))) for r in batch
               if not skipped_topic(r.topic))


def run(url: str, bulk: str, work: list[list[Decoded]]) -> float:
    """Seconds to commit every batch (one segment, progress advancing)."""
    store = PostgresStore(url, bulk=bulk)
    store.commit("warm", "s0/seg-000001.mcap", Progress(1, 1), work[0][:50])  # series ids
    n = 0
    t0 = time.perf_counter()
    for k, batch in enumerate(work):
        n += len(batch)
        store.commit("car1", "s1/seg-000001.mcap", Progress(k + 1, n), batch)
    dt = time.perf_counter() - t0
    store.close()
    return dt


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--url", help="an existing server (a fresh database is made on it)")
    parser.add_argument("--seconds", type=int, default=240, help="data-seconds per run")
    parser.add_argument("--repeat", type=int, default=3, help="best of")
    args = parser.parse_args()
    from tests.pg_server import PgServer, new_database

    server = None if args.url else PgServer(durable=True)
    base = args.url or server.url  # type: ignore[union-attr]
    try:
        import psycopg

        with psycopg.connect(base) as db:
            version = db.execute("SHOW server_version").fetchone()
            fsync = db.execute("SHOW fsync").fetchone()
        print(f"machine: {platform.machine()} python {platform.python_version()} "
              f"psycopg {psycopg.__version__} PostgreSQL {version[0] if version else '?'} "
              f"(fsync {fsync[0] if fsync else '?'})")
        for per_commit_s in (1, 60):
            work = batches(args.seconds, per_commit_s)
            n_rec = sum(len(b) for b in work)
            n_pts = sum(points_of(b) for b in work)
            line = (f"{per_commit_s:3d} s per commit ({n_rec // len(work)} records, "
                    f"{n_pts // len(work)} points):")
            print(line)
            for bulk, name in (("insert", "INSERT executemany (before)"),
                               ("stage", "COPY to staging + INSERT ON CONFLICT"),
                               ("copy", "COPY into points (default)")):
                best = min(run(new_database(base, f"bench_{per_commit_s}_{bulk}_{i}"), bulk,
                               work) for i in range(args.repeat))
                print(f"    {name:38s} {n_rec / best:9.0f} records/s  "
                      f"{n_pts / best:9.0f} points/s  {best / len(work) * 1e3:7.1f} ms/commit")
    finally:
        if server is not None:
            server.close()


if __name__ == "__main__":
    main()
