"""Real processes: `sungate cloud serve --http` fed by `sungate run --mock`; the API, the
live stream and decoding exactly once across a receiver SIGKILL."""

from __future__ import annotations

import asyncio
import json
import signal
import socket
import time
import urllib.parse
import urllib.request
from collections import Counter
from pathlib import Path
from typing import Any

import aiohttp
import pytest

from gateway.mcaplog.reader import iter_messages

pytestmark = pytest.mark.integration

VEHICLE = "sun-shuttle-3"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _serve(procs, cloud: Path, log: Path, listen: str = "127.0.0.1:0") -> tuple[Any, int, int]:
    server = procs.start("cloud", "serve", "--listen", listen, "--data", str(cloud),
                         "--http", "127.0.0.1:0", "--heartbeat", "2",
                         stderr=open(log, "ab"))  # noqa: SIM115 - closed by the process end
    line = server.stdout.readline()
    assert line, log.read_text()[-3000:]
    started = json.loads(line)
    return server, int(started["listen"].rsplit(":", 1)[1]), int(started["http"])


def _get(port: int, path: str, **params: str) -> Any:
    url = f"http://127.0.0.1:{port}{path}"
    if params:
        url += "?" + urllib.parse.urlencode(params)
    with urllib.request.urlopen(url, timeout=10) as r:
        return json.load(r)


def _wait_decoded(port: int, timeout_s: float = 30) -> dict[str, Any]:
    end = time.monotonic() + timeout_s
    while True:
        health = _get(port, "/api/v1/health")
        if health["decode"]["backlog_bytes"] == 0 and health["decode"]["jobs"]:
            return health
        assert time.monotonic() < end, health
        time.sleep(0.2)


def _cloud_messages(cloud: Path) -> list[Any]:
    return [m for seg in sorted((cloud / VEHICLE).glob("*/seg-*.mcap"))
            for m in iter_messages(seg)]


async def _listen(port: int, seconds: float, clients: int = 3) -> list[list[dict[str, Any]]]:
    """Messages of ``clients`` live subscribers over ``seconds``, each with its arrival."""
    out: list[list[dict[str, Any]]] = [[] for _ in range(clients)]

    async def one(i: int, session: aiohttp.ClientSession) -> None:
        url = f"ws://127.0.0.1:{port}/api/v1/live?vehicle={VEHICLE}"
        async with session.ws_connect(url) as ws:
            end = asyncio.get_running_loop().time() + seconds
            while (left := end - asyncio.get_running_loop().time()) > 0:
                try:
                    msg = await ws.receive(timeout=left)
                except TimeoutError:
                    break
                if msg.type != aiohttp.WSMsgType.TEXT:
                    break
                out[i].append({**json.loads(msg.data), "arrived_ns": time.time_ns()})

    async with aiohttp.ClientSession() as session:
        await asyncio.gather(*(one(i, session) for i in range(clients)))
    return out


def test_serve_decodes_what_run_ships_and_serves_it_live(procs, tmp_path):
    cloud, car = tmp_path / "cloud", tmp_path / "car"
    _server, port, http = _serve(procs, cloud, tmp_path / "cloud.log")
    car_proc = procs.start("run", "--mock", "--data", str(car), "--cloud",
                           f"127.0.0.1:{port}", "--duration", "14", "--drain-timeout", "20")
    deadline = time.monotonic() + 20
    while not _get(http, "/api/v1/vehicles"):  # the vehicle appears once it connected
        assert time.monotonic() < deadline, "the car never connected"
        time.sleep(0.2)
    # a command over HTTP reaches the car, whose answer shows up in GET .../commands
    req = urllib.request.Request(
        f"http://127.0.0.1:{http}/api/v1/vehicles/{VEHICLE}/commands", method="POST",
        data=json.dumps({"kind": "show_prompt", "args": {"text": "box this lap"}}).encode(),
        headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=10) as r:
        assert r.status == 202
        cmd_id = json.load(r)["id"]
    live = asyncio.run(_listen(http, 8.0))
    assert car_proc.wait(90) == 0, car_proc.stderr.read()[-3000:]
    (cmd,) = _get(http, f"/api/v1/vehicles/{VEHICLE}/commands")["commands"]
    assert cmd["id"] == cmd_id and cmd["state"] == "answered" and cmd["ok"] is True
    _wait_decoded(http)

    messages = _cloud_messages(cloud)
    # series: value for value what the cloud's MCAP copy holds
    expected = sorted((m.publish_time_ns, m.data["power_w"]) for m in messages
                      if m.topic == "/power/bus")
    assert len(expected) > 50
    s = _get(http, f"/api/v1/vehicles/{VEHICLE}/series", topic="/power/bus", field="power_w",
             max_points="100000")
    assert not s["bucketed"]
    assert list(zip(s["t_ns"], s["values"], strict=True)) == expected
    latest = _get(http, f"/api/v1/vehicles/{VEHICLE}/latest")
    newest = max((m for m in messages if m.topic == "/gps/velocity"),
                 key=lambda m: m.publish_time_ns)
    assert latest["/gps/velocity"] == {"t_ns": newest.publish_time_ns, "data": newest.data}
    (v,) = _get(http, "/api/v1/vehicles")
    assert v["id"] == VEHICLE and v["online"] is False and v["lag_bytes"] is not None

    # live: every client saw the cloud's records in its order, each once, nothing skipped
    order = [(m.topic, m.publish_time_ns, m.data) for m in messages
             if not m.topic.startswith("/raw/")]
    for c in live:
        got = [(r["topic"], r["t_ns"], r["data"]) for r in c if r["topic"] != "/alerts"]
        assert got
        start = order.index(got[0])
        assert got == order[start:start + len(got)]
    lat = sorted(r["arrived_ns"] - r["t_ns"] for c in live for r in c)
    print(f"sensor-to-client latency: p50 {lat[len(lat) // 2] / 1e9:.3f} s, "
          f"p99 {lat[int(len(lat) * 0.99)] / 1e9:.3f} s over {len(lat)} messages")

    # metrics name the vehicle and count what is stored
    with urllib.request.urlopen(f"http://127.0.0.1:{http}/metrics", timeout=10) as r:
        text = r.read().decode()
    assert f'sungate_vehicle_records_total{{vehicle="{VEHICLE}"}} {float(len(messages))}' \
        in text.replace("_total_total", "_total")


def test_decoding_is_exactly_once_across_a_receiver_sigkill(procs, tmp_path):
    cloud, car = tmp_path / "cloud", tmp_path / "car"
    port = _free_port()
    log = tmp_path / "cloud.log"
    server, _, http = _serve(procs, cloud, log, f"127.0.0.1:{port}")
    car_proc = procs.start("run", "--mock", "--data", str(car), "--cloud",
                           f"127.0.0.1:{port}", "--duration", "16", "--drain-timeout", "40")
    deadline = time.monotonic() + 30
    while _get(http, "/api/v1/health")["decode"]["records"] < 1500:
        assert time.monotonic() < deadline, "nothing decoded"
        time.sleep(0.1)
    server.send_signal(signal.SIGKILL)  # mid-stream: decode jobs in flight
    server.wait(10)
    time.sleep(1.0)
    server, _, http = _serve(procs, cloud, log, f"127.0.0.1:{port}")
    assert car_proc.wait(120) == 0, car_proc.stderr.read()[-3000:]
    _wait_decoded(http)
    messages = _cloud_messages(cloud)
    stored = sum(1 for _ in messages)
    # every record of the cloud's copy stored exactly once: counts per topic agree
    want = Counter(m.topic for m in messages if not m.topic.startswith("/raw/"))
    got = {}
    latest = _get(http, f"/api/v1/vehicles/{VEHICLE}/latest")
    for topic in ("/power/bus", "/imu/accel", "/gps/velocity", "/twin/state"):
        field = next(iter(latest[topic]["data"]))
        s = _get(http, f"/api/v1/vehicles/{VEHICLE}/series", topic=topic, field=field,
                 max_points="100000")
        got[topic] = len(s["t_ns"])
        assert s["t_ns"] == sorted(m.publish_time_ns for m in messages if m.topic == topic)
    assert got == {t: want[t] for t in got}
    with urllib.request.urlopen(f"http://127.0.0.1:{http}/metrics", timeout=10) as r:
        text = r.read().decode()
    assert f'sungate_vehicle_records_total{{vehicle="{VEHICLE}"}} {float(stored)}' in text
