"""``sungate report``: energy and distance from the records, plots embedded, bad input."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from gateway.cli.report import configure_parser, distance_m, energy_kwh
from gateway.core.clock import Clock
from gateway.core.record import Record
from gateway.mcaplog.sink import McapSink
from tests.cli_run import run_subcommand
from tests.fake_time import FakeTime


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    """Parse like ``sungate report ...`` and call the chosen func(args)."""
    return run_subcommand(configure_parser, "sungate report", capsys, *argv)


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Ten minutes at 10 m/s drawing 2 kW, the array giving 600 W, the twin 1 % high."""
    data = tmp_path_factory.mktemp("data")
    ft = FakeTime()
    clock = Clock(monotonic_ns=ft.monotonic_ns, time_ns=ft.time_ns)
    sink = McapSink(data, "car1", "20261213T201500Z-ab12", clock=clock, fsync=False)
    sink.start()
    for i in range(601):
        now = clock.now_ns()
        sink.handle(Record("/power/bus", now, {"voltage_v": 100.0, "current_a": 20.0,
                                               "power_w": 2000.0}))
        sink.handle(Record("/power/pv", now, {"current_a": 6.0, "power_w": 600.0}))
        sink.handle(Record("/gps/velocity", now, {"speed_m_s": 10.0, "course_deg": 0.0}))
        sink.handle(Record("/gps/fix", now, {"latitude": 45.75 + 1e-5 * math.sin(i / 20),
                                             "longitude": 126.63 + 1e-5 * math.cos(i / 20),
                                             "altitude": 150.0}))
        used = 2000.0 * i / 3.6e6
        sink.handle(Record("/twin/energy", now, {
            "measured_consumed_kwh": used, "twin_consumed_kwh": used * 1.01,
            "measured_solar_kwh": used * 0.3, "twin_solar_kwh": used * 0.3,
            "consumed_error_pct": 1.0, "solar_error_pct": 0.0}))
        ft.advance(1.0)
        sink.tick()
    sink.stop()
    return data / "car1"


def test_integrals_are_the_trapezoid_rule() -> None:
    assert energy_kwh([(0.0, 1000.0), (3600.0, 3000.0)]) == pytest.approx(2.0)
    assert distance_m([(0.0, 0.0), (10.0, 2.0), (20.0, 2.0)]) == pytest.approx(30.0)
    assert energy_kwh([]) == 0.0


def test_report_has_the_drive_energy_and_plots(capsys: pytest.CaptureFixture[str],
                                               drive: Path, tmp_path: Path) -> None:
    out = tmp_path / "report.html"
    status, text, err = run(capsys, str(drive), "-o", str(out))
    assert status == 0, err
    page = out.read_text()
    assert "0.3333" in page  # 2 kW for 600 s
    assert "0.1000" in page  # 600 W for 600 s
    assert "6.00 km" in page  # 10 m/s for 600 s
    assert "+1.00 %" in page  # the twin's own error, as logged
    assert page.count("data:image/png;base64,") >= 4  # speed, power, energy, track
    assert "/power/bus" in page and "wrote" in text


def test_bad_paths_are_exit_2(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    status, _, err = run(capsys, str(tmp_path / "nope"), "-o", str(tmp_path / "r.html"))
    assert status == 2 and "nope" in err
    empty = tmp_path / "empty"
    empty.mkdir()
    status, _, err = run(capsys, str(empty), "-o", str(tmp_path / "r.html"))
    assert status == 2 and "seg-" in err
    assert not (tmp_path / "r.html").exists()
