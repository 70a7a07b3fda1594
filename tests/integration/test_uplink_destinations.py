"""Two destinations at once (issue #16, item 4): the same log to two receivers, each with its
own acked offsets; one down or black-holed never stalls the other; it catches up later."""

from __future__ import annotations

import hashlib
import json
import random
import signal
from collections.abc import Iterator
from pathlib import Path

import pytest

from cloud.receiver import ReceiverThread
from gateway.mcaplog.retention import is_confirmed
from gateway.uplink.client import UplinkClient
from gateway.uplink.destinations import Uplinks
from tests.cloud.conftest import VEHICLE, FakeLog, assert_identical, receiver_config, settings
from tests.cloud.faultproxy import FaultProxy
from tests.polling import wait_for

pytestmark = pytest.mark.integration

TOKEN = "s3cret"


# -- in one process: two receivers, the second behind a fault proxy --------------------------

@pytest.fixture
def two_receivers(tmp_path: Path) -> Iterator[tuple[ReceiverThread, ReceiverThread, FaultProxy]]:
    a = ReceiverThread(receiver_config(tmp_path / "cloud-a")).start()
    b = ReceiverThread(receiver_config(tmp_path / "cloud-b")).start()
    proxy = FaultProxy(b.port).start()
    try:
        yield a, b, proxy
    finally:
        proxy.stop()
        a.stop()
        b.stop()


def _segment(log: FakeLog, rng: random.Random) -> Path:
    seg = log.new_segment()
    for _ in range(3):
        log.grow(seg, rng.randint(20_000, 200_000))
    log.seal(seg)
    return seg


@pytest.mark.parametrize(("fault", "chase_required"), [("black hole", False), ("down", True)])
def test_one_destination_down_never_stalls_the_other(tmp_path, two_receivers, fault: str,
                                                     chase_required: bool):
    a, _b, proxy = two_receivers
    car = tmp_path / "car"
    log = FakeLog(car)
    clients = [UplinkClient(settings(port, name=name), car, VEHICLE, live_states=log.states,
                            live_session=log.session)
               for name, port in (("cloud", a.port), ("chase", proxy.port))]
    required = frozenset({"cloud", "chase"} if chase_required else {"cloud"})
    up = Uplinks(clients, required)
    cloud, chase = up.client("cloud"), up.client("chase")
    log.client = up  # type: ignore[assignment]  (the logger's on_durable hook: both ship)
    up.start()
    rng = random.Random(7)
    try:
        first = _segment(log, rng)
        assert wait_for(lambda: is_confirmed(first, "cloud") and is_confirmed(first, "chase"),
                        20)
        if fault == "black hole":  # a dead zone: bytes vanish, no RST ever arrives
            proxy.faults.stalled = True
        else:  # the chase car's receiver is off: connections refused
            proxy.faults.refuse = True
            proxy.reset_all()
        rest = [_segment(log, rng) for _ in range(3)]
        assert cloud.drain(20), cloud.status()  # the cloud gets everything meanwhile
        assert assert_identical(car, tmp_path / "cloud-a") == 4
        assert all(is_confirmed(s, "cloud") for s in rest)
        assert not any(is_confirmed(s, "chase") for s in rest)
        assert not chase.shipped_everything
        # the whole gateway's drain answers for the required destinations only
        assert up.drain(1.0) is (not chase_required)
        st = up.status()
        assert st["destination"] == "cloud" and st["backlog_bytes"] == 0
        by_name = {d["destination"]: d for d in st["destinations"]}
        assert by_name["chase"]["backlog_bytes"] > 0 and by_name["cloud"]["connected"]
        assert by_name["chase"]["required"] is chase_required
        # the link comes back: the chase car catches up from its own acked offsets
        proxy.faults.stalled = proxy.faults.refuse = False
        assert chase.drain(30), chase.status()
        assert assert_identical(car, tmp_path / "cloud-b") == 4
        assert all(is_confirmed(s, "chase") for s in [first, *rest])
        assert up.drain(5) and up.shipped_everything
        # each destination sent its own bytes once (cloud) and resumed (chase)
        total = sum(s.stat().st_size for s in [first, *rest])
        assert cloud.status()["acked_bytes"] == total
        assert chase.status()["acked_bytes"] == total
    finally:
        up.stop()


# -- real processes: two `sungate cloud serve`, one `sungate run --cloud A --cloud B` -------

def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _serve(procs, tmp_path: Path, cloud: Path, listen: str = "127.0.0.1:0"):
    tokens = tmp_path / "tokens.toml"
    tokens.write_text(f'[vehicles]\ncar1 = "{TOKEN}"\n')
    server = procs.start("cloud", "serve", "--listen", listen, "--data", str(cloud),
                         "--tokens", str(tokens), "--heartbeat", "2")
    line = server.stdout.readline()
    assert line, server.stderr.read()
    return server, int(json.loads(line)["listen"].rsplit(":", 1)[1])


def _copies(car: Path, cloud: Path) -> tuple[int, int]:
    """(segments of the car, of those byte-identical in ``cloud``)."""
    segs = sorted((car / "car1").glob("*/seg-*.mcap"))
    same = 0
    for seg in segs:
        other = cloud / "car1" / seg.parent.name / seg.name
        same += other.exists() and _sha(other) == _sha(seg)
    return len(segs), same


def test_run_ships_the_same_log_to_two_receivers_and_one_catches_up(procs, tmp_path):
    car, chase_dir, cloud_dir = tmp_path / "car", tmp_path / "chase", tmp_path / "cloud"
    _chase, chase_port = _serve(procs, tmp_path, chase_dir)
    cloud_server, cloud_port = _serve(procs, tmp_path, cloud_dir)
    run = ("run", "--mock", "--vehicle", "car1", "--data", str(car), "--token", TOKEN,
           "--cloud", f"chase=127.0.0.1:{chase_port}", "--cloud", f"cloud=127.0.0.1:{cloud_port}")

    res = procs.run(*run, "--duration", "3", "--drain-timeout", "30", timeout=120)
    assert res.returncode == 0, res.stderr[-3000:]
    n, same = _copies(car, chase_dir)
    assert n >= 1 and same == n and _copies(car, cloud_dir) == (n, n)
    for seg in (car / "car1").glob("*/seg-*.mcap"):
        assert is_confirmed(seg, "chase") and is_confirmed(seg, "cloud")
    from tests.integration.conftest import cat

    health = [r["data"]["uplink"] for r in cat(procs, str(car), "--topic", "/gateway/health")]
    names = [[d["destination"] for d in h.get("destinations", ())] for h in health]
    assert ["chase", "cloud"] in names and health[-1]["destination"] == "chase"

    # the cloud receiver goes away: the chase car still gets all of the next run
    cloud_server.send_signal(signal.SIGTERM)
    cloud_server.wait(20)
    res = procs.run(*run, "--duration", "3", "--drain-timeout", "3", timeout=120)
    assert res.returncode == 1, res.stderr[-3000:]  # a required destination lacks it
    n2, same = _copies(car, chase_dir)
    assert n2 > n and same == n2
    assert _copies(car, cloud_dir) == (n2, n)
    second = [s for s in (car / "car1").glob("*/seg-*.mcap") if not is_confirmed(s, "cloud")]
    assert len(second) == n2 - n and all(is_confirmed(s, "chase") for s in second)

    # back on the same port: the next run ships its own log and the cloud catches up
    _serve(procs, tmp_path, cloud_dir, f"127.0.0.1:{cloud_port}")
    res = procs.run(*run, "--duration", "1", "--drain-timeout", "30", timeout=120)
    assert res.returncode == 0, res.stderr[-3000:]
    n3, _ = _copies(car, chase_dir)
    assert n3 > n2 and _copies(car, chase_dir) == (n3, n3)
    assert _copies(car, cloud_dir) == (n3, n3)
