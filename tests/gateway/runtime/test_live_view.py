"""The Foxglove live view: a real server on loopback and a WebSocket client."""

from __future__ import annotations

import json
import threading
import time

import pytest

from gateway.core.bus import Bus
from gateway.core.record import Record
from gateway.runtime.live_view import LAYOUT, FoxgloveSink, frame_transform, layout_json
from tests.foxglove_client import collect

pytestmark = pytest.mark.integration

FIX = {"latitude": 45.75, "longitude": 126.63, "altitude": 150.0,
       "position_covariance": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 4.0],
       "position_covariance_type": 2, "timestamp": None, "frame_id": "gps"}


def _feed(bus: Bus, stop: threading.Event) -> None:
    t = time.time_ns()
    while not stop.is_set():
        t += 100_000_000
        bus.publish(Record("/gps/fix", t, FIX))
        bus.publish(Record("/imu/quaternion", t, {"w": 1.0, "x": 0.0, "y": 0.0, "z": 0.0}))
        bus.publish(Record("/not/in/catalogue", t, {"x": 1}))
        time.sleep(0.02)


def test_channels_carry_their_schemas_and_the_records_reach_a_viewer():
    sink = FoxgloveSink("127.0.0.1", 0)
    bus = Bus()
    bus.add_sink(sink, queue_size=sink.queue_size)
    bus.start()
    stop = threading.Event()
    feeder = threading.Thread(target=_feed, args=(bus, stop))
    feeder.start()
    try:
        seen = collect(f"ws://127.0.0.1:{sink.port}", {"/gps/fix", "/tf"}, want=3)
    finally:
        stop.set()
        feeder.join()
        bus.stop()
    fix = seen.channels["/gps/fix"]
    assert fix["schemaName"] == "foxglove.LocationFix" and fix["encoding"] == "json"
    assert json.loads(fix["schema"])["properties"]["latitude"]  # the catalogue's schema
    assert seen.channels["/tf"]["schemaName"] == "foxglove.FrameTransforms"
    assert "/not/in/catalogue" not in seen.channels
    t_ns, data = seen.messages["/gps/fix"][0]
    assert data == FIX and t_ns > 1_700_000_000 * 10**9  # stamped with measurement time
    tf = seen.messages["/tf"][0][1]["transforms"][0]
    assert tf["child_frame_id"] == "car" and tf["rotation"]["w"] == 1.0
    assert sink.status()["unknown_topics"] == ["/not/in/catalogue"]
    assert bus.stats()["foxglove"]["dropped"] == 0


def test_frame_transform_splits_the_time():
    tf = frame_transform(1_500_000_000_123, {"w": 0.5, "x": 0.5, "y": 0.5, "z": 0.5})
    assert tf["transforms"][0]["timestamp"] == {"sec": 1500, "nsec": 123}


def test_the_packaged_layout_is_the_one_the_code_builds():
    assert LAYOUT.read_text() == layout_json()
    layout = json.loads(layout_json())
    panels = json.dumps(layout)
    for needle in ('"panelType": "Map"', "/gps/fix", "/power/bus.power_w", "/twin/state.soc",
                   "/gateway/health"):
        assert needle in panels, needle
