"""Campaign (issue #20): the disk fills up, on the car and on the cloud.

Car: `sungate run --mock` ships to a receiver while its file system reports less free
space than ``logging.floor_free_mb`` (256 MiB) now and then (tests/process_faults.py,
``SUNGATE_FREE_BYTES``). Logging stops within a retention check (5 s), resumes when the
space returns; only segments the cloud confirmed may be deleted (whatever leaves the
car is already whole in the cloud); at the end every segment is sealed and
byte-identical in the cloud, sequences without a gap.
(The sink's own test of the floor is tests/gateway/mcaplog/test_retention.py,
``test_sink_refuses_below_floor_and_resumes``.)

Cloud: `sungate cloud serve` whose segment writes fail with ENOSPC now and then
(``SUNGATE_ENOSPC``, a part of a write landing first). The receiver refuses with an
error and cuts the file back to its synced length; the car keeps its data, keeps
logging and retries; when space returns everything ships, byte-identical.
`make test` runs one window of each.
"""

from __future__ import annotations

import random
import signal
import time
from pathlib import Path

import pytest

from gateway.mcaplog.reader import iter_messages
from gateway.mcaplog.retention import is_confirmed
from tests import process_faults
from tests.campaign_checks import (
    TOKEN,
    cloud_is_a_prefix,
    identical,
    print_figures,
    segments,
    sequences,
    serve,
    sha,
    start_logged,
    write_tokens,
)
from tests.integration.conftest import cat
from tests.polling import wait_for

pytestmark = pytest.mark.integration

NS = 1_000_000_000
RETENTION_CHECK_S = 5.0  # McapSink's retention_check_s default (how often it looks)
LOW_FREE_BYTES = 10 * 2**20  # below the 256 MiB floor
QUEUED_S = 3.0  # records may wait that long for the logger (bus linger, a loaded machine)


def _car_disk_full(procs, tmp_path: Path, windows: int, seed: int,
                   backlog: bool) -> dict[str, object]:
    rng = random.Random(seed)
    cloud, car = tmp_path / "cloud", tmp_path / "car"
    _server, port = serve(procs, cloud, write_tokens(tmp_path / "tokens.toml", ["car1"]))
    to_cloud = ("--cloud", f"127.0.0.1:{port}", "--token", TOKEN)
    base = ("run", "--mock", "--vehicle", "car1", "--data", str(car))
    shipped: dict[str, str] = {}  # an earlier, confirmed session: it may go, never be lost
    if backlog:
        res = procs.run(*base, *to_cloud, "--duration", "2", timeout=180)
        assert res.returncode == 0, res.stderr[-3000:]
        shipped = {f"{p.parent.name}/{p.name}": sha(p) for p in segments(car)}
        # and one never shipped (no cloud configured): it must never be deleted
        res = procs.run(*base, "--duration", "2", timeout=180)
        assert res.returncode == 0, res.stderr[-3000:]
    # (those the campaign's run has not shipped yet: it may delete them only once the cloud
    # confirmed them, so whatever goes from the car must already be whole in the cloud)
    unshipped = {p: sha(p) for p in segments(car) if not is_confirmed(p)}
    control = tmp_path / "free-bytes"
    env = {process_faults.ENV_ROOT: str(car), process_faults.ENV_FREE_BYTES: str(control)}
    car_log = tmp_path / "car.log"
    with open(car_log, "a") as f:
        run = process_faults.start(procs, env, *base, *to_cloud, "--drain-timeout", "120",
                                   "-q", stderr=f)
    assert wait_for(lambda: len(segments(car)) > len(unshipped) + len(shipped)
                    or run.poll() is not None, 120)
    time.sleep(3)
    spans: list[tuple[int, int]] = []  # (disk full, space back) in UTC ns
    for _ in range(windows):
        assert run.poll() is None, car_log.read_text()[-3000:]
        time.sleep(rng.uniform(1.0, 3.0))
        control.write_text(str(LOW_FREE_BYTES))
        t_full = time.time_ns()
        time.sleep(RETENTION_CHECK_S + rng.uniform(8.0, 10.0))
        for p, digest in unshipped.items():
            if not p.exists():
                copy = cloud / "car1" / p.parent.name / p.name
                assert copy.exists() and sha(copy) == digest, f"{p}: deleted, not in the cloud"
        control.unlink()
        spans.append((t_full, time.time_ns()))
    time.sleep(3)
    run.send_signal(signal.SIGTERM)
    assert run.wait(180) == 0, car_log.read_text()[-3000:]
    n_segments, n_bytes = identical(car, cloud)
    records = sequences(car)
    for key, digest in shipped.items():  # gone from the car maybe, never from the cloud
        assert sha(cloud / "car1" / key) == digest, key
    for p, digest in unshipped.items():
        assert sha(p if p.exists() else cloud / "car1" / p.parent.name / p.name) == digest, p
    deleted = sum(1 for key in shipped if not (car / "car1" / key).exists())
    deleted_later = sum(1 for p in unshipped if not p.exists())
    times = sorted(m.log_time_ns for p in segments(car) for m in iter_messages(p))
    stop_s: list[float] = []
    resume_s: list[float] = []
    for t_full, t_back in spans:
        # logging stopped within a retention check (plus what was on its way); records
        # received just before the space came back are written just after it
        inside = [t for t in times if t_full <= t < t_back - QUEUED_S * NS]
        last = max(inside, default=t_full)
        stop_s.append((last - t_full) / NS)
        assert last - t_full <= (RETENTION_CHECK_S + 2.0) * NS, \
            f"logged {stop_s[-1]:.1f} s into a full disk"
        after = [t for t in times if t >= t_back]
        assert after, "logging never resumed"
        resume_s.append((after[0] - t_back) / NS)
    health = cat(procs, str(car), "--topic", "/gateway/health")[-1]["data"]
    refused = health["logger"]["refused_records"] if "logger" in health else None
    return {"disk_full_windows": windows, "window_s_mean": sum(
                (b - a) / NS for a, b in spans) / len(spans),
            "stopped_after_s_max": max(stop_s), "resumed_after_s_max": max(resume_s),
            "refused_records": refused,
            "confirmed_segments_deleted_under_floor": deleted,
            "unshipped_at_start": len(unshipped),
            "of_those_deleted_after_the_cloud_confirmed_them": deleted_later,
            "segments_identical": n_segments, "bytes_identical": n_bytes,
            "records": sum(records.values())}


def test_car_disk_full_campaign_short(procs, tmp_path):
    figures = _car_disk_full(procs, tmp_path, windows=1, seed=41, backlog=False)
    print_figures("car disk full (short)", figures)


@pytest.mark.soak
@pytest.mark.timeout(3600)
def test_car_disk_full_campaign(procs, tmp_path):
    figures = _car_disk_full(procs, tmp_path, windows=5, seed=40, backlog=True)
    print_figures("car disk full", figures)
    assert figures["confirmed_segments_deleted_under_floor"] >= 1


def _cloud_disk_full(procs, tmp_path: Path, windows: int, seed: int) -> dict[str, object]:
    rng = random.Random(seed)
    cloud, car = tmp_path / "cloud", tmp_path / "car"
    control = tmp_path / "enospc"
    env = {process_faults.ENV_ROOT: str(cloud), process_faults.ENV_ENOSPC: str(control)}
    tokens = write_tokens(tmp_path / "tokens.toml", ["car1"])
    _server, port = serve(procs, cloud, tokens,
                          start=lambda *a, **kw: process_faults.start(procs, env, *a, **kw))
    car_log = tmp_path / "car.log"
    run = start_logged(procs, car_log, "run", "--mock", "--vehicle", "car1", "--data",
                       str(car), "--cloud", f"127.0.0.1:{port}", "--token", TOKEN,
                       "--drain-timeout", "120", "-q")
    assert wait_for(lambda: any((cloud / "car1").glob("*/seg-*.mcap"))
                    or run.poll() is not None, 120)
    grew_while_full = 0
    for _ in range(windows):
        assert run.poll() is None, car_log.read_text()[-3000:]
        time.sleep(rng.uniform(1.0, 3.0))
        control.touch()
        car_bytes = sum(p.stat().st_size for p in segments(car))
        time.sleep(rng.uniform(5.0, 8.0))
        cloud_is_a_prefix(car, cloud)  # a failed write was cut back, never kept
        open_segment = segments(car)[-1]
        assert not is_confirmed(open_segment)
        grew_while_full += sum(p.stat().st_size for p in segments(car)) > car_bytes
        control.unlink()
    time.sleep(3)
    run.send_signal(signal.SIGTERM)
    assert run.wait(180) == 0, car_log.read_text()[-3000:]
    n_segments, n_bytes = identical(car, cloud)
    records = sequences(car)
    cloud_log = cloud.with_name("cloud.log").read_text()
    health = cat(procs, str(car), "--topic", "/gateway/health")[-1]["data"]
    return {"cloud_disk_full_windows": windows,
            "receiver_write_failures": cloud_log.count("write/fsync failed"),
            "refusals_sent": cloud_log.count("shutdown: cloud storage failed"),
            "car_saw_the_refusal": "cloud storage failed" in car_log.read_text(),
            "car_reconnects": health["uplink"].get("reconnects"),
            "car_kept_logging_windows": grew_while_full,
            "segments_identical": n_segments, "bytes_identical": n_bytes,
            "records": sum(records.values())}


def test_cloud_disk_full_campaign_short(procs, tmp_path):
    figures = _cloud_disk_full(procs, tmp_path, windows=1, seed=43)
    print_figures("cloud disk full (short)", figures)
    assert figures["receiver_write_failures"] >= 1 and figures["car_saw_the_refusal"]
    assert figures["car_kept_logging_windows"] == 1


@pytest.mark.soak
@pytest.mark.timeout(3600)
def test_cloud_disk_full_campaign(procs, tmp_path):
    figures = _cloud_disk_full(procs, tmp_path, windows=5, seed=42)
    print_figures("cloud disk full", figures)
    assert figures["receiver_write_failures"] >= 5 and figures["car_saw_the_refusal"]
    assert figures["car_kept_logging_windows"] == 5


def test_a_refusing_logger_rechecks_the_disk_at_a_bounded_rate(tmp_path):
    """Found by the car campaign: while refusing, the sink ran the whole retention check
    (a scan of the vehicle's log and a statvfs) for every incoming record, ~1 ms each on
    one session and more as the log grows; the logger fell seconds behind its records.
    It now re-checks at most every REFUSING_RECHECK_S, and still resumes at once."""
    from gateway.core.record import Record
    from gateway.mcaplog.retention import Retention
    from gateway.mcaplog.sink import REFUSING_RECHECK_S, McapSink
    from tests.fake_time import FakeTime

    ft = FakeTime()
    clock = ft.clock()
    free = {"bytes": 10**9}
    checks = []
    retention = Retention(tmp_path / "car1", budget_bytes=10**9, floor_free_bytes=10**6,
                          free=lambda _p: checks.append(1) or free["bytes"])
    sink = McapSink(tmp_path, "car1", "s1", clock=clock, retention=retention,
                    retention_check_s=RETENTION_CHECK_S)
    sink.start()

    def write(n: int, dt_s: float = 0.001) -> None:  # 1000 records/s
        for i in range(n):
            ft.advance(dt_s)
            t = clock.now_ns()
            sink.handle(Record("/env/wind", t, {"speed_m_s": float(i)}, t))

    free["bytes"] = 10  # full
    write(6000)  # 6 s: the check at 5 s starts refusing
    assert sink.status()["refusing"]
    checks.clear()
    write(2000)  # 2 s of records refused
    assert sink.status()["refusing"]
    assert len(checks) <= 2 / REFUSING_RECHECK_S + 2, len(checks)  # not one per record
    free["bytes"] = 10**9
    write(int(REFUSING_RECHECK_S / 0.001) + 2)
    assert not sink.status()["refusing"]  # space back: accepted within one re-check
    sink.stop()
