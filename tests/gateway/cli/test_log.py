"""``sungate log info|cat``: output on sealed and torn files, filters, exit statuses."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from gateway.cli.log import configure_parser, format_utc, parse_time_ns
from gateway.core.clock import NS_PER_S, Clock
from gateway.core.record import Record
from gateway.mcaplog.reader import iter_messages, segment_info
from gateway.mcaplog.sink import McapSink
from tests.cli_run import run_subcommand
from tests.fake_time import UTC0, FakeTime


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    """Parse like ``sungate log ...`` and call the chosen func(args)."""
    return run_subcommand(configure_parser, "sungate log", capsys, *argv)


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two sealed segments of 10 s each: /imu/accel at 10 Hz, /gps/fix at 1 Hz."""
    data = tmp_path_factory.mktemp("data")
    ft = FakeTime()
    clock = Clock(monotonic_ns=ft.monotonic_ns, time_ns=ft.time_ns)
    sink = McapSink(data, "car1", "20261213T201500Z-ab12", clock=clock, fsync=False,
                    segment_max_s=10.0)
    sink.start()
    for i in range(200):
        ft.advance(0.1)
        now = clock.now_ns()
        sink.handle(Record("/imu/accel", now - 2_000_000,
                           {"x_m_s2": i, "y_m_s2": 0.0, "z_m_s2": 9.81}, recv_ns=now))
        if i % 10 == 0:
            sink.handle(Record("/gps/fix", now - 50_000_000,
                               {"latitude": 52.0, "longitude": 4.0, "altitude": i},
                               recv_ns=now))
        sink.tick()
    sink.stop()
    assert len(sink.segments) == 2
    return data / "car1" / "20261213T201500Z-ab12"


def lines(out: str) -> list[dict[str, Any]]:
    return [json.loads(line) for line in out.splitlines()]


# -- info -------------------------------------------------------------------------------------


def test_info_text_on_a_directory(capsys: pytest.CaptureFixture[str], session: Path) -> None:
    status, out, err = run(capsys, "info", str(session.parent.parent))
    assert status == 0 and err == ""
    assert out.index("seg-000001.mcap") < out.index("seg-000002.mcap")
    assert out.count("state:    sealed") == 2
    assert "2026-12-13T20:15:00.100000000Z" in out  # first log time, UTC
    assert "foxglove.LocationFix" in out and "/imu/accel" in out
    assert "vehicle:  car1" in out


def test_info_json(capsys: pytest.CaptureFixture[str], session: Path) -> None:
    status, out, _ = run(capsys, "info", "--json", str(session / "seg-000001.mcap"))
    assert status == 0
    doc = json.loads(out)
    (seg,) = doc["segments"]
    info = segment_info(session / "seg-000001.mcap")
    assert seg["sealed"] is True and seg["message_count"] == info.message_count
    assert seg["topics"]["/gps/fix"] == {"count": info.message_counts["/gps/fix"],
                                         "schema": "foxglove.LocationFix"}
    assert seg["first_log_time_utc"] == format_utc(info.first_log_time_ns)
    assert seg["metadata"]["sungate.segment"]["segment"] == "1"


def test_info_on_a_torn_file(capsys: pytest.CaptureFixture[str], session: Path,
                             tmp_path: Path) -> None:
    torn = tmp_path / "seg-000001.mcap"
    torn.write_bytes((session / "seg-000001.mcap").read_bytes()[:6000])
    status, out, err = run(capsys, "info", str(torn))
    assert status == 0
    assert "TORN at byte" in out
    assert str(torn) in err and "torn at byte" in err
    status, out, _ = run(capsys, "info", "--json", str(torn))
    (seg,) = json.loads(out)["segments"]
    assert seg["sealed"] is False and seg["torn_offset"] <= 6000 and seg["torn_reason"]


# -- cat --------------------------------------------------------------------------------------


def test_cat_prints_contract_records_by_file_then_log_time(
    capsys: pytest.CaptureFixture[str], session: Path
) -> None:
    status, out, err = run(capsys, "cat", str(session))
    assert status == 0 and err == ""
    records = lines(out)
    assert all(set(r) == {"topic", "t_ns", "data"} for r in records)
    assert len(records) == 220
    expected = [m for p in sorted(session.glob("seg-*.mcap"))
                for m in iter_messages(p, log_time_order=True)]
    assert [(r["topic"], r["t_ns"], r["data"]) for r in records] == [
        (m.topic, m.publish_time_ns, m.data) for m in expected
    ]
    gps = [r for r in records if r["topic"] == "/gps/fix"]
    assert gps[0]["t_ns"] == UTC0 + 100_000_000 - 50_000_000  # measurement time, not receipt


def test_cat_topic_filters(capsys: pytest.CaptureFixture[str], session: Path) -> None:
    _, out, _ = run(capsys, "cat", str(session), "--topic", "/gps/fix")
    assert {r["topic"] for r in lines(out)} == {"/gps/fix"} and len(lines(out)) == 20
    _, out, _ = run(capsys, "cat", str(session), "--topic", "/imu/")
    assert {r["topic"] for r in lines(out)} == {"/imu/accel"}
    _, out, _ = run(capsys, "cat", str(session), "--topic", "/imu")  # exact: no such topic
    assert out == ""
    _, out, _ = run(capsys, "cat", str(session), "--topic", "/imu/", "--topic", "/gps/fix")
    assert len(lines(out)) == 220


def test_cat_time_filters(capsys: pytest.CaptureFixture[str], session: Path) -> None:
    t5 = UTC0 + 5 * NS_PER_S - 2_000_000  # the measurement time of /imu/accel #49
    _, out, _ = run(capsys, "cat", str(session), "--topic", "/imu/accel",
                    "--since", str(t5), "--until", str(t5 + NS_PER_S))
    got = [r["data"]["x_m_s2"] for r in lines(out)]
    assert got == list(range(49, 59))  # since inclusive, until exclusive
    _, out2, _ = run(capsys, "cat", str(session), "--topic", "/imu/accel",
                     "--since", "2026-12-13T20:15:04.998Z",
                     "--until", "2026-12-13T21:15:05.998+01:00")
    assert lines(out2) == lines(out)


def test_cat_on_a_torn_file_prints_the_readable_part(
    capsys: pytest.CaptureFixture[str], session: Path, tmp_path: Path
) -> None:
    full = (session / "seg-000001.mcap").read_bytes()
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(full[: len(full) // 2])
    status, out, err = run(capsys, "cat", str(torn))
    assert status == 0
    n = len(lines(out))
    assert 0 < n < 110
    assert n == len(list(iter_messages(torn, on_tear=lambda t: None)))
    assert f"{torn}: torn at byte" in err and f"{n} messages printed" in err


# -- bad input --------------------------------------------------------------------------------


@pytest.mark.parametrize("command", ["info", "cat"])
def test_missing_path_exits_2_naming_it(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                        command: str) -> None:
    missing = tmp_path / "nowhere" / "seg-000009.mcap"
    status, out, err = run(capsys, command, str(missing))
    assert status == 2 and out == ""
    assert err.count("\n") == 1 and str(missing) in err


@pytest.mark.parametrize("command", ["info", "cat"])
def test_non_mcap_exits_2_with_offset(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                      command: str) -> None:
    bogus = tmp_path / "seg-000001.mcap"
    bogus.write_text("not an mcap file at all\n")
    status, _, err = run(capsys, command, str(bogus))
    assert status == 2
    assert err.strip() == f"sungate log {command}: {bogus}: not an MCAP file (bad magic at byte 0)"


def test_empty_directory_exits_2(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    status, _, err = run(capsys, "info", str(tmp_path))
    assert status == 2 and "no seg-*.mcap files" in err


def test_good_files_still_print_next_to_a_bad_one(
    capsys: pytest.CaptureFixture[str], session: Path, tmp_path: Path
) -> None:
    bogus = tmp_path / "bogus.mcap"
    bogus.write_bytes(b"\x00" * 100)
    status, out, err = run(capsys, "cat", str(bogus), str(session / "seg-000002.mcap"))
    assert status == 2 and len(lines(out)) > 0 and str(bogus) in err


def test_bad_time_is_a_usage_error(capsys: pytest.CaptureFixture[str], session: Path) -> None:
    with pytest.raises(SystemExit) as exc:
        run(capsys, "cat", str(session), "--since", "yesterday")
    assert exc.value.code == 2
    assert "yesterday" in capsys.readouterr().err


def test_help_texts(capsys: pytest.CaptureFixture[str]) -> None:
    for command, needle in (("info", "sealed"), ("cat", "publish_time")):
        with pytest.raises(SystemExit) as exc:
            run(capsys, command, "--help")
        assert exc.value.code == 0
        assert needle in capsys.readouterr().out


# -- time parsing -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("1797192900000000000", UTC0),
        ("2026-12-13T20:15:00Z", UTC0),
        ("2026-12-13T20:15:00", UTC0),  # naive = UTC
        ("2026-12-13T21:15:00+01:00", UTC0),
        ("2026-12-13T20:15:00.000000001Z", UTC0 + 1),  # nanoseconds kept
        ("2026-12-13T20:15:00.5Z", UTC0 + 500_000_000),
        ("2026-12-13", UTC0 - (20 * 3600 + 15 * 60) * NS_PER_S),
        ("1969-12-31T23:59:59Z", -NS_PER_S),
    ],
)
def test_parse_time_ns(text: str, expected: int) -> None:
    assert parse_time_ns(text) == expected


def test_format_utc_round_trips() -> None:
    for t in (UTC0, UTC0 + 1, UTC0 + 999_999_999, 0):
        assert parse_time_ns(format_utc(t)) == t
