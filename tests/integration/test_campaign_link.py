"""Campaign (issue #20): ≥ 200 link faults between a real car and a real receiver.

`sungate run --mock` ships to `sungate cloud serve` through the fault proxy
(tests/cloud/faultproxy.py), which in turn resets every connection, resets connections
after a random number of bytes, stalls (a black hole, now and then longer than the
3 heartbeats that declare a link dead) and cuts the stream into small slices. After
SIGTERM the car drains: exit 0, every segment sealed, confirmed and byte-identical in the
cloud, sequences without a gap or a duplicate. `make test` runs a few faults.
"""

from __future__ import annotations

import random
import signal
import time
from collections import Counter
from pathlib import Path

import pytest

from tests.campaign_checks import (
    TOKEN,
    cloud_is_a_prefix,
    identical,
    print_figures,
    sequences,
    serve,
    start_logged,
    write_tokens,
)
from tests.cloud.faultproxy import FaultProxy
from tests.integration.conftest import cat
from tests.polling import wait_for

pytestmark = pytest.mark.integration

KINDS = ("reset", "reset_after_bytes", "stall", "slice")


def _link_campaign(procs, tmp_path: Path, faults: int, seed: int) -> dict[str, object]:
    rng = random.Random(seed)
    cloud, car = tmp_path / "cloud", tmp_path / "car"
    _server, port = serve(procs, cloud, write_tokens(tmp_path / "tokens.toml", ["car1"]))
    proxy = FaultProxy(port, seed=seed).start()
    kinds: Counter[str] = Counter()
    long_stalls = dead_link_reconnects = 0
    try:
        car_log = tmp_path / "car.log"
        run = start_logged(procs, car_log, "run", "--mock", "--vehicle", "car1", "--data",
                           str(car), "--cloud", f"127.0.0.1:{proxy.port}", "--token", TOKEN,
                           "--drain-timeout", "120", "-q")
        assert wait_for(lambda: any((cloud / "car1").glob("*/seg-*.mcap")), 60), \
            "nothing reached the cloud"
        t0 = time.monotonic()
        seen = 0  # the proxy's connection count when the link was last cut
        for i in range(faults):
            assert run.poll() is None, car_log.read_text()[-3000:]
            # every fault hits a live link: after a cut, wait for the car's next connection
            # (its backoff grows while connections die before an ACK) and let data flow
            assert wait_for(lambda seen=seen: proxy.connections > seen, 120), \
                f"fault {i}: the car never reconnected: {car_log.read_text()[-3000:]}"
            time.sleep(rng.uniform(0.3, 1.0))
            kind = KINDS[i % len(KINDS)] if i < len(KINDS) else rng.choice(KINDS)
            if kind == "reset":
                proxy.reset_all()
                seen = proxy.connections
            elif kind == "reset_after_bytes":
                resets = proxy.resets
                proxy.faults.reset_after = (200, 8_000)
                proxy.reset_all()  # the next connections get a byte budget, until one is cut
                if wait_for(lambda resets=resets: proxy.resets > resets, 60):
                    seen = proxy.connections
                proxy.faults.reset_after = None
            elif kind == "stall":
                # mostly shorter than the dead-link timeout (3 heartbeats of 2 s), some longer
                long = i >= len(KINDS) and rng.random() < 0.1
                long_stalls += long
                before = proxy.connections
                proxy.faults.stalled = True
                time.sleep(rng.uniform(6.5, 8.0) if long else rng.uniform(0.2, 2.5))
                proxy.faults.stalled = False
                if long:  # the car gives the link up after 6 s (later on a loaded machine)
                    dead_link_reconnects += wait_for(
                        lambda before=before: proxy.connections > before, 15)
            else:
                proxy.faults.slice_bytes = rng.choice((1, 7, 512))
                time.sleep(rng.uniform(0.5, 1.5))
                proxy.faults.slice_bytes = None
            kinds[kind] += 1
            if i % 25 == 0:
                cloud_is_a_prefix(car, cloud)
        faulted_s = time.monotonic() - t0
        t_stop = time.monotonic()
        run.send_signal(signal.SIGTERM)
        assert run.wait(180) == 0, car_log.read_text()[-3000:]
        drain_s = time.monotonic() - t_stop
    finally:
        proxy.stop()
    n_segments, n_bytes = identical(car, cloud)
    records = sequences(car)
    health = cat(procs, str(car), "--topic", "/gateway/health")[-1]["data"]
    return {"faults": sum(kinds.values()), **{f"faults_{k}": kinds[k] for k in KINDS},
            "stalls_past_dead_link_timeout": long_stalls,
            "of_those_the_car_gave_up": dead_link_reconnects,
            "proxy_connections": proxy.connections,
            "proxy_resets_after_bytes": proxy.resets,
            "car_reconnects": health["uplink"].get("reconnects"),
            "faulted_s": faulted_s, "drain_after_sigterm_s": drain_s,
            "segments_identical": n_segments, "bytes_identical": n_bytes,
            "records": sum(records.values()), "sequence_gaps_or_duplicates": 0}


def test_link_campaign_short(procs, tmp_path):
    figures = _link_campaign(procs, tmp_path, faults=4, seed=2)
    print_figures("link faults (short)", figures)
    cuts = figures["faults_reset"] + figures["faults_reset_after_bytes"]
    assert figures["proxy_connections"] > cuts  # each cut hit a live link, the car came back


@pytest.mark.soak
@pytest.mark.timeout(3600)
def test_link_campaign(procs, tmp_path):
    figures = _link_campaign(procs, tmp_path, faults=200, seed=20)
    print_figures("link faults", figures)
    assert figures["faults"] >= 200
    cuts = figures["faults_reset"] + figures["faults_reset_after_bytes"]
    assert figures["proxy_connections"] > cuts  # each cut hit a live link, the car came back
