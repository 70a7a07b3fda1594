"""`sungate log export|recover|verify|raw` on files the sink wrote."""

from __future__ import annotations

import base64
import csv
from pathlib import Path

from gateway.cli.app import main
from gateway.core.record import Record
from gateway.mcaplog.repair import is_sealed
from gateway.mcaplog.sink import McapSink
from tests.fake_time import FakeTime


def _session(tmp: Path, *, finish: bool = True) -> Path:
    ft = FakeTime()
    clock = ft.clock()
    sink = McapSink(tmp, "car1", "s1", clock=clock)
    sink.start()
    for i in range(200):
        ft.advance(0.05)
        t = clock.now_ns()
        sink.handle(Record("/imu/accel", t - 5, {"x_m_s2": i, "y_m_s2": 0.5, "z_m_s2": 9.8}, t))
        sink.handle(Record("/gps/fix", t, {
            "timestamp": {"sec": t // 10**9, "nsec": t % 10**9}, "frame_id": "gps",
            "latitude": 45.0 + i * 1e-6, "longitude": 126.0, "altitude": 150.0,
            "position_covariance": [0.0] * 9, "position_covariance_type": 0}, t))
        sink.handle(Record("/raw/wtgahrs1", t, {
            "data_b64": base64.b64encode(bytes([i % 256, 0x55])).decode(), "length": 2}, t))
        if i % 40 == 0:
            ft.advance(1.0)
            sink.tick()
    if finish:
        sink.stop()
    return sink.segments[0]


def test_export_writes_one_csv_per_topic(tmp_path, capsys):
    seg = _session(tmp_path / "d")
    out = tmp_path / "csv"
    assert main(["log", "export", str(seg), "-o", str(out), "--topic", "/imu/accel",
                 "--topic", "/gps/fix"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["gps_fix.csv", "imu_accel.csv"]
    rows = list(csv.DictReader((out / "imu_accel.csv").open()))
    assert len(rows) == 200 and rows[3]["x_m_s2"] == "3" and rows[3]["z_m_s2"] == "9.8"
    assert int(rows[0]["log_time_ns"]) - int(rows[0]["t_ns"]) == 5
    fix = list(csv.DictReader((out / "gps_fix.csv").open()))
    assert "timestamp.sec" in fix[0] and fix[0]["position_covariance"].startswith("[0.0")
    assert "200 rows (/imu/accel)" in capsys.readouterr().out


def test_recover_and_verify(tmp_path, capsys):
    seg = _session(tmp_path / "d", finish=False)
    assert main(["log", "verify", str(seg)]) == 1
    assert "torn" in capsys.readouterr().out
    assert main(["log", "recover", "--dry-run", str(seg)]) == 0
    assert not is_sealed(seg) and "would keep" in capsys.readouterr().out
    assert main(["log", "recover", str(seg)]) == 0
    assert is_sealed(seg) and "sealed: kept" in capsys.readouterr().out
    assert main(["log", "verify", str(seg)]) == 0
    assert "1 of 1 segments sound" in capsys.readouterr().out
    assert main(["log", "recover", str(seg)]) == 0
    assert "already sealed" in capsys.readouterr().out
    assert main(["log", "verify", str(tmp_path / "nope.mcap")]) == 2
    assert "nope.mcap" in capsys.readouterr().err


def test_raw_extracts_the_bytes_in_order(tmp_path, capsys):
    seg = _session(tmp_path / "d")
    out = tmp_path / "raw.bin"
    assert main(["log", "raw", str(seg), "--device", "wtgahrs1", "-o", str(out)]) == 0
    assert out.read_bytes() == b"".join(bytes([i % 256, 0x55]) for i in range(200))
    assert main(["log", "raw", str(seg), "--device", "nmea", "-o", str(out)]) == 2
    assert "no /raw/nmea messages" in capsys.readouterr().err
