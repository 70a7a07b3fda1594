"""Campaign (issue #20): ≥ 20 SIGKILLs of `sungate cloud serve` while cars ship.

Two `sungate run --mock` cars (segments rotating every 8 s) ship to one receiver; the
receiver is SIGKILLed at random moments while it stores their bytes, and restarted on
the same port and folder.
After each kill: every length the catalog recorded (after its fsync, before the ACK) is
still on disk, every segment the car marked confirmed is byte-identical in the cloud,
every byte the cloud holds is the car's. At the end the cars stop, drain (exit 0) and
the cloud copies are byte-identical. `make test` runs one kill and one car.
"""

from __future__ import annotations

import random
import signal
import time
from pathlib import Path

import pytest

from cloud.catalog import Catalog
from gateway.mcaplog.retention import is_confirmed
from tests.campaign_checks import (
    TOKEN,
    car_file,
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
from tests.polling import wait_for

pytestmark = pytest.mark.integration


def _acked_are_on_disk(cloud: Path, vehicles: list[str]) -> int:
    """Bytes the catalog says were acked, each still in the cloud's files; their sum."""
    catalog = Catalog(cloud)
    total = 0
    try:
        for vehicle in vehicles:
            for row in catalog.segments(vehicle):
                if row["length"] == 0:  # offered in a HELLO, nothing stored (nor acked) yet
                    continue
                stored = cloud / vehicle / row["segment"]
                assert stored.exists() and stored.stat().st_size >= row["length"], row
                total += row["length"]
    finally:
        catalog.close()
    return total


def _cloud_bytes(cloud: Path) -> int:
    return sum(p.stat().st_size for p in cloud.glob("*/*/seg-*.mcap"))


def _receiver_campaign(procs, tmp_path: Path, kills: int, cars: int,
                       seed: int) -> dict[str, object]:
    rng = random.Random(seed)
    vehicles = [f"car{i + 1}" for i in range(cars)]
    cloud, car = tmp_path / "cloud", tmp_path / "car"
    tokens = write_tokens(tmp_path / "tokens.toml", vehicles)
    server, port = serve(procs, cloud, tokens)
    config = car_file(procs, tmp_path / "car.toml", segment_max_s=8.0)
    logs = [tmp_path / f"{v}.log" for v in vehicles]
    runs = [start_logged(procs, log, "run", "-c", str(config), "--mock", "--vehicle", v,
                         "--data", str(car),
                         "--cloud", f"127.0.0.1:{port}", "--token", TOKEN,
                         "--drain-timeout", "120", "-q")
            for v, log in zip(vehicles, logs, strict=True)]
    assert wait_for(lambda: all(any((cloud / v).glob("*/seg-*.mcap")) for v in vehicles),
                    90), "the cars never reached the cloud"
    acked_checked = confirmed_checked = 0
    restart_s: list[float] = []
    for _ in range(kills):
        # kill while the cars ship: once the (re)started receiver stores new bytes
        stored = _cloud_bytes(cloud)
        wait_for(lambda stored=stored: _cloud_bytes(cloud) > stored, 120)
        time.sleep(rng.uniform(0.5, 3.0))
        for run, log in zip(runs, logs, strict=True):
            assert run.poll() is None, log.read_text()[-3000:]
        server.send_signal(signal.SIGKILL)  # the receiver dies mid-upload
        server.wait(10)
        acked_checked = max(acked_checked, _acked_are_on_disk(cloud, vehicles))
        for v in vehicles:
            cloud_is_a_prefix(car, cloud, v)
            for seg in segments(car, v):
                if is_confirmed(seg):  # the car was told the cloud holds it all
                    assert sha(cloud / v / seg.parent.name / seg.name) == sha(seg), seg
                    confirmed_checked += 1
        time.sleep(rng.uniform(0.0, 0.5))
        t0 = time.monotonic()
        server, _ = serve(procs, cloud, tokens, port=port)
        restart_s.append(time.monotonic() - t0)
    t_stop = time.monotonic()
    for run in runs:
        run.send_signal(signal.SIGTERM)
    for run, log in zip(runs, logs, strict=True):
        assert run.wait(180) == 0, log.read_text()[-3000:]
    drain_s = time.monotonic() - t_stop
    n_segments = n_bytes = records = 0
    for v in vehicles:
        n, b = identical(car, cloud, v)
        n_segments, n_bytes = n_segments + n, n_bytes + b
        records += sum(sequences(car, v).values())
    return {"receiver_sigkills": kills, "cars": cars,
            "catalog_acked_bytes_checked_max": acked_checked,
            "confirmed_segment_checks": confirmed_checked,
            "restart_to_listening_s_max": max(restart_s),
            "drain_after_sigterm_s": drain_s, "segments_identical": n_segments,
            "bytes_identical": n_bytes, "records": records}


def test_receiver_kill_campaign_short(procs, tmp_path):
    print_figures("receiver SIGKILL (short)",
                  _receiver_campaign(procs, tmp_path, kills=1, cars=1, seed=3))


@pytest.mark.soak
@pytest.mark.timeout(3600)
def test_receiver_kill_campaign(procs, tmp_path):
    figures = _receiver_campaign(procs, tmp_path, kills=20, cars=2, seed=20)
    print_figures("receiver SIGKILL", figures)
    assert figures["receiver_sigkills"] >= 20
