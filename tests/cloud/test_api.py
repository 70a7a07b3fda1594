"""The HTTP API v1 over a receiver that decoded a shipped drive (aiohttp's test client)."""

from __future__ import annotations

import contextlib
import hashlib
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import orjson
import pytest
from aiohttp import WSMsgType

from cloud.alerts import AlertConfig, Rule
from cloud.auth import ApiTokens, Caller
from tests.cloud.service import SESSION, VEHICLE, Drive, settings_with, shipped_drive, with_api

KEY = f"{SESSION}/seg-000001.mcap"


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Drive]:
    tmp = tmp_path_factory.mktemp("api")
    return tmp / "cloud", shipped_drive(tmp, 120.0)


@contextlib.contextmanager
def fresh_copy(cloud: Path) -> Iterator[Path]:
    """The shipped copies in a directory of their own, not yet decoded."""
    with tempfile.TemporaryDirectory() as d:
        shutil.copytree(cloud, Path(d) / "cloud", ignore=shutil.ignore_patterns(
            ".decoded*", ".decoder.lock"))
        yield Path(d) / "cloud"


def api(drive: tuple[Path, Drive], fn: Any, **kw: Any) -> Any:
    return with_api(drive[0], fn, **kw)


def test_vehicles_latest_and_lag(drive):
    async def go(client, rx):
        r = await client.get("/api/v1/vehicles")
        assert r.status == 200
        (v,) = await r.json()
        assert v["id"] == VEHICLE and v["online"] is False
        assert v["lag_bytes"] == 1000 + 119  # the newest health record's uplink backlog
        assert v["latest"]["/power/bus"]["data"]["power_w"] == pytest.approx(1000.0)
        latest = await (await client.get(f"/api/v1/vehicles/{VEHICLE}/latest")).json()
        assert latest == v["latest"]
        assert "/raw/daq" not in latest  # raw device bytes are not decoded
        assert latest["/twin/state"]["t_ns"] == max(
            r.t_ns for r in drive[1].records if r.topic == "/twin/state")

    api(drive, go)


def test_series_exact_matches_the_mcap_value_for_value(drive):
    expected = drive[1].values("/power/bus", "power_w")
    assert len(expected) == 1200

    async def go(client, rx):
        r = await client.get(f"/api/v1/vehicles/{VEHICLE}/series", params={
            "topic": "/power/bus", "field": "power_w", "max_points": "5000"})
        body = await r.json()
        assert r.status == 200 and body["bucketed"] is False
        assert list(zip(body["t_ns"], body["values"], strict=True)) == expected
        # inclusive bounds
        lo, hi = expected[100][0], expected[199][0]
        r = await client.get(f"/api/v1/vehicles/{VEHICLE}/series", params={
            "topic": "/power/bus", "field": "power_w", "from_ns": str(lo), "to_ns": str(hi)})
        body = await r.json()
        assert body["t_ns"] == [t for t, _ in expected[100:200]]
        # nested fields are dotted
        r = await client.get(f"/api/v1/vehicles/{VEHICLE}/series", params={
            "topic": "/gateway/health", "field": "uplink.backlog_bytes"})
        assert (await r.json())["values"][:3] == [1000.0, 1001.0, 1002.0]

    api(drive, go)


def test_series_bucketed_gives_min_max_mean_per_bucket(drive):
    expected = drive[1].values("/power/bus", "power_w")

    async def go(client, rx):
        r = await client.get(f"/api/v1/vehicles/{VEHICLE}/series", params={
            "topic": "/power/bus", "field": "power_w", "max_points": "100"})
        body = await r.json()
        assert body["bucketed"] is True and body["aggregate"] == "mean"
        assert len(body["t_ns"]) <= 100 and sum(body["count"]) == len(expected)
        start, width = expected[0][0], body["bucket_ns"]
        assert width * 100 >= expected[-1][0] - start + 1
        for t, mean, lo, hi, n in zip(body["t_ns"], body["values"], body["min"], body["max"],
                                      body["count"], strict=True):
            vals = [v for tt, v in expected if t <= tt < t + width]
            assert len(vals) == n and min(vals) == lo and max(vals) == hi
            assert mean == pytest.approx(sum(vals) / n)

    api(drive, go)


def test_fields_and_not_found(drive):
    async def go(client, rx):
        fields = await (await client.get(f"/api/v1/vehicles/{VEHICLE}/fields")).json()
        assert fields["/power/bus"] == ["current_a", "power_w", "voltage_v"]
        base = f"/api/v1/vehicles/{VEHICLE}/series"
        for params, word in [({"topic": "/nope", "field": "x"}, "topic"),
                             ({"topic": "/power/bus", "field": "nope"}, "field")]:
            r = await client.get(base, params=params)
            assert r.status == 404 and word in (await r.json())["error"]
        r = await client.get("/api/v1/vehicles/ghost/latest")
        assert r.status == 404 and "ghost" in (await r.json())["error"]

    api(drive, go)


@pytest.mark.parametrize(("params", "named"), [
    ({"field": "power_w"}, "topic"),
    ({"topic": "/power/bus"}, "field"),
    ({"topic": "/power/bus", "field": "power_w", "from_ns": "yesterday"}, "from_ns"),
    ({"topic": "/power/bus", "field": "power_w", "max_points": "0"}, "max_points"),
    ({"topic": "/power/bus", "field": "power_w", "max_points": "1e3"}, "max_points"),
    ({"topic": "/power/bus", "field": "power_w", "to_ns": str(2**64)}, "to_ns"),
    ({"topic": "/power/bus", "field": "power_w", "from_ns": "5", "to_ns": "4"}, "from_ns"),
    ({"topic": "/power/bus", "field": "power_w", "colour": "red"}, "colour"),
])
def test_bad_series_parameters_are_400_naming_them(drive, params, named):
    async def go(client, rx):
        r = await client.get(f"/api/v1/vehicles/{VEHICLE}/series", params=params)
        assert r.status == 400
        assert named in (await r.json())["error"]

    api(drive, go)


def test_segments_listing_download_and_range(drive):
    data = drive[1].segments[0].read_bytes()

    async def go(client, rx):
        body = await (await client.get(f"/api/v1/vehicles/{VEHICLE}/segments")).json()
        (session,) = body["sessions"]
        seg = session["segments"][0]
        assert session["session"] == SESSION and seg["key"] == KEY and seg["sealed"]
        assert seg["length"] == len(data)
        assert seg["sha256"] == hashlib.sha256(data).hexdigest()
        r = await client.get(seg["url"])
        assert r.status == 200 and await r.read() == data
        r = await client.get(seg["url"], headers={"Range": "bytes=8-99"})
        assert r.status == 206 and await r.read() == data[8:100]
        for bad in (f"{SESSION}/seg-000009.mcap", f"{SESSION}/..%2F..%2Fetc",
                    "..%2F..%2F.catalog.sqlite3/seg-000001.mcap", f"{SESSION}/x.mcap"):
            r = await client.get(f"/api/v1/vehicles/{VEHICLE}/segments/{bad}")
            assert r.status == 404, bad
            assert "error" in await r.json()

    api(drive, go)


def test_commands_over_http_queue_like_cloud_send(drive):
    async def go(client, rx):
        url = f"/api/v1/vehicles/{VEHICLE}/commands"
        r = await client.post(url, json={"kind": "show_prompt", "args": {"text": "box"}})
        assert r.status == 202
        queued = await r.json()
        assert queued["state"] == "queued"
        (pending,) = rx.catalog.pending_commands(VEHICLE)
        assert pending.id == queued["id"] and pending.args == {"text": "box"}
        listed = (await (await client.get(url)).json())["commands"]
        assert [c["id"] for c in listed] == [queued["id"]] and listed[0]["state"] == "queued"
        rx.catalog.command_answered(VEHICLE, queued["id"], True, {"shown": True})
        listed = (await (await client.get(url)).json())["commands"]
        assert listed[0]["state"] == "answered" and listed[0]["result"] == {"shown": True}
        for body, named in [({"kind": "explode"}, "kind"),
                            ({"kind": "show_prompt", "args": {"txt": 1}}, "args"),
                            ({"kind": "ping", "colour": 1}, "colour"),
                            ({"kind": "ping", "expires_s": -1}, "expires_s"),
                            ([1, 2], "body")]:
            r = await client.post(url, json=body)
            assert r.status == 400 and named in (await r.json())["error"], body
        r = await client.post(url, data=b"{not json")
        assert r.status == 400 and "JSON" in (await r.json())["error"]
        r = await client.post(url, data=b"x" * (2 * 1024 * 1024))
        assert r.status == 413 and "error" in await r.json()

    api(drive, go)


def test_auth_none_viewer_operator_wrong(drive):
    tokens = ApiTokens(((b"viewer-token-1", Caller("pits", "viewer")),
                        (b"operator-token-1", Caller("chief", "operator"))))

    async def go(client, rx):
        url = f"/api/v1/vehicles/{VEHICLE}/commands"
        cmd = {"kind": "ping"}
        r = await client.get("/api/v1/vehicles")
        assert r.status == 401 and r.headers["WWW-Authenticate"].startswith("Bearer")
        r = await client.get("/api/v1/vehicles", headers={"Authorization": "Bearer nope"})
        assert r.status == 403
        viewer = {"Authorization": "Bearer viewer-token-1"}
        operator = {"Authorization": "Bearer operator-token-1"}
        assert (await client.get("/api/v1/vehicles", headers=viewer)).status == 200
        assert (await client.get("/metrics", headers=viewer)).status == 200
        r = await client.post(url, json=cmd, headers=viewer)
        assert r.status == 403 and "viewer" in (await r.json())["error"]
        assert (await client.post(url, json=cmd, headers=operator)).status == 202
        client.session.cookie_jar.update_cookies({"sungate_token": "viewer-token-1"})
        assert (await client.get("/api/v1/alerts")).status == 200
        client.session.cookie_jar.clear()
        assert (await client.get("/api/v1/openapi.json")).status == 200  # public
        # the WebSocket is refused at the handshake
        r = await client.get("/api/v1/live", headers={"Upgrade": "websocket",
                                                      "Connection": "Upgrade"})
        assert r.status == 401
        ws = await client.ws_connect("/api/v1/live", headers=viewer)
        await ws.close()

    api(drive, go, settings=settings_with(tokens))


def test_rate_limit_is_429_with_retry_after(drive):
    from cloud.api import ApiSettings
    from cloud.auth import RateLimit

    async def go(client, rx):
        statuses = [(await client.get("/api/v1/health")).status for _ in range(8)]
        assert statuses[:5] == [200] * 5 and 429 in statuses
        r = await client.get("/api/v1/health")
        assert r.status == 429 and int(r.headers["Retry-After"]) >= 1

    api(drive, go, settings=ApiSettings(rate=RateLimit(rate=0.5, burst=5)))


def test_alerts_raise_and_clear_from_the_decoded_stream(drive):
    rule = Rule("power_high", "/power/bus", "power_w", ">", 1500.0, hold_s=1.0,
                severity="critical", message="{vehicle}: {value:.0f} W")
    cfg = AlertConfig(rules=(rule,), offline_s=None)

    async def go(client, rx):
        body = await (await client.get("/api/v1/alerts")).json()
        states = [(e["rule"], e["state"]) for e in body["recent"]]
        assert states == [("power_high", "raised"), ("power_high", "cleared")]
        raised = body["recent"][0]
        assert raised["severity"] == "critical" and raised["vehicle"] == VEHICLE
        assert raised["value"] > 1500 and raised["message"].startswith("car1: ")
        assert body["active"] == []
        metrics = (await (await client.get("/metrics")).read()).decode()
        assert "sungate_alerts_raised_total 1.0" in metrics

    with fresh_copy(drive[0]) as cloud:  # a directory of its own: events are stored
        with_api(cloud, go, alerts=cfg)


def test_live_stream_pushes_decoded_records_and_drops_a_slow_client(drive):
    async def go(client, rx):
        fast = await client.ws_connect(f"/api/v1/live?vehicle={VEHICLE}&topics=/power/bus")
        slow = await client.ws_connect(f"/api/v1/live?vehicle={VEHICLE}")
        assert len(rx.hub) == 2
        big = b"x" * 60_000
        items = [("/power/bus", orjson.dumps({"vehicle": VEHICLE, "topic": "/power/bus",
                                              "t_ns": i, "data": {"pad": big.decode()}}))
                 for i in range(50)]
        got = []
        for _ in range(20):  # 60 MB; the slow client reads none, its queue holds 60
            rx.hub.publish(VEHICLE, items)
            rx.hub.publish(VEHICLE, [("/gps/fix", b'{"topic": "/gps/fix"}')])
            for _ in range(50):
                msg = await fast.receive(timeout=5)
                got.append(orjson.loads(msg.data)["t_ns"])
        assert got == list(range(50)) * 20  # in order, the other topic filtered out
        assert rx.hub.dropped_clients == 1
        for _ in range(5000):  # what the kernel had buffered, then the end
            msg = await slow.receive(timeout=10)
            if msg.type in (WSMsgType.CLOSE, WSMsgType.CLOSED, WSMsgType.ERROR):
                break
        else:
            raise AssertionError("the slow client was not closed")
        # code 4008 when the close frame got through, else the connection was aborted
        assert slow.close_code in (4008, 1006, None)
        assert len(rx.hub) == 1
        await fast.close()

    api(drive, go, live_queue=60)


def test_live_stream_refuses_bad_parameters(drive):
    async def go(client, rx):
        r = await client.get("/api/v1/live?vehicle=ghost")
        assert r.status == 404
        r = await client.get(f"/api/v1/live?vehicle={VEHICLE}&topics=power")
        assert r.status == 400 and "topics" in (await r.json())["error"]
        r = await client.get(f"/api/v1/live?vehicle={VEHICLE}")  # no upgrade
        assert r.status == 400 and "WebSocket" in (await r.json())["error"]

    api(drive, go)


def test_metrics_are_prometheus_text(drive):
    async def go(client, rx):
        r = await client.get("/metrics")
        text = (await r.read()).decode()
        assert r.status == 200 and r.headers["Content-Type"].startswith("text/plain")
        from prometheus_client.parser import text_string_to_metric_families

        families = {f.name: f for f in text_string_to_metric_families(text)}
        (sample,) = families["sungate_vehicle_records"].samples
        assert sample.labels == {"vehicle": VEHICLE} and sample.value == len(drive[1].records)
        assert families["sungate_decode_backlog_bytes"].samples[0].value == 0

    api(drive, go)


def test_unknown_routes_and_methods_are_json(drive):
    async def go(client, rx):
        r = await client.get("/api/v1/nothing")
        assert r.status == 404 and "error" in await r.json()
        r = await client.delete("/api/v1/vehicles")
        assert r.status == 405 and "error" in await r.json()

    api(drive, go)


def test_the_offline_builtin_raises_for_a_car_gone_quiet(drive):
    cfg = AlertConfig(offline_s=0.5, device_errors=False, lag_mb=None)

    async def go(client, rx):
        import asyncio

        for _ in range(100):
            body = await (await client.get("/api/v1/alerts")).json()
            if body["active"]:
                break
            await asyncio.sleep(0.1)
        (alert,) = body["active"]
        assert alert["rule"] == "offline" and alert["vehicle"] == VEHICLE
        (v,) = await (await client.get("/api/v1/vehicles")).json()
        assert [a["rule"] for a in v["alerts"]] == ["offline"]

    with fresh_copy(drive[0]) as cloud:
        with_api(cloud, go, alerts=cfg)
