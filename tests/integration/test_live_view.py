"""The car live in Foxglove: `sungate run --mock --foxglove` and `sungate log play`,
as processes, watched by a WebSocket client."""

from __future__ import annotations

import re
import socket
import time

import pytest

from tests.foxglove_client import collect

pytestmark = pytest.mark.integration


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_a_mock_run_is_live_in_foxglove(procs, tmp_path):
    port = _free_port()
    run = procs.start("run", "--mock", "--data", str(tmp_path / "data"), "--duration", "20",
                      "--foxglove", f"127.0.0.1:{port}")
    seen = collect(f"ws://127.0.0.1:{port}", {"/gps/fix", "/power/bus", "/gateway/health"},
                   want=3, timeout_s=30)
    run.terminate()
    run.wait(30)
    assert run.returncode == 0
    for topic in ("/gps/fix", "/power/bus", "/gateway/health"):
        assert len(seen.messages.get(topic, [])) >= 3, (topic, sorted(seen.channels))
    assert seen.channels["/gps/fix"]["schemaName"] == "foxglove.LocationFix"
    lat = seen.messages["/gps/fix"][0][1]["latitude"]
    assert 45.7 < lat < 45.8  # the emulated track
    assert "/motor/state" in seen.channels and "/imu/quaternion" in seen.channels


def test_log_play_replays_a_drive_with_its_timing(procs, tmp_path):
    data = tmp_path / "data"
    res = procs.run("run", "--mock", "--data", str(data), "--duration", "6", "--speedup", "2",
                    timeout=90)
    assert res.returncode == 0, res.stderr
    play = procs.start("log", "play", str(data), "--foxglove", "127.0.0.1:0", "--speed", "4",
                       "--delay", "1.5")
    assert play.stdout is not None
    line = play.stdout.readline()
    url = re.match(r"(ws://127\.0\.0\.1:\d+)", line)
    assert url, line
    t0 = time.monotonic()
    seen = collect(url.group(1), {"/gps/fix"}, want=10, timeout_s=30)
    fixes = seen.messages["/gps/fix"]
    assert len(fixes) >= 10
    stamps = [t for t, _ in fixes]
    assert stamps == sorted(stamps)
    span_s = (stamps[9] - stamps[0]) / 1e9  # measurement time between the 1st and 10th
    assert span_s > 0.5  # 5 Hz fixes: ~1.8 s of drive, played at 4x
    assert time.monotonic() - t0 < 30
    play.wait(60)
    assert play.returncode == 0
