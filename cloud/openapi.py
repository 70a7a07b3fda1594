"""The OpenAPI 3 document of the HTTP API v1, served at ``/api/v1/openapi.json``.

Written by hand beside the routes (:mod:`cloud.api`) and checked against them by
schemathesis in the tests: every answer, errors included, must match its schema.
"""

from __future__ import annotations

from typing import Any

_ERR = {"$ref": "#/components/schemas/Error"}
_INT = {"type": "integer"}
_NINT = {"type": ["integer", "null"]}
_STR = {"type": "string"}
_NSTR = {"type": ["string", "null"]}
_OBJ = {"type": "object"}
_ID = {"name": "id", "in": "path", "required": True, "schema": _STR,
       "description": "vehicle id ([A-Za-z0-9][A-Za-z0-9_.-]{0,63})"}

_RECORD_LATEST = {"type": "object", "required": ["t_ns", "data"],
                  "properties": {"t_ns": _INT, "data": _OBJ}}
_LATEST = {"type": "object", "additionalProperties": _RECORD_LATEST,
           "description": "topic → its newest durable record"}
_ALERT = {"type": "object",
          "required": ["id", "vehicle", "rule", "severity", "state", "t_ns", "value",
                       "message"],
          "properties": {"id": _INT, "vehicle": _STR, "rule": _STR,
                         "severity": {"enum": ["info", "warning", "critical"]},
                         "state": {"enum": ["raised", "cleared"]}, "t_ns": _INT,
                         "value": {"type": ["number", "null"]}, "message": _STR}}
_VEHICLE = {"type": "object",
            "required": ["id", "online", "last_seen_ns", "lag_bytes", "latest", "alerts"],
            "properties": {"id": _STR, "online": {"type": "boolean"},
                           "last_seen_ns": _NINT, "first_seen_ns": _NINT,
                           "lag_bytes": _NINT, "latest": _LATEST,
                           "alerts": {"type": "array", "items": _ALERT},
                           "peer": _NSTR, "software": _NSTR, "boot_id": _NSTR,
                           "segments": _INT, "bytes": _INT, "complete_segments": _INT}}
_SERIES = {"type": "object", "required": ["topic", "field", "t_ns", "values", "bucketed"],
           "properties": {
               "topic": _STR, "field": _STR,
               "t_ns": {"type": "array", "items": _INT,
                        "description": "sample times; bucketed: each bucket's start"},
               "values": {"type": "array", "items": {"type": "number"},
                          "description": "values; bucketed: each bucket's mean"},
               "bucketed": {"type": "boolean"},
               "aggregate": {"enum": ["mean"]},
               "bucket_ns": _INT,
               "min": {"type": "array", "items": {"type": "number"}},
               "max": {"type": "array", "items": {"type": "number"}},
               "count": {"type": "array", "items": _INT}}}
_SEGMENT = {"type": "object",
            "required": ["segment", "key", "length", "sealed", "sha256", "state"],
            "properties": {"segment": _STR, "key": _STR, "length": _INT, "offered": _INT,
                           "sealed": {"type": "boolean"}, "sha256": _NSTR,
                           "state": {"enum": ["complete", "shipping", "caught_up"]},
                           "last_seen_ns": _NINT, "url": _STR}}
_SEGMENTS = {"type": "object", "required": ["vehicle", "online", "sessions"],
             "properties": {"vehicle": _STR, "online": {"type": "boolean"},
                            "sessions": {"type": "array", "items": {
                                "type": "object", "required": ["session", "segments"],
                                "properties": {"session": _STR, "segments": {
                                    "type": "array", "items": _SEGMENT}}}}}}
_COMMAND = {"type": "object", "required": ["id", "vehicle", "kind", "args", "state"],
            "properties": {"id": _STR, "vehicle": _STR, "kind": _STR, "args": _OBJ,
                           "created_ns": _INT, "expires_ns": _INT, "sent_count": _INT,
                           "answered_ns": _NINT, "ok": {"type": ["boolean", "null"]},
                           "result": {"type": ["object", "null"]},
                           "state": {"enum": ["queued", "sent", "answered", "expired"]}}}
_COMMAND_BODY = {"type": "object", "required": ["kind"], "additionalProperties": False,
                 "properties": {
                     "kind": {"enum": ["ping", "set_config", "show_prompt", "reload_twin",
                                       "twin-model"]},
                     "args": {"type": "object", "description":
                              'set_config {"key", "value"}; show_prompt {"text"}; '
                              'twin-model {"model_b64", "sha256"}'},
                     "expires_s": {"type": "number", "exclusiveMinimum": 0,
                                   "maximum": 31536000}},
                 # what each kind's args must hold (cloud.commands.validate)
                 "anyOf": [
                     {"properties": {"kind": {"enum": ["ping", "reload_twin"]}}},
                     {"required": ["args"], "properties": {
                         "kind": {"const": "set_config"},
                         "args": {"required": ["key", "value"], "properties": {"key": _STR}}}},
                     {"required": ["args"], "properties": {
                         "kind": {"const": "show_prompt"},
                         "args": {"required": ["text"], "properties": {"text": _STR}}}},
                     {"required": ["args"], "properties": {
                         "kind": {"const": "twin-model"},
                         "args": {"required": ["model_b64", "sha256"],
                                  "properties": {"model_b64": _STR, "sha256": _STR}}}}]}


def _q(name: str, schema: dict[str, Any], required: bool = False, doc: str = ""
       ) -> dict[str, Any]:
    return {"name": name, "in": "query", "required": required, "schema": schema,
            "description": doc}


def _json(schema: dict[str, Any], doc: str) -> dict[str, Any]:
    return {"description": doc, "content": {"application/json": {"schema": schema}}}


def _op(summary: str, ok: dict[str, Any], errors: tuple[int, ...], params: list[Any],
        ok_status: str = "200", **extra: Any) -> dict[str, Any]:
    responses = {ok_status: ok}
    for status in (*errors, 401, 403, 429):
        responses[str(status)] = _json(_ERR, {
            400: "a bad parameter (named in the error)", 401: "no token",
            403: "a wrong token, or a viewer's token where an operator's is needed",
            404: "an unknown vehicle, topic, field or segment",
            413: "the body is too large", 429: "rate limit (see Retry-After)"}[status])
    return {"summary": summary, "parameters": params, "responses": responses, **extra}


def document() -> dict[str, Any]:
    """The OpenAPI 3.1 document."""
    int64 = {"type": "integer", "minimum": -(2**63), "maximum": 2**63 - 1}
    paths: dict[str, Any] = {
        "/api/v1/me": {"get": _op("who is calling", _json(
            {"type": "object", "required": ["name", "role", "auth"],
             "properties": {"name": _STR, "role": {"enum": ["viewer", "operator"]},
                            "auth": {"type": "boolean"}}}, "the caller"), (400,), [])},
        "/api/v1/health": {"get": _op("receiver health", _json(_OBJ, "connections, "
                                      "rejections, decoding"), (400,), [])},
        "/api/v1/vehicles": {"get": _op(
            "every vehicle", _json({"type": "array", "items": _VEHICLE}, "vehicles"), (400,),
            [])},
        "/api/v1/vehicles/{id}/latest": {"get": _op(
            "the newest durable record of every topic", _json(_LATEST, "topic → record"),
            (400, 404), [_ID])},
        "/api/v1/vehicles/{id}/fields": {"get": _op(
            "topics with series and their numeric fields",
            _json({"type": "object", "additionalProperties": {"type": "array",
                                                              "items": _STR}},
                  "topic → fields"), (400, 404), [_ID])},
        "/api/v1/vehicles/{id}/series": {"get": _op(
            "one field over time", _json(_SERIES, "exact values when at most max_points, "
                                         "else max_points equal time buckets over "
                                         "[from_ns, to_ns] (empty ones left out)"),
            (400, 404),
            [_ID, _q("topic", _STR, True, "e.g. /power/bus"),
             _q("field", _STR, True, "e.g. power_w; nested fields dotted"),
             _q("from_ns", int64, doc="inclusive, UTC ns; after to_ns is a 400"),
             _q("to_ns", int64, doc="inclusive, UTC ns"),
             _q("max_points", {"type": "integer", "minimum": 1, "maximum": 100000},
                doc="default 2000")])},
        "/api/v1/vehicles/{id}/sessions": {"get": _op(
            "sessions and the time range of their decoded records",
            _json({"type": "array", "items": {
                "type": "object", "required": ["session", "from_ns", "to_ns", "segments",
                                               "records"],
                "properties": {"session": _STR, "from_ns": _NINT, "to_ns": _NINT,
                               "segments": _INT, "records": _INT}}}, "sessions"),
            (400, 404), [_ID])},
        "/api/v1/vehicles/{id}/laps": {"get": _op(
            "laps between passes of a start/finish gate (default: the newest session's "
            "first position) with time, distance, energy and the twin's error",
            _json({"type": "object", "required": ["gate", "from_ns", "to_ns", "laps"],
                   "properties": {
                       "gate": {"type": ["object", "null"], "properties": {
                           "lat": {"type": "number"}, "lon": {"type": "number"},
                           "radius_m": {"type": "number"}}},
                       "from_ns": _NINT, "to_ns": _NINT,
                       "laps": {"type": "array", "items": {
                           "type": "object",
                           "required": ["number", "start_ns", "end_ns", "time_s",
                                        "distance_m", "mean_speed_kmh", "energy_used_kwh",
                                        "energy_gained_kwh", "twin_error_pct"],
                           "properties": {
                               "number": _INT, "start_ns": _INT, "end_ns": _INT,
                               "time_s": {"type": "number"}, "distance_m": {"type": "number"},
                               "mean_speed_kmh": {"type": "number"},
                               "energy_used_kwh": {"type": ["number", "null"]},
                               "energy_gained_kwh": {"type": ["number", "null"]},
                               "twin_error_pct": {"type": ["number", "null"]}}}}}},
                  "laps"), (400, 404),
            [_ID, _q("from_ns", int64, doc="inclusive; default the newest session"),
             _q("to_ns", int64, doc="inclusive"),
             _q("gate_lat", {"type": "number", "minimum": -90, "maximum": 90},
                doc="with gate_lon (one without the other is a 400)"),
             _q("gate_lon", {"type": "number", "minimum": -180, "maximum": 180}),
             _q("radius_m", {"type": "number", "minimum": 1, "maximum": 1000},
                doc="default 15")])},
        "/api/v1/vehicles/{id}/segments": {"get": _op(
            "sessions and segments", _json(_SEGMENTS, "segments"), (400, 404), [_ID])},
        "/api/v1/vehicles/{id}/segments/{session}/{segment}": {"get": _op(
            "a segment's bytes (HTTP Range honoured)",
            {"description": "the MCAP bytes",
             "content": {"application/octet-stream": {"schema": {"type": "string",
                                                                 "format": "binary"}}}},
            (400, 404),
            [_ID, {"name": "session", "in": "path", "required": True, "schema": _STR},
             {"name": "segment", "in": "path", "required": True, "schema": _STR,
              "description": "seg-NNNNNN.mcap"}])},
        "/api/v1/vehicles/{id}/commands": {
            "get": _op("the vehicle's commands and answers", _json(
                {"type": "object", "required": ["vehicle", "online", "commands"],
                 "properties": {"vehicle": _STR, "online": {"type": "boolean"},
                                "commands": {"type": "array", "items": _COMMAND}}},
                "commands"), (400, 404), [_ID]),
            "post": _op("queue a command (as sungate cloud send)", _json(
                {"type": "object", "required": ["id", "state"],
                 "properties": {"id": _STR, "state": {"enum": ["queued"]}}}, "queued"),
                (400, 404, 413), [_ID], "202",
                requestBody={"required": True, "content": {
                    "application/json": {"schema": _COMMAND_BODY}}})},
        "/api/v1/alerts": {"get": _op(
            "active alerts and recent events",
            _json({"type": "object", "required": ["active", "recent"],
                   "properties": {"active": {"type": "array", "items": _ALERT},
                                  "recent": {"type": "array", "items": _ALERT}}}, "alerts"),
            (400, 404), [_q("vehicle", _STR), _q("limit", {"type": "integer", "minimum": 1,
                                                           "maximum": 10000})])},
        "/api/v1/live": {"get": _op(
            "WebSocket: one JSON text message per durable record, {vehicle, topic, t_ns, "
            "data}; alert events as topic /alerts. A client that reads too slowly is "
            "closed with code 4008.",
            {"description": "switching to the WebSocket protocol"}, (400, 404),
            [_q("vehicle", _STR), _q("topics", _STR, doc="comma-separated; default every "
                                     "topic but /raw/*")], "101")},
        "/metrics": {"get": _op(
            "Prometheus text exposition",
            {"description": "metrics", "content": {"text/plain": {"schema": _STR}}},
            (400,), [])},
    }
    return {
        "openapi": "3.1.0",
        "info": {"title": "sungate cloud", "version": "1",
                 "description": "Decoded data, segments, commands, alerts and the live "
                 "stream of the cars a sungate receiver serves."},
        "paths": paths,
        "components": {
            "schemas": {"Error": {"type": "object", "required": ["error"],
                                  "properties": {"error": _STR}}},
            "securitySchemes": {"bearer": {"type": "http", "scheme": "bearer"},
                                "cookie": {"type": "apiKey", "in": "cookie",
                                           "name": "sungate_token"}}},
        "security": [{"bearer": []}, {"cookie": []}],
    }
