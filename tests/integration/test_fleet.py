"""The fleet for real: several `sungate cloud serve --db --nats` processes sharing one
PostgreSQL and one NATS JetStream (each the test's own), fed by `sungate run --mock`.

A car fails over when its receiver is SIGKILLed and the fleet's copy ends byte-identical;
a command queued through another receiver is applied once; live records reach a browser
on a receiver the car is not connected to; two connections of one car to two receivers
never both write.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import signal
import socket
import time
import urllib.parse
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import aiohttp
import pytest

from gateway.mcaplog.reader import iter_messages
from gateway.uplink import protocol as p
from tests.nats_server import NatsServer, nats_server
from tests.pg_server import new_database, postgres

pytestmark = pytest.mark.integration

VEHICLE = "sun-shuttle-3"


@pytest.fixture(scope="module")
def pg_url() -> Iterator[str]:
    with postgres() as url:
        yield url


@pytest.fixture
def fleet(pg_url: str, request: pytest.FixtureRequest) -> Iterator[tuple[str, NatsServer]]:
    """(a fresh database's URL, a fresh NATS server) for one test."""
    name = "fleet_" + hashlib.sha1(request.node.name.encode()).hexdigest()[:10]
    with nats_server() as nats:
        yield new_database(pg_url, name), nats


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Receiver:
    """One `cloud serve` process of the fleet."""

    def __init__(self, procs: Any, tmp: Path, name: str, db: str, nats: str,
                 port: int | None = None) -> None:
        self.name = name
        self.port = port or _free_port()
        self.log = tmp / f"{name}.log"
        self.proc = procs.start(
            "cloud", "serve", "--listen", f"127.0.0.1:{self.port}", "--data",
            str(tmp / name), "--db", db, "--nats", nats, "--receiver-id", name,
            "--http", "127.0.0.1:0", "--heartbeat", "2",
            stderr=open(self.log, "ab"))  # noqa: SIM115 - closed by the process end
        line = self.proc.stdout.readline()
        assert line, self.log.read_text()[-3000:]
        self.http = int(json.loads(line)["http"])

    def get(self, path: str, **params: str) -> Any:
        url = f"http://127.0.0.1:{self.http}{path}"
        if params:
            url += "?" + urllib.parse.urlencode(params)
        with urllib.request.urlopen(url, timeout=10) as r:
            return json.load(r)

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)


def _holder(rx: Receiver) -> str | None:
    """The receiver the catalog says holds the car (None: offline or unknown)."""
    for v in rx.get("/api/v1/vehicles"):
        if v["id"] == VEHICLE and v["online"]:
            return str(v.get("receiver") or "")
    return None


def _wait(pred: Any, timeout_s: float, what: Any) -> Any:
    """``pred()`` once true; ``what`` (a text, or a callable giving one) says what failed."""
    end = time.monotonic() + timeout_s
    while True:
        got = pred()
        if got:
            return got
        assert time.monotonic() < end, what() if callable(what) else what
        time.sleep(0.1)


def _identical(car: Path, export: Path) -> list[str]:
    """Keys of the car's segments; asserts the export holds each byte-identical."""
    keys = []
    for seg in sorted((car / VEHICLE).glob("*/seg-*.mcap")):
        key = f"{seg.parent.name}/{seg.name}"
        other = export / VEHICLE / key
        assert other.is_file(), f"{key} not in the fleet's copy"
        assert hashlib.sha256(other.read_bytes()).digest() == \
            hashlib.sha256(seg.read_bytes()).digest(), f"{key} differs"
        keys.append(key)
    assert keys
    return keys


def _export(procs: Any, db: str, nats: str, out: Path) -> dict[str, Any]:
    res = procs.run("cloud", "export", VEHICLE, str(out), "--db", db, "--nats", nats)
    assert res.returncode == 0, res.stderr
    return dict(json.loads(res.stdout))


def test_a_car_fails_over_when_its_receiver_is_killed(procs, tmp_path, fleet):
    db, nats = fleet
    rxs = [Receiver(procs, tmp_path, n, db, nats.url) for n in ("ra", "rb", "rc")]
    car = tmp_path / "car"
    car_proc = procs.start("run", "--mock", "--data", str(car), "--cloud",
                           ",".join(f"127.0.0.1:{r.port}" for r in rxs),
                           "--duration", "16", "--drain-timeout", "40")
    first = _wait(lambda: _holder(rxs[1]), 30, "the car never connected")
    assert first == "ra"  # tried in turn: the first answers
    time.sleep(4)  # mid-stream
    t_kill = time.monotonic()
    rxs[0].kill()
    then = _wait(lambda: (h := _holder(rxs[2])) not in (None, "ra") and h, 30,
                 lambda: "the car did not fail over: " + rxs[1].log.read_text()[-2000:]
                 + rxs[2].log.read_text()[-1000:])
    failover_s = time.monotonic() - t_kill
    assert then == "rb"
    print(f"failover: receiver SIGKILLed -> car held by {then} after {failover_s:.2f} s")
    assert car_proc.wait(120) == 0, car_proc.stderr.read()[-3000:]
    report = _export(procs, db, nats.url, tmp_path / "export")
    keys = _identical(car, tmp_path / "export")
    assert report["segments"] == len(keys) and report["sealed"] == len(keys)
    # every record decoded exactly once, though two receivers decoded the car
    messages = [m for seg in sorted((car / VEHICLE).glob("*/seg-*.mcap"))
                for m in iter_messages(seg)]
    want = sorted(m.publish_time_ns for m in messages if m.topic == "/power/bus")

    def decoded() -> bool:
        s = rxs[2].get(f"/api/v1/vehicles/{VEHICLE}/series", topic="/power/bus",
                       field="power_w", max_points="100000")
        return bool(s["t_ns"] == want)
    _wait(decoded, 30, "the series do not match the car's records")


def test_commands_and_live_through_any_receiver(procs, tmp_path, fleet):
    db, nats = fleet
    ra, rb = (Receiver(procs, tmp_path, n, db, nats.url) for n in ("ra", "rb"))
    car = tmp_path / "car"
    car_proc = procs.start("run", "--mock", "--data", str(car), "--cloud",
                           f"127.0.0.1:{ra.port}", "--duration", "20",
                           "--drain-timeout", "30")
    assert _wait(lambda: _holder(rb), 30, "the car never connected") == "ra"
    # a command queued through rb (the car is on ra) is applied once
    req = urllib.request.Request(
        f"http://127.0.0.1:{rb.http}/api/v1/vehicles/{VEHICLE}/commands", method="POST",
        data=json.dumps({"kind": "show_prompt", "args": {"text": "box"}}).encode(),
        headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=10) as r:
        assert r.status == 202
        cmd_id = json.load(r)["id"]

    async def listen(seconds: float, enough: int) -> list[dict[str, Any]]:
        """Live records through rb until ``enough`` of them or ``seconds`` passed."""
        got: list[dict[str, Any]] = []
        url = f"ws://127.0.0.1:{rb.http}/api/v1/live?vehicle={VEHICLE}"
        async with aiohttp.ClientSession() as session, session.ws_connect(url) as ws:
            end = asyncio.get_running_loop().time() + seconds
            while len(got) < enough and (left := end - asyncio.get_running_loop().time()) > 0:
                try:
                    msg = await ws.receive(timeout=left)
                except TimeoutError:
                    break
                if msg.type != aiohttp.WSMsgType.TEXT:
                    break
                got.append(json.loads(msg.data))
        return got
    live = asyncio.run(listen(20.0, 200))
    assert car_proc.wait(90) == 0, car_proc.stderr.read()[-3000:]
    # live records seen through rb, in the order of the car's log
    messages = [m for seg in sorted((car / VEHICLE).glob("*/seg-*.mcap"))
                for m in iter_messages(seg)]
    order = [(m.topic, m.publish_time_ns, m.data) for m in messages
             if not m.topic.startswith("/raw/")]
    got = [(r["topic"], r["t_ns"], r["data"]) for r in live if r["topic"] != "/alerts"]
    assert len(got) > 50, (ra.get("/api/v1/health"), rb.get("/api/v1/health"))
    start = order.index(got[0])
    assert got == order[start:start + len(got)]
    (cmd,) = ra.get(f"/api/v1/vehicles/{VEHICLE}/commands")["commands"]
    assert cmd["id"] == cmd_id and cmd["state"] == "answered" and cmd["ok"] is True
    applied = [m for m in messages if m.topic == "/uplink/commands" and m.data["id"] == cmd_id]
    assert len(applied) == 1


def _talk(port: int, *msgs: p.Message) -> Any:
    """A raw uplink connection: send ``msgs``, return (socket, decoder, first answer)."""
    s = socket.create_connection(("127.0.0.1", port), 10)
    s.settimeout(10)
    dec = p.FrameDecoder()
    for m in msgs:
        s.sendall(p.encode(m))
    return s, dec


def _answer(s: socket.socket, dec: p.FrameDecoder) -> p.Message:
    while True:
        data = s.recv(65536)
        if not data:
            raise ConnectionError("closed")
        got = dec.feed(data)
        if got:
            return got[0]


def test_two_connections_of_one_car_never_both_write(procs, tmp_path, fleet):
    db, nats = fleet
    ra, rb = (Receiver(procs, tmp_path, n, db, nats.url) for n in ("ra", "rb"))
    key = "s1/seg-000001.mcap"
    hello = p.Hello("split-car", segments=(p.SegmentOffer(key, 0),))
    sa, da = _talk(ra.port, hello)
    assert isinstance(_answer(sa, da), p.Welcome)
    sa.sendall(p.encode(p.Append(key, 0, b"A" * 100)))
    assert _answer(sa, da) == p.Ack(key, 100)
    # a network split: the car reconnects to rb while ra still holds the old connection
    sb, db_ = _talk(rb.port, p.Hello("split-car", segments=(p.SegmentOffer(key, 100),)))
    welcome = _answer(sb, db_)
    assert isinstance(welcome, p.Welcome) and welcome.segments[key] == 100
    sa.sendall(p.encode(p.Append(key, 100, b"stale")))  # the older connection writes
    refused = _answer(sa, da)
    assert isinstance(refused, p.Error) and refused.code == "busy", refused
    sb.sendall(p.encode(p.Append(key, 100, b"B" * 10)))
    assert _answer(sb, db_) == p.Ack(key, 110)
    sa.close()
    sb.close()
    # what the fleet holds is the newer writer's only
    seg = urllib.request.urlopen(
        f"http://127.0.0.1:{ra.http}/api/v1/vehicles/split-car/segments/{key}", timeout=10)
    assert seg.read() == b"A" * 100 + b"B" * 10


@pytest.fixture
def haproxy(tmp_path: Path) -> Iterator[Any]:
    """Start Debian's haproxy (TCP mode) in front of given receivers; stopped at the end."""
    import shutil
    import subprocess

    exe = shutil.which("haproxy") or ("/usr/sbin/haproxy"
                                      if Path("/usr/sbin/haproxy").is_file() else None)
    if exe is None:
        pytest.skip("no haproxy: make test installs Debian's haproxy where it may (root, apt)")
    started: list[subprocess.Popen[bytes]] = []

    def start(backends: list[Receiver]) -> int:
        port = _free_port()
        servers = "\n".join(
            f"  server {r.name} 127.0.0.1:{r.port} check port {r.http} inter 300 fall 1 rise 1"
            for r in backends)
        cfg = tmp_path / "haproxy.cfg"
        cfg.write_text(f"""global
  maxconn 200
defaults
  mode tcp
  timeout connect 2s
  timeout client 120s
  timeout server 120s
frontend uplink
  bind 127.0.0.1:{port}
  default_backend receivers
backend receivers
  balance roundrobin
  option httpchk GET /api/v1/health
{servers}
""")
        proc = subprocess.Popen([exe, "-f", str(cfg), "-db"], stdout=subprocess.DEVNULL,
                                stderr=open(tmp_path / "haproxy.log", "ab"))  # noqa: SIM115
        started.append(proc)
        _wait(lambda: _connects(port), 10, "haproxy did not listen")
        return port
    yield start
    for proc in started:
        proc.terminate()
        proc.wait(10)


def _connects(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), 0.5).close()
        return True
    except OSError:
        return False


def test_a_car_behind_haproxy_fails_over(procs, tmp_path, fleet, haproxy):
    db, nats = fleet
    rxs = [Receiver(procs, tmp_path, n, db, nats.url) for n in ("ra", "rb")]
    front = haproxy(rxs)
    car = tmp_path / "car"
    car_proc = procs.start("run", "--mock", "--data", str(car), "--cloud",
                           f"127.0.0.1:{front}", "--duration", "14", "--drain-timeout", "40")
    first = _wait(lambda: _holder(rxs[0]), 30, "the car never connected")
    time.sleep(3)
    t_kill = time.monotonic()
    victim, other = (rxs[0], rxs[1]) if first == "ra" else (rxs[1], rxs[0])
    victim.kill()
    _wait(lambda: _holder(other) == other.name, 30,
          lambda: "the car did not come back through haproxy: "
          + (tmp_path / "haproxy.log").read_text()[-1500:])
    print(f"failover through haproxy: {time.monotonic() - t_kill:.2f} s")
    assert car_proc.wait(120) == 0, car_proc.stderr.read()[-3000:]
    _export(procs, db, nats.url, tmp_path / "export")
    _identical(car, tmp_path / "export")


def test_nats_and_postgres_down_for_10_s_mid_stream(procs, tmp_path):
    """Back-pressure, not loss: while either is down the receivers stop ACKing (the car
    keeps its data and retries); both recover by themselves, nothing lost or doubled."""
    from tests.pg_server import pg_server

    with pg_server() as pg, nats_server() as nats:
        db = new_database(pg.url, "outage")
        ra, rb = (Receiver(procs, tmp_path, n, db, nats.url) for n in ("ra", "rb"))
        car = tmp_path / "car"
        car_proc = procs.start("run", "--mock", "--data", str(car), "--cloud",
                               f"127.0.0.1:{ra.port},127.0.0.1:{rb.port}", "--duration",
                               "40", "--drain-timeout", "90")
        _wait(lambda: _holder(ra), 30, "the car never connected")
        time.sleep(3)
        nats.stop()
        time.sleep(10)
        nats.start()
        time.sleep(6)
        pg.stop()
        time.sleep(10)
        pg.start()
        assert car_proc.wait(180) == 0, car_proc.stderr.read()[-3000:]
        assert ra.proc.poll() is None and rb.proc.poll() is None  # recovered, not restarted
        _export(procs, db, nats.url, tmp_path / "export")
        _identical(car, tmp_path / "export")
        messages = [m for seg in sorted((car / VEHICLE).glob("*/seg-*.mcap"))
                    for m in iter_messages(seg)]
        for topic, field in (("/power/bus", "power_w"), ("/gps/velocity", "speed_m_s")):
            want = sorted(m.publish_time_ns for m in messages if m.topic == topic)

            def decoded(topic: str = topic, field: str = field,
                        want: list[int] = want) -> bool:
                s = ra.get(f"/api/v1/vehicles/{VEHICLE}/series", topic=topic,
                           field=field, max_points="100000")
                return bool(s["t_ns"] == want)
            _wait(decoded, 60, f"{topic}: the series differ from the car's records")
