"""The cloud's HTTP API v1 on aiohttp: vehicles, latest values, series, segments, commands,
alerts, the live WebSocket and ``/metrics`` (routes in docs/CLOUD.md and the OpenAPI
document at ``/api/v1/openapi.json``, :mod:`cloud.openapi`).

Every error is JSON ``{"error": "..."}`` with a 4xx status naming the bad parameter;
unknown query parameters are refused too, so a typo is not silently ignored. Queries
run the store's blocking calls in threads, never on the event loop the cars use.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import re
import time
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import orjson
from aiohttp import WSMsgType, web

from cloud import commands as cloud_commands
from cloud.auth import LOOPBACK_CALLER, ApiTokens, Caller, RateLimit
from cloud.catalog import CatalogStore, QueuedCommand
from cloud.dashboard import PUBLIC_PATHS, STATIC, TOKEN_COOKIE, Dashboard, is_page, login_redirect
from cloud.decoded_store import (
    DEFAULT_MAX_POINTS,
    MAX_POINTS_LIMIT,
    DecodedStore,
    NotFound,
    StoreUnavailable,
)
from cloud.laps import DEFAULT_RADIUS_M, lap_table
from cloud.live import LiveHub
from cloud.metrics import CONTENT_TYPE as METRICS_CONTENT_TYPE
from cloud.openapi import document
from gateway.core.errors import ConfigError, ProtocolError
from gateway.uplink.protocol import ID_RE, check_segment

log = logging.getLogger(__name__)

API = "/api/v1"
MAX_BODY = 1024 * 1024  # a twin-model command (base64) fits; nothing else comes close
INT64 = (-(2**63), 2**63 - 1)
PUBLIC = frozenset({f"{API}/openapi.json"}) | PUBLIC_PATHS
ALL_POINTS = 2**62  # the store's every value (laps read whole series)
Handler = Callable[[web.Request], Awaitable[web.StreamResponse]]
CALLER = web.RequestKey("caller", Caller)


class CloudService(Protocol):
    """What the API reads of the receiver."""

    data_dir: Path
    catalog: CatalogStore
    store: DecodedStore
    hub: LiveHub

    def online(self) -> list[str]:
        """Vehicles connected now."""
        ...

    def health(self) -> dict[str, Any]:
        """Connections, rejections, decoding."""
        ...

    async def metrics_text(self) -> bytes:
        """The Prometheus exposition."""
        ...


@dataclass
class ApiSettings:
    """Who may call, and how much."""

    tokens: ApiTokens | None = None  # None: loopback only, every caller is an operator
    rate: RateLimit = field(default_factory=RateLimit)
    max_body: int = MAX_BODY
    lap_gate: tuple[float, float, float] | None = None  # the track's (lat, lon, radius_m)


def json_response(body: Any, status: int = 200, headers: Mapping[str, str] | None = None
                  ) -> web.Response:
    """A JSON answer (orjson: numbers as they are, no NaN)."""
    return web.Response(body=orjson.dumps(body, option=orjson.OPT_NON_STR_KEYS),
                        status=status, content_type="application/json", headers=headers)


class ApiError(Exception):
    """A 4xx answer with a message naming what is wrong."""

    def __init__(self, status: int, message: str, headers: Mapping[str, str] | None = None):
        super().__init__(message)
        self.status = status
        self.headers = headers


# -- parameters ---------------------------------------------------------------------------

def _int(name: str, raw: str, lo: int, hi: int) -> int:
    if not re.fullmatch(r"-?[0-9]{1,20}", raw):
        raise ApiError(400, f"{name}: must be an integer, got {raw[:40]!r}")
    value = int(raw)
    if not lo <= value <= hi:
        raise ApiError(400, f"{name}: must be between {lo} and {hi}, got {value}")
    return value


def _query(request: web.Request, allowed: set[str], required: set[str] = frozenset()
           ) -> dict[str, str]:
    """The query parameters, each once, none unknown, the required ones present."""
    out: dict[str, str] = {}
    for key, value in request.query.items():
        if key not in allowed:
            raise ApiError(400, f"unknown parameter {key!r}; this route takes "
                           f"{', '.join(sorted(allowed)) or 'none'}")
        if key in out:
            raise ApiError(400, f"{key}: given more than once")
        out[key] = value
    for key in sorted(required):
        if key not in out:
            raise ApiError(400, f"{key}: missing (required)")
    return out


def _float(name: str, raw: str, lo: float, hi: float) -> float:
    try:
        value = float(raw)
    except ValueError:
        raise ApiError(400, f"{name}: must be a number, got {raw[:40]!r}") from None
    if not lo <= value <= hi:  # NaN fails too
        raise ApiError(400, f"{name}: must be between {lo:g} and {hi:g}, got {raw[:40]}")
    return value


def _vehicle_id(raw: str) -> str:
    if not ID_RE.fullmatch(raw):
        raise ApiError(404, f"vehicle {raw[:80]!r}: no such vehicle (ids match "
                       f"{ID_RE.pattern})")
    return raw


# -- the app ------------------------------------------------------------------------------

class Api:
    """The routes over one :class:`CloudService`."""

    def __init__(self, service: CloudService, settings: ApiSettings) -> None:
        self.service = service
        self.settings = settings

    def app(self) -> web.Application:
        """The aiohttp application."""
        app = web.Application(middlewares=[self._errors, self._guard],
                              client_max_size=self.settings.max_body)
        r = app.router
        r.add_get(f"{API}/openapi.json", self.openapi)
        r.add_get(f"{API}/health", self.health)
        r.add_get(f"{API}/me", self.me)
        r.add_get(f"{API}/vehicles", self.vehicles)
        r.add_get(f"{API}/vehicles/{{id}}/latest", self.latest)
        r.add_get(f"{API}/vehicles/{{id}}/fields", self.fields)
        r.add_get(f"{API}/vehicles/{{id}}/series", self.series)
        r.add_get(f"{API}/vehicles/{{id}}/sessions", self.sessions)
        r.add_get(f"{API}/vehicles/{{id}}/laps", self.laps)
        r.add_get(f"{API}/vehicles/{{id}}/segments", self.segments)
        r.add_get(f"{API}/vehicles/{{id}}/segments/{{session}}/{{segment}}", self.segment)
        r.add_get(f"{API}/vehicles/{{id}}/commands", self.list_commands)
        r.add_post(f"{API}/vehicles/{{id}}/commands", self.post_command)
        r.add_get(f"{API}/alerts", self.alerts)
        r.add_get(f"{API}/live", self.live)
        r.add_get("/metrics", self.metrics)
        Dashboard(self.settings.tokens).add_routes(r)
        return app

    # -- middlewares ---------------------------------------------------------------

    @web.middleware
    async def _errors(self, request: web.Request, handler: Handler) -> web.StreamResponse:
        """Every refusal as JSON; aiohttp's own (404, 405, 413) too."""
        try:
            return await handler(request)
        except ApiError as exc:
            return json_response({"error": str(exc)}, exc.status, exc.headers)
        except web.HTTPException as exc:
            if exc.status < 400:
                raise
            headers = {k: v for k, v in exc.headers.items() if k.lower() in
                       ("allow", "www-authenticate", "retry-after")}
            return json_response({"error": f"{exc.reason}: {request.method} "
                                  f"{request.path[:200]}"}, exc.status, headers)
        except StoreUnavailable as exc:  # a fleet's PostgreSQL is down or restarting
            return json_response({"error": f"the store is unavailable, try again: {exc}"},
                                 503, {"Retry-After": "2"})

    def caller(self, request: web.Request) -> Caller | None:
        """Who is calling: the bearer token's (or the cookie's) holder."""
        tokens = self.settings.tokens
        if tokens is None:
            return LOOPBACK_CALLER
        auth = request.headers.get("Authorization", "")
        token = auth[7:].strip() if auth[:7].lower() == "bearer " else \
            request.cookies.get(TOKEN_COOKIE, "")
        if not token:
            raise ApiError(401, "authentication required: send Authorization: Bearer TOKEN",
                           {"WWW-Authenticate": 'Bearer realm="sungate"'})
        who = tokens.caller(token)
        if who is None:
            raise ApiError(403, "the token is not valid here")
        return who

    @web.middleware
    async def _guard(self, request: web.Request, handler: Handler) -> web.StreamResponse:
        """Authentication, then the caller's rate limit."""
        if request.path in PUBLIC or request.path.startswith(STATIC):
            who: Caller | None = None
        else:
            try:
                who = self.caller(request)
            except ApiError:
                if is_page(request.path) and request.method == "GET":
                    raise login_redirect(request.path) from None
                raise
            request[CALLER] = who
        key = who.name if who is not None and self.settings.tokens is not None else \
            (request.remote or "?")
        wait = self.settings.rate.allow(key)
        if wait:
            raise ApiError(429, f"rate limit: at most {self.settings.rate.rate:g} requests/s "
                           f"(bursts of {self.settings.rate.burst:g})",
                           {"Retry-After": str(max(1, math.ceil(wait)))})
        return await handler(request)

    # -- helpers ---------------------------------------------------------------------

    async def _known(self, raw: str) -> str:
        """A vehicle the cloud knows (catalog), or 404."""
        vehicle = _vehicle_id(raw)
        known = await asyncio.to_thread(self.service.catalog.vehicle_known, vehicle)
        if not known:
            raise ApiError(404, f"vehicle {vehicle!r}: no such vehicle")
        return vehicle

    # -- routes ----------------------------------------------------------------------

    async def openapi(self, request: web.Request) -> web.Response:
        """The OpenAPI 3 document of these routes."""
        _query(request, set())
        return json_response(document())

    async def health(self, request: web.Request) -> web.Response:
        """Connections, rejections, decoding."""
        _query(request, set())
        return json_response(self.service.health())

    async def me(self, request: web.Request) -> web.Response:
        """Who is calling: the token's name and role (the page hides what it may not do)."""
        _query(request, set())
        who = request[CALLER]
        return json_response({"name": who.name, "role": who.role,
                              "auth": self.settings.tokens is not None})

    async def vehicles(self, request: web.Request) -> web.Response:
        """Every vehicle, online or not, with its latest values and active alerts."""
        _query(request, set())
        svc = self.service
        online = set(svc.online())

        def gather() -> list[dict[str, Any]]:
            active: dict[str, list[dict[str, Any]]] = {}
            for a in svc.store.active_alerts():
                active.setdefault(a.event.vehicle, []).append(a.to_obj())
            out = []
            for v in svc.catalog.vehicles():
                latest = svc.store.latest(v["id"])
                out.append({**v, "online": v["id"] in online, "lag_bytes": lag_bytes(latest),
                            "latest": latest, "alerts": active.get(v["id"], [])})
            return out

        return json_response(await asyncio.to_thread(gather))

    async def latest(self, request: web.Request) -> web.Response:
        """The newest durable record of every topic."""
        _query(request, set())
        vehicle = await self._known(request.match_info["id"])
        return json_response(await asyncio.to_thread(self.service.store.latest, vehicle))

    async def fields(self, request: web.Request) -> web.Response:
        """Every topic with series, and its numeric fields (what ``series`` can ask)."""
        _query(request, set())
        vehicle = await self._known(request.match_info["id"])
        return json_response(await asyncio.to_thread(self.service.store.fields, vehicle))

    async def series(self, request: web.Request) -> web.Response:
        """One field over time: exact values, or time buckets (min/max/mean)."""
        q = _query(request, {"topic", "field", "from_ns", "to_ns", "max_points"},
                   {"topic", "field"})
        vehicle = await self._known(request.match_info["id"])
        lo = _int("from_ns", q["from_ns"], *INT64) if "from_ns" in q else None
        hi = _int("to_ns", q["to_ns"], *INT64) if "to_ns" in q else None
        if lo is not None and hi is not None and lo > hi:
            raise ApiError(400, f"from_ns: {lo} is after to_ns {hi}")
        n = _int("max_points", q["max_points"], 1, MAX_POINTS_LIMIT) \
            if "max_points" in q else DEFAULT_MAX_POINTS
        try:
            s = await asyncio.to_thread(self.service.store.series, vehicle, q["topic"],
                                        q["field"], lo, hi, n)
        except NotFound as exc:
            raise ApiError(404, str(exc)) from None
        return json_response(s.to_obj())

    async def sessions(self, request: web.Request) -> web.Response:
        """The vehicle's sessions and the time range of their records."""
        _query(request, set())
        vehicle = await self._known(request.match_info["id"])
        return json_response(await asyncio.to_thread(self.service.store.sessions, vehicle))

    async def laps(self, request: web.Request) -> web.Response:
        """Laps between crossings of a start/finish gate (default: the first position)."""
        q = _query(request, {"from_ns", "to_ns", "gate_lat", "gate_lon", "radius_m"})
        vehicle = await self._known(request.match_info["id"])
        lo = _int("from_ns", q["from_ns"], *INT64) if "from_ns" in q else None
        hi = _int("to_ns", q["to_ns"], *INT64) if "to_ns" in q else None
        if ("gate_lat" in q) != ("gate_lon" in q):
            raise ApiError(400, "gate_lat: give gate_lat and gate_lon together")
        track = self.settings.lap_gate  # the receiver's --lap-gate, if any
        gate = (_float("gate_lat", q["gate_lat"], -90, 90),
                _float("gate_lon", q["gate_lon"], -180, 180)) if "gate_lat" in q else \
            (track[:2] if track else None)
        radius = _float("radius_m", q["radius_m"], 1, 1000) if "radius_m" in q \
            else (track[2] if track else DEFAULT_RADIUS_M)
        store = self.service.store

        def pairs(topic: str, field: str, a: int | None, b: int | None
                  ) -> list[tuple[int, float]]:
            try:
                s = store.series(vehicle, topic, field, a, b, ALL_POINTS)
            except NotFound:
                return []
            return list(zip(s.t_ns, s.values, strict=True))

        def compute() -> dict[str, Any]:
            a, b = lo, hi
            if a is None and b is None:  # the newest session
                sessions = [s for s in store.sessions(vehicle) if s["from_ns"] is not None]
                if sessions:
                    a, b = sessions[-1]["from_ns"], sessions[-1]["to_ns"]
            lat = pairs("/gps/fix", "latitude", a, b)
            lon = dict(pairs("/gps/fix", "longitude", a, b))
            fixes = [(t, y, lon[t]) for t, y in lat if t in lon]
            used, laps = lap_table(
                fixes, pairs("/power/bus", "power_w", a, b), pairs("/power/pv", "power_w", a, b),
                pairs("/twin/energy", "measured_consumed_kwh", a, b),
                pairs("/twin/energy", "twin_consumed_kwh", a, b), gate, radius)
            return {"gate": None if used is None else
                    {"lat": used[0], "lon": used[1], "radius_m": radius},
                    "from_ns": a, "to_ns": b, "laps": [lap.to_obj() for lap in laps]}

        return json_response(await asyncio.to_thread(compute))

    async def segments(self, request: web.Request) -> web.Response:
        """Sessions and their segments: length, sealed, sha256."""
        _query(request, set())
        vehicle = await self._known(request.match_info["id"])
        rows = await asyncio.to_thread(self.service.catalog.segments, vehicle)
        sessions: dict[str, list[dict[str, Any]]] = {}
        for r in rows:
            name = r["segment"].split("/", 1)[1]
            sessions.setdefault(r["session"], []).append({
                "segment": name, "key": r["segment"], "length": r["length"],
                "offered": r["offered"], "sealed": r["complete"], "sha256": r["sha256"],
                "state": r["state"], "last_seen_ns": r["last_seen_ns"],
                "url": f"{API}/vehicles/{vehicle}/segments/{r['segment']}"})
        return json_response({"vehicle": vehicle, "online": vehicle in self.service.online(),
                              "sessions": [{"session": s, "segments": segs}
                                           for s, segs in sessions.items()]})

    async def segment(self, request: web.Request) -> web.StreamResponse:
        """A segment's bytes; HTTP Range honoured (aiohttp's FileResponse)."""
        _query(request, set())
        vehicle = await self._known(request.match_info["id"])
        key = f"{request.match_info['session']}/{request.match_info['segment']}"
        try:
            check_segment(key)
        except ProtocolError:
            raise ApiError(404, f"segment {key[:140]!r}: no such segment (keys are "
                           "SESSION/seg-NNNNNN.mcap)") from None
        fleet = getattr(self.service, "fleet", None)
        if fleet is not None:  # the bytes are in JetStream, whoever holds the car
            try:
                found = await fleet.cached_file(vehicle, key)
            except OSError as exc:
                raise ApiError(503, f"segment {key!r}: the segment store is unavailable "
                               f"({exc}); try again") from None
            path = found if found is not None else self.service.data_dir / "-" / key
        else:
            path = self.service.data_dir / vehicle / key
        if not path.is_file():
            raise ApiError(404, f"segment {key!r}: vehicle {vehicle!r} has no such segment")
        return web.FileResponse(path, headers={"Content-Type": "application/octet-stream"})

    async def list_commands(self, request: web.Request) -> web.Response:
        """The vehicle's commands, oldest first, with their answers."""
        _query(request, set())
        vehicle = await self._known(request.match_info["id"])
        cmds = await asyncio.to_thread(self.service.catalog.commands, vehicle)
        now = time.time_ns()
        return json_response({"vehicle": vehicle, "online": vehicle in self.service.online(),
                              "commands": [command_obj(c, now) for c in cmds]})

    async def post_command(self, request: web.Request) -> web.Response:
        """Queue a command, as ``sungate cloud send`` does: 202 and its id."""
        _query(request, set())
        who = request[CALLER]
        if not who.may_command:
            raise ApiError(403, f"{who.name} is a viewer: only operators send commands")
        vehicle = await self._known(request.match_info["id"])
        declared = request.content_length
        if declared is not None and declared > self.settings.max_body:
            # refused before reading: a body that never comes must not hold the handler
            raise ApiError(413, f"body: {declared} bytes declared; at most "
                           f"{self.settings.max_body}")
        raw = await request.read()
        try:
            body = orjson.loads(raw)
        except orjson.JSONDecodeError as exc:
            raise ApiError(400, f"body: not JSON ({exc})") from None
        if not isinstance(body, dict):
            raise ApiError(400, 'body: must be a JSON object {"kind", "args"}')
        unknown = sorted(set(body) - {"kind", "args", "expires_s"})
        if unknown:
            raise ApiError(400, f"body: unknown key {unknown[0]!r}; give kind, args, "
                           "expires_s")
        kind = body.get("kind")
        if not isinstance(kind, str):
            raise ApiError(400, "kind: missing or not a string")
        expires = body.get("expires_s")
        if expires is not None and (isinstance(expires, bool) or
                                    not isinstance(expires, (int, float)) or
                                    not 0 < expires <= 365 * 86400):
            raise ApiError(400, "expires_s: must be a number of seconds in (0, 31536000]")
        try:
            args = cloud_commands.validate(kind, body.get("args", {}))
        except ConfigError as exc:
            raise ApiError(400, f"args: {exc}" if kind in cloud_commands.KINDS
                           else f"kind: {exc}") from None
        now = time.time_ns()
        expires_ns = 0 if expires is None else now + int(expires * 1e9)
        queued = await asyncio.to_thread(
            self.service.catalog.queue_command, cloud_commands.new_command_id(now), vehicle,
            kind, args, expires_ns)
        log.info("%s queued command %s (%s) for %s over HTTP", who.name, queued.id, kind,
                 vehicle)
        return json_response({"id": queued.id, "state": "queued"}, 202)

    async def alerts(self, request: web.Request) -> web.Response:
        """Active alerts and the recent raise/clear events."""
        q = _query(request, {"vehicle", "limit"})
        vehicle = await self._known(q["vehicle"]) if "vehicle" in q else None
        limit = _int("limit", q["limit"], 1, 10_000) if "limit" in q else 200
        store = self.service.store

        def gather() -> dict[str, Any]:
            active = [a.to_obj() for a in store.active_alerts()
                      if vehicle is None or a.event.vehicle == vehicle]
            return {"active": active,
                    "recent": [a.to_obj() for a in store.alerts(vehicle, limit)]}

        return json_response(await asyncio.to_thread(gather))

    async def live(self, request: web.Request) -> web.StreamResponse:
        """WebSocket: one JSON text message per durable record (and alert events)."""
        q = _query(request, {"vehicle", "topics"})
        vehicle = await self._known(q["vehicle"]) if "vehicle" in q else None
        topics = None
        if "topics" in q:
            topics = frozenset(t for t in q["topics"].split(",") if t)
            if not topics or any(not t.startswith("/") for t in topics):
                raise ApiError(400, "topics: a comma-separated list of topics such as "
                               "/gps/fix,/power/bus")
        ws = web.WebSocketResponse(heartbeat=30.0, max_msg_size=64 * 1024)
        if not ws.can_prepare(request).ok:
            raise ApiError(400, "live: needs a WebSocket upgrade (GET with Upgrade: "
                           "websocket)")
        await ws.prepare(request)
        hub = self.service.hub
        client = hub.client(ws, vehicle, topics, request.transport)
        pump = asyncio.create_task(client.pump())
        try:
            async for msg in ws:  # the client has nothing to say; we wait for its close
                if msg.type == WSMsgType.ERROR:
                    break
        finally:
            hub.remove(client)
            pump.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await pump
        return ws

    async def metrics(self, request: web.Request) -> web.Response:
        """Prometheus text exposition."""
        _query(request, set())
        return web.Response(body=await self.service.metrics_text(),
                            headers={"Content-Type": METRICS_CONTENT_TYPE})


def lag_bytes(latest: Mapping[str, Any]) -> int | None:
    """The car's unshipped backlog from its newest ``/gateway/health``, when it sent one."""
    health = latest.get("/gateway/health")
    if not health:
        return None
    uplink = health["data"].get("uplink")
    value = uplink.get("backlog_bytes") if isinstance(uplink, dict) else None
    return value if isinstance(value, int) and not isinstance(value, bool) else None


def command_obj(c: QueuedCommand, now_ns: int) -> dict[str, Any]:
    """A command with its state: queued, sent, answered or expired."""
    if c.answered_ns is not None:
        state = "answered"
    elif c.expires_ns and c.expires_ns <= now_ns:
        state = "expired"
    elif c.sent_count:
        state = "sent"
    else:
        state = "queued"
    return {**c.to_obj(), "state": state}
