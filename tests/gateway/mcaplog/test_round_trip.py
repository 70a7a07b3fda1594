"""Every catalogue topic: records in → `sungate log cat` out, exactly; schemas as Foxglove's."""

from __future__ import annotations

import json
from typing import Any

from mcap.reader import make_reader

from gateway.cli.app import main
from gateway.core import topics
from gateway.core.record import Record
from gateway.mcaplog.sink import McapSink, SegmentState
from tests.fake_time import FakeTime


def _sample(schema: dict[str, Any], name: str) -> Any:
    if "enum" in schema:
        return schema["enum"][-1]
    kind = schema.get("type")
    kind = kind[0] if isinstance(kind, list) else kind
    if kind == "number":
        return 1.25
    if kind == "integer":
        return 3
    if kind == "string":
        return f"{name}-value"
    if kind == "boolean":
        return True
    if kind == "array":
        return [0.5] * schema.get("minItems", 2)
    if kind == "object":
        if "properties" in schema:
            return {k: _sample(v, k) for k, v in schema["properties"].items()}
        return {"nested": {"a": 1, "b": [1, 2]}}
    return None


def _records(t0: int) -> list[Record]:
    out = []
    for i, entry in enumerate(topics.CATALOGUE.values()):
        name = entry.name + "Example" if entry.family else entry.name
        data = {k: _sample(dict(v), k) for k, v in entry.properties.items()} or {"fl": 2.4}
        t = t0 + i * 1000
        out.append(Record(name, t - 7, data, t))
    return out


def test_every_topic_round_trips_exactly(tmp_path, capsys):
    ft = FakeTime()
    states: list[SegmentState] = []
    sink = McapSink(tmp_path, "car1", "s1", clock=ft.clock(), on_durable=states.append)
    sink.start()
    sent = _records(ft.clock().now_ns())
    for r in sent:
        sink.handle(r)
    sink.stop()
    assert main(["log", "cat", str(tmp_path)]) == 0
    got = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert got == [{"topic": r.topic, "t_ns": r.t_ns, "data": r.data} for r in sent]
    assert states[-1].sealed and states[-1].sha256 and len(states[-1].sha256) == 64
    assert states[-1].durable_bytes == sink.segments[0].stat().st_size
    assert [s.durable_bytes for s in states] == sorted(s.durable_bytes for s in states)


def test_foxglove_schemas_have_foxglove_fields(tmp_path):
    ft = FakeTime()
    sink = McapSink(tmp_path, "car1", "s1", clock=ft.clock())
    sink.start()
    for r in _records(ft.clock().now_ns()):
        sink.handle(r)
    sink.stop()
    with open(sink.segments[0], "rb") as f:
        summary = make_reader(f).get_summary()
    by_topic = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()
                if c.schema_id}
    fix = by_topic["/gps/fix"]
    assert fix.name == "foxglove.LocationFix" and fix.encoding == "jsonschema"
    props = json.loads(fix.data)["properties"]
    assert set(props) >= {"timestamp", "frame_id", "latitude", "longitude", "altitude",
                          "position_covariance", "position_covariance_type"}
    assert set(props["timestamp"]["properties"]) == {"sec", "nsec"}
    log_schema = by_topic["/gateway/log"]
    assert log_schema.name == "foxglove.Log"
    assert set(json.loads(log_schema.data)["properties"]) == {
        "timestamp", "level", "message", "name", "file", "line"}


def test_fsync_policies(tmp_path):
    # 5 flushes 1 s apart; "interval" fsyncs at most every 2.5 s (once here, at t = 3 s).
    for policy, expect_syncs in (("every_flush", 5), ("interval", 1), ("never", 0)):
        calls: list[int] = []
        ft = FakeTime()
        clock = ft.clock()
        sink = McapSink(tmp_path / policy, "car1", "s1", clock=clock, fsync=policy,
                        fsync_interval_s=2.5, flush_interval_s=1.0, fsync_fn=calls.append)
        sink.start()
        calls.clear()
        for _ in range(5):
            ft.advance(1.0)
            t = clock.now_ns()
            sink.handle(Record("/env/wind", t, {"speed_m_s": 1.0}, t))
            sink.tick()
        assert len(calls) == expect_syncs, (policy, calls)
        sink.stop()
