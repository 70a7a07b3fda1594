"""The NMEA codec and driver: the gpsd and pynmea2 logs, encoder round trips, fuzzing."""

from __future__ import annotations

import datetime as dt
import json
import math
import re
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers import nmea
from drivers.nmea import (
    NmeaCodec,
    NmeaDecoder,
    NmeaDriver,
    NmeaFramer,
    decode_capture,
    encode_sentence,
    format_coordinate,
    format_date,
    format_time,
)
from gateway.core.clock import Clock
from gateway.core.record import Record
from gateway.core.topics import lookup

NMEA_DIR = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "nmea"
GPSD_LOGS = ("gr8013-w", "bu353s4", "mtk-3301", "nmea-fuzzy-cases", "neo-m8n", "beidou-bd")
EXAMPLE_LOG = "pynmea2_examples_data.log"
_VALID_LINE = re.compile(r"\$([^*]*)\*([0-9A-Fa-f]{2})")


# -- helpers -----------------------------------------------------------------------------

def _data_dir() -> Path:
    if not NMEA_DIR.is_dir():
        pytest.skip(f"real NMEA captures not available: {NMEA_DIR.resolve()} is absent")
    return NMEA_DIR


def _log(name: str) -> bytes:
    return (_data_dir() / name).read_bytes()


def _sentence_lines(data: bytes) -> list[bytes]:
    return [ln.strip() for ln in data.splitlines() if ln.strip().startswith(b"$")]


def _chk(name: str) -> list[tuple[str, list[dict[str, Any]]]]:
    """The .chk as (echoed sentence, the JSON reports gpsd made right after it)."""
    out: list[tuple[str, list[dict[str, Any]]]] = []
    for line in (_data_dir() / f"{name}.log.chk").read_text().splitlines():
        line = line.strip()
        if line.startswith("{"):
            if out:
                out[-1][1].append(json.loads(line))
        elif line.startswith("$"):
            out.append((line, []))
    return out


def _by_topic(records: list[Record], topic: str) -> list[Record]:
    return [r for r in records if r.topic == topic]


def _decode_one(line: str, *, strict: bool = False) -> list[Record]:
    return decode_capture(line.encode(), strict=strict)[0]


def _checksum_ok(line: bytes) -> bool:
    """Independent of the codec: does the line carry a matching ``*hh``?"""
    try:
        text = line.decode("ascii").strip()
    except UnicodeDecodeError:
        return False
    m = _VALID_LINE.fullmatch(text)
    if m is None:
        return False
    value = 0
    for ch in m.group(1):
        value ^= ord(ch)
    return value == int(m.group(2), 16)


def _positions(records: list[Record]) -> list[tuple[float, float]]:
    return [(r.data["latitude"], r.data["longitude"]) for r in _by_topic(records, "/gps/fix")]


def _json(records: list[Record]) -> list[str]:
    return [r.to_json() for r in records]


# -- the gpsd regression logs ------------------------------------------------------------

@pytest.mark.parametrize("name", GPSD_LOGS)
def test_every_sentence_of_the_gpsd_logs_parses(name: str) -> None:
    data = _log(f"{name}.log")
    n_sentences = len(_sentence_lines(data))
    records, stats = decode_capture(data)
    expected_errors = {"no_checksum": 3} if name == "mtk-3301" else {}
    assert stats["errors"] == expected_errors
    assert stats["frames"] == n_sentences
    assert set(stats) >= {"frames", "errors", "skipped_bytes"}
    assert records
    for r in records:  # every record fits the catalogue
        assert lookup(r.topic).missing_fields(r.data) == []
    strict = NmeaCodec(strict=True)
    frames = strict.feed(data) + strict.flush()
    assert dict(strict.errors) == expected_errors
    assert len(frames) == n_sentences - expected_errors.get("no_checksum", 0)
    if name == "mtk-3301":  # the three checksum-less $POLYN lines are the ones refused
        assert all(not f.line.startswith("$POLYN") for f in frames)


@pytest.mark.parametrize("name", GPSD_LOGS)
def test_fix_positions_match_gpsd_tpv(name: str) -> None:
    worst = 0.0
    checked = 0
    for line, reports in _chk(name):
        if not reports or reports[0]["class"] != "TPV" or "lat" not in reports[0]:
            continue
        kind = line[3:6]
        fields = line.split(",")
        valid = ((kind == "GGA" and fields[6] not in ("", "0"))
                 or (kind == "RMC" and fields[2] == "A")
                 or (kind == "GLL" and fields[6] == "A"))
        if not valid:
            continue
        tpv = reports[0]
        fixes = _by_topic(_decode_one(line), "/gps/fix")
        assert len(fixes) == 1, line
        fix = fixes[0].data
        d = max(abs(fix["latitude"] - tpv["lat"]), abs(fix["longitude"] - tpv["lon"]))
        assert d <= 1e-7, (line, tpv)
        worst = max(worst, d)
        checked += 1
    assert checked > 0
    assert worst <= 1e-9  # TPV is rounded to 9 decimals; the gpsd logs differ by ≤ 5e-10


@pytest.mark.parametrize("name", GPSD_LOGS)
def test_rmc_speed_and_time_match_gpsd_tpv(name: str) -> None:
    checked = 0
    for line, reports in _chk(name):
        if line[3:6] != "RMC" or line.split(",")[2] != "A" or not reports:
            continue
        tpv = reports[0]
        if tpv["class"] != "TPV":
            continue
        records = _decode_one(line)
        if "speed" in tpv:
            (vel,) = _by_topic(records, "/gps/velocity")
            assert abs(vel.data["speed_m_s"] - tpv["speed"]) <= 0.0005 + 1e-9, (line, tpv)
        if "time" in tpv:
            (tim,) = _by_topic(records, "/gps/time")
            assert tim.data == {"utc": tpv["time"], "source": "nmea"}
            (fix,) = _by_topic(records, "/gps/fix")
            stamp = fix.data["timestamp"]["sec"] * 10**9 + fix.data["timestamp"]["nsec"]
            assert fix.t_ns == stamp  # captures: t_ns is the GPS time once the date is known
        checked += 1
    if name != "neo-m8n":  # its RMCs are never directly followed by a TPV
        assert checked > 0


@pytest.mark.parametrize("name", GPSD_LOGS)
def test_gsa_dops_match_gpsd_sky(name: str) -> None:
    checked = 0
    for line, reports in _chk(name):
        if line[3:6] != "GSA":
            continue
        sky = next((r for r in reports if r["class"] == "SKY" and "pdop" in r), None)
        if sky is None:
            continue
        (status,) = _by_topic(_decode_one(line), "/gps/status")
        for key in ("pdop", "hdop", "vdop"):
            assert status.data[key] == sky[key], (line, sky)
        checked += 1
    if name in ("gr8013-w", "bu353s4", "neo-m8n"):
        assert checked > 0


def test_hemisphere_signs() -> None:
    south = _positions(decode_capture(_log("bu353s4.log"))[0])
    assert south and all(lat < 0 < lon for lat, lon in south)
    for name in ("nmea-fuzzy-cases.log", "neo-m8n.log"):
        west = _positions(decode_capture(_log(name))[0])
        assert west and all(lon < 0 < lat for lat, lon in west)


def test_mtk_cold_start_gives_no_placeholder_fix() -> None:
    data = _log("mtk-3301.log")
    records, _ = decode_capture(data)
    positions = _positions(records)
    assert positions and all(abs(lat - 52.216) < 0.01 and abs(lon - 6.885) < 0.01
                             for lat, lon in positions)
    assert all(lat != 90.0 for lat, _ in positions)
    assert all(not t.data["utc"].startswith("1980") for t in _by_topic(records, "/gps/time"))
    void = [ln.decode() for ln in _sentence_lines(data)
            if ln[3:6] == b"RMC" and ln.split(b",")[2] == b"V"]
    assert len(void) == 7
    for line in void:
        assert _by_topic(_decode_one(line), "/gps/fix") == []
        assert _by_topic(_decode_one(line), "/gps/time") == []
    placeholder = next(ln.decode() for ln in _sentence_lines(data) if b"8960.000000" in ln)
    assert _by_topic(_decode_one(placeholder), "/gps/fix") == []


def test_beidou_void_rmc_with_a_plausible_date_sets_no_time() -> None:
    data = _log("beidou-bd.log")
    void = [ln.decode() for ln in _sentence_lines(data)
            if ln[3:6] == b"RMC" and ln.split(b",")[2] == b"V"]
    assert len(void) == 5
    for line in void:
        assert _decode_one(line) == []
    records, _ = decode_capture(data)
    first = _by_topic(records, "/gps/fix")[0].data
    assert (first["latitude"], first["longitude"]) == pytest.approx((31.24795, 121.587438333),
                                                                   abs=1e-9)


def test_one_fix_per_epoch_with_gga_altitude_and_dops() -> None:
    records, stats = decode_capture(_log("gr8013-w.log"))
    fixes = _by_topic(records, "/gps/fix")
    assert len(fixes) == stats["sentence_types"]["RMC"] == 3
    first = fixes[0].data
    assert first["altitude"] == 62.6  # from the GGA of the epoch
    assert first["position_covariance_type"] == nmea.COVARIANCE_APPROXIMATED
    assert first["position_covariance"][0] == pytest.approx((0.93 * 2.5) ** 2)
    assert first["position_covariance"][8] == pytest.approx((1.29 * 2.5) ** 2)
    (status, *_) = _by_topic(records, "/gps/status")
    assert status.data == {"satellites": 12, "pdop": 1.59, "hdop": 0.93, "vdop": 1.29,
                           "fix_quality": 1}
    vel = _by_topic(records, "/gps/velocity")[0].data
    assert vel["course_deg"] is None  # empty in both RMC and VTG
    assert vel["speed_m_s"] == pytest.approx(0.031 * nmea.KNOT_M_S)
    assert [t.data["utc"] for t in _by_topic(records, "/gps/time")] == [
        "2015-06-19T18:11:41.000Z", "2015-06-19T18:11:42.000Z", "2015-06-19T18:11:43.000Z"]


def test_capture_t_ns_is_null_until_a_date_is_known() -> None:
    records, _ = decode_capture(_log("neo-m8n.log"))
    first = _by_topic(records, "/gps/fix")[0]  # a lone GLL before the first RMC
    assert first.t_ns is None and first.data["timestamp"] == {"sec": 0, "nsec": 0}
    assert first.data["altitude"] == 0.0
    assert first.data["position_covariance_type"] == nmea.COVARIANCE_UNKNOWN
    assert all(r.t_ns is not None for r in records[1:])
    assert json.loads(first.to_json())["t_ns"] is None


@pytest.mark.parametrize("name", GPSD_LOGS)
def test_line_endings_do_not_matter(name: str) -> None:
    data = _log(f"{name}.log")
    lines = data.splitlines()
    reference = _json(decode_capture(data)[0])
    for eol in (b"\n", b"\r\n", b"\r"):
        assert _json(decode_capture(eol.join(lines) + eol)[0]) == reference


def test_pynmea2_example_log() -> None:
    data = _log(EXAMPLE_LOG)
    assert not data.endswith(b"\n")
    records, stats = decode_capture(data)
    (fix,) = _by_topic(records, "/gps/fix")
    assert fix.data["latitude"] == pytest.approx(-19.484083333, abs=1e-9)
    assert fix.data["longitude"] == pytest.approx(24.1751, abs=1e-9)
    assert stats["errors"] == {"parse": 1}  # foobar
    assert stats["frames"] == 4
    assert stats["sentence_types"] == {"GGA": 1, "RTE": 1, "R00": 1, "MWV": 1}
    assert stats["skipped_bytes"] == len(b"foobar")
    codec = NmeaCodec(strict=False)
    frames = codec.feed(data)
    assert [f.sentence_type for f in frames] == ["GGA", "RTE", "R00"]  # MWV has no newline
    (mwv,) = codec.flush()
    assert float(mwv.msg.wind_angle) == 271.0 and mwv.msg.reference == "R"


# -- framer and codec units --------------------------------------------------------------

def test_framer_line_endings_and_flush() -> None:
    f = NmeaFramer()
    assert f.feed(b"a\r\nb\nc\rd") == ["a", "b", "c"]
    assert f.feed(b"\r") == ["d"]
    assert f.feed(b"\ne\r\n\r\n  \n") == ["e"]  # the LF after the split CR is no blank line
    assert f.blank_lines == 2
    assert f.feed(b"tail") == [] and f.flush() == ["tail"] and f.flush() == []
    assert f.lines == 6


def test_framer_bounds_a_line_without_newline() -> None:
    f = NmeaFramer(max_line_bytes=1024)
    assert f.feed(b"$" + b"x" * 1500) == []
    assert f.errors == {"overlong": 1}
    assert f.feed(b"y" * 100 + b"\n$ok\n") == ["$ok"]  # the rest of the long line is dropped
    assert f.skipped_bytes == 1601
    assert f.feed(b"z" * 1025 + b"\n") == [] and f.errors == {"overlong": 2}
    assert f.feed(b"w" * 1024 + b"\n") == ["w" * 1024]


def test_framer_decodes_non_ascii_as_replacement() -> None:
    f = NmeaFramer()
    assert f.feed(b"$GP\xffGGA\n") == ["$GP\ufffdGGA"]


def test_codec_checksums_strict_and_lenient() -> None:
    good = b"$GPGGA,184353.07,1929.045,S,02410.506,E,1,04,2.6,100.00,M,-33.9,M,,0000*6D\r\n"
    bad = good.replace(b"*6D", b"*6E")
    bare = b"$POLYN,TIME,RESTART_OCCURRED\r\n"
    strict = NmeaCodec(strict=True)
    assert [f.sentence_type for f in strict.feed(good + bad + bare)] == ["GGA"]
    assert strict.errors == {"checksum": 1, "no_checksum": 1}
    lenient = NmeaCodec(strict=False)
    frames = lenient.feed(good + bad + bare)
    assert [f.sentence_type for f in frames] == ["GGA", "POLY"]
    assert [f.has_checksum for f in frames] == [True, False]
    assert lenient.errors == {"checksum": 1, "no_checksum": 1}


def test_codec_counts_each_bad_line_and_keeps_the_rest() -> None:
    gga = "$GPGGA,184353.07,1929.045,S,02410.506,E,1,04,2.6,100.00,M,-33.9,M,,0000*6D"
    r00 = "$GPR00,A,B,C*29"
    junk = "\x01\x02" + r00  # binary bytes before '$'
    text = "\n".join([gga, "foobar", r00, "", "# a comment", "$GPXYZ,1,2*4F", junk, r00, ""])
    codec = NmeaCodec()
    frames = codec.feed(text.encode())
    assert [f.sentence_type for f in frames] == ["GGA", "R00", "R00"]
    assert codec.errors == {"parse": 2, "unknown_type": 1}
    assert codec.skipped_lines == 2  # the blank line and the comment are not errors
    assert codec.sentence_types == {"GGA": 1, "R00": 2}


def test_every_talker_maps_to_the_same_records() -> None:
    body = ["123519.00", "4807.03800", "N", "01131.00000", "E", "1", "08", "0.9", "545.4", "M",
            "46.9", "M", "", ""]
    for talker in ("GP", "GN", "GL", "BD", "GB", "GA"):
        records, stats = decode_capture(encode_sentence(talker, "GGA", body), strict=True)
        assert stats["talkers"] == {talker: 1} and stats["errors"] == {}
        assert _positions(records) == [pytest.approx((48.1173, 11.516666667), abs=1e-9)]


# -- mapping units -----------------------------------------------------------------------

def _rmc(time: str = "120000.00", status: str = "A", speed: str = "10.000",
         course: str = "45.00", date: str = "010120", lat: str = "4807.03800") -> bytes:
    return encode_sentence("GN", "RMC", [time, status, lat, "N", "01131.00000", "E", speed,
                                         course, date, "", "", "A" if status == "A" else "N"])


def _gga(time: str = "120000.00", quality: str = "1", lat: str = "4807.03800",
         hdop: str = "1.0", altitude: str = "100.0", sats: str = "08") -> bytes:
    return encode_sentence("GN", "GGA", [time, lat, "N" if lat else "", "01131.00000", "E",
                                         quality, sats, hdop, altitude, "M", "0.0", "M", "", ""])


def test_garbled_number_counts_an_error_and_becomes_null() -> None:
    records, stats = decode_capture(_rmc(speed="0.1x7"), strict=True)
    (vel,) = _by_topic(records, "/gps/velocity")
    assert vel.data == {"speed_m_s": None, "course_deg": 45.0}
    assert stats["errors"] == {"field": 1}
    records, stats = decode_capture(_gga(sats="1x", hdop=""), strict=True)
    (status,) = _by_topic(records, "/gps/status")
    assert status.data["satellites"] is None and status.data["hdop"] is None
    assert stats["errors"] == {"field": 1}


def test_empty_fields_are_null_never_zero() -> None:
    records, _ = decode_capture(_rmc(speed="", course=""), strict=True)
    assert _by_topic(records, "/gps/velocity")[0].data == {"speed_m_s": None, "course_deg": None}
    records, stats = decode_capture(_gga(lat=""), strict=True)  # valid flag, no position
    assert _by_topic(records, "/gps/fix") == []  # not null island
    assert stats["errors"] == {"field": 1}
    records, _ = decode_capture(_gga(altitude=""), strict=True)
    fix = _by_topic(records, "/gps/fix")[0].data
    assert fix["altitude"] == 0.0
    assert fix["position_covariance_type"] == nmea.COVARIANCE_UNKNOWN
    assert fix["position_covariance"] == [0.0] * 9


def test_gga_quality_zero_and_void_status_give_no_fix() -> None:
    no_fix = (_gga(quality="0") + _rmc(status="V")
              + encode_sentence("GN", "GLL", ["4807.03800", "N", "01131.00000", "E",
                                              "120000.00", "V", "N"]))
    records, _ = decode_capture(no_fix, strict=True)
    assert [r.topic for r in records] == ["/gps/status"]
    assert records[0].data["fix_quality"] == 0


def test_covariance_from_hdop_and_vdop() -> None:
    gsa = encode_sentence("GN", "GSA", ["A", "3", "01", "02", "03", "04", *[""] * 8,
                                        "2.0", "1.2", "1.6"])
    records, _ = decode_capture(_gga(hdop="1.2") + gsa, strict=True)
    fix = _by_topic(records, "/gps/fix")[0].data
    cov = fix["position_covariance"]
    assert cov[0] == cov[4] == pytest.approx((1.2 * 2.5) ** 2)
    assert cov[8] == pytest.approx((1.6 * 2.5) ** 2)
    decoder = NmeaDecoder(uere_m=5.0)
    out = decoder.feed(_gga(hdop="1.2")) + decoder.flush()
    cov = _by_topic(out, "/gps/fix")[0].data["position_covariance"]
    assert cov[0] == pytest.approx((1.2 * 5.0) ** 2)
    assert cov[8] == pytest.approx((2 * 1.2 * 5.0) ** 2)  # no VDOP: twice the HDOP


def test_gga_after_midnight_takes_the_next_date() -> None:
    data = _gga("235959.80") + _rmc("235959.80", date="311219") + _gga("000000.00")
    records, _ = decode_capture(data, strict=True)
    fixes = _by_topic(records, "/gps/fix")
    new_year = int(dt.datetime(2020, 1, 1, tzinfo=dt.UTC).timestamp()) * 10**9
    assert [f.t_ns for f in fixes] == [new_year - 200_000_000, new_year]


def test_implausible_date_and_leap_second_give_no_time() -> None:
    records, stats = decode_capture(_rmc(date="050180"), strict=True)  # status A, 1980
    assert _by_topic(records, "/gps/time") == [] and _by_topic(records, "/gps/fix")
    assert records[0].t_ns is None
    records, stats = decode_capture(_gga("235960.00"), strict=True)
    assert stats["errors"] == {} and _by_topic(records, "/gps/fix")


def test_late_sentence_after_a_pause_never_duplicates_the_fix() -> None:
    decoder = NmeaDecoder()
    first = decoder.feed(_rmc(), 1) + decoder.end_epoch()
    late = decoder.feed(_gga(), 2) + decoder.end_epoch()
    assert [r.topic for r in first] == ["/gps/fix", "/gps/velocity", "/gps/time"]
    assert [r.topic for r in late] == ["/gps/status"]  # the fix was already published


def test_sentences_of_one_epoch_that_disagree_give_no_fix() -> None:
    # Two flips of the same bit pass the XOR checksum; the epoch's other sentence shows it.
    records, stats = decode_capture(_gga(lat="4807.03800") + _rmc(lat="4806.03800"),
                                    strict=True)
    assert _by_topic(records, "/gps/fix") == []
    assert stats["errors"] == {"inconsistent": 1}
    coarse = encode_sentence("GN", "RMC", ["120000.00", "A", "4807.0380", "N", "01131.0000", "E",
                                           "1.0", "", "010120", "", "", "A"])
    records, stats = decode_capture(_gga(lat="4807.03804") + coarse, strict=True)
    assert len(_by_topic(records, "/gps/fix")) == 1  # same position, fewer decimals
    assert stats["errors"] == {}


def test_repeated_sentence_without_time_starts_a_new_epoch() -> None:
    decoder = NmeaDecoder()
    out = decoder.feed(_gga(time="") * 3) + decoder.flush()
    assert len(_by_topic(out, "/gps/fix")) == 3


# -- encoder round trip ------------------------------------------------------------------

_UTC_MIN = int(dt.datetime(2000, 1, 1, tzinfo=dt.UTC).timestamp()) * 10**9
_UTC_MAX = int(dt.datetime(2068, 12, 31, tzinfo=dt.UTC).timestamp()) * 10**9


@settings(max_examples=300, deadline=None)
@given(
    lat=st.floats(-90, 90, allow_nan=False),
    lon=st.floats(-180, 180, allow_nan=False),
    speed=st.floats(0, 150, allow_nan=False),
    course=st.floats(0, 359.99, allow_nan=False),
    utc=st.integers(_UTC_MIN, _UTC_MAX),
    talker=st.sampled_from(["GP", "GN", "GL", "BD", "GB", "GA"]),
)
def test_encoded_sentences_decode_to_their_values(lat: float, lon: float, speed: float,
                                                  course: float, utc: int, talker: str) -> None:
    lat_s, ns = format_coordinate(lat, latitude=True)
    lon_s, ew = format_coordinate(lon, latitude=False)
    time_s, date_s = format_time(utc), format_date(utc)
    knots = f"{speed / nmea.KNOT_M_S:.3f}"
    data = (encode_sentence(talker, "RMC", [time_s, "A", lat_s, ns, lon_s, ew, knots,
                                            f"{course:.2f}", date_s, "", "", "A"])
            + encode_sentence(talker, "GGA", [time_s, lat_s, ns, lon_s, ew, "1", "09", "0.9",
                                              "12.5", "M", "0.0", "M", "", ""]))
    records, stats = decode_capture(data, strict=True)
    assert stats["errors"] == {}
    (fix,) = _by_topic(records, "/gps/fix")
    assert abs(fix.data["latitude"] - lat) <= 1e-7
    assert abs(fix.data["longitude"] - lon) <= 1e-7
    rounded = (utc + 5_000_000) // 10_000_000 * 10_000_000
    assert fix.t_ns == rounded
    assert fix.data["timestamp"] == {"sec": rounded // 10**9, "nsec": rounded % 10**9}
    (vel,) = _by_topic(records, "/gps/velocity")
    assert abs(vel.data["speed_m_s"] - speed) <= 0.0005 * nmea.KNOT_M_S + 1e-9
    assert abs(vel.data["course_deg"] - course) <= 0.005 + 1e-9
    (tim,) = _by_topic(records, "/gps/time")
    assert tim.data["utc"] == nmea.iso_utc(rounded)


def test_coordinate_rounding_carries_into_the_degree() -> None:
    assert format_coordinate(89.99999999999, latitude=True) == ("9000.00000", "N")
    assert format_coordinate(-0.0000001, latitude=False) == ("00000.00001", "W")
    assert format_coordinate(12.5, latitude=False, decimals=4) == ("01230.0000", "E")


def test_encoder_refuses_fields_that_break_framing() -> None:
    for bad in ("a,b", "a*b", "x\r\n", "$", "é"):
        with pytest.raises(ValueError):
            encode_sentence("GP", "GGA", [bad])
    with pytest.raises(ValueError):
        encode_sentence("G", "GGA", [])


# -- fuzzing -----------------------------------------------------------------------------

def _all_real_lines() -> list[bytes]:
    lines: list[bytes] = []
    for name in GPSD_LOGS:
        lines += _sentence_lines(_log(f"{name}.log"))
    return lines


def _feed_chunked(decoder: NmeaDecoder, data: bytes, cuts: list[int]) -> list[Record]:
    out: list[Record] = []
    prev = 0
    for cut in [*sorted({c % (len(data) + 1) for c in cuts}), len(data)]:
        out += decoder.feed(data[prev:cut])
        prev = cut
    return out + decoder.flush()


_FUZZ = settings(max_examples=200, deadline=None,
                 suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@_FUZZ
@given(data=st.binary(max_size=3000), cuts=st.lists(st.integers(0, 3000), max_size=40),
       strict=st.booleans())
def test_random_bytes_never_raise(data: bytes, cuts: list[int], strict: bool) -> None:
    decoder = NmeaDecoder(strict=strict)
    records = _feed_chunked(decoder, data, cuts)
    stats = decoder.stats()
    assert stats["records"] == len(records)  # every record it made was handed out, once
    assert stats["frames"] <= stats["lines"]  # a frame is a whole line
    assert stats["skipped_bytes"] <= len(data)
    for r in records:
        assert lookup(r.topic).missing_fields(r.data) == []


@_FUZZ
@given(st.data())
def test_truncated_real_lines_never_give_records(data: st.DataObject) -> None:
    lines = _all_real_lines()
    line = data.draw(st.sampled_from(lines))
    cut = data.draw(st.integers(0, len(line) - 1))
    decoder = NmeaDecoder(strict=True)
    records = decoder.feed(line[:cut] + b"\r\n") + decoder.flush()
    assert records == []
    assert cut == 0 or sum(decoder.stats()["errors"].values()) == 1


@_FUZZ
@given(st.data())
def test_bit_flips_never_give_records_from_a_bad_line(data: st.DataObject) -> None:
    lines = _all_real_lines()
    line = bytearray(data.draw(st.sampled_from(lines)))
    pos = data.draw(st.integers(0, len(line) - 1))
    line[pos] ^= 1 << data.draw(st.integers(0, 7))
    decoder = NmeaDecoder(strict=True)
    records = decoder.feed(bytes(line) + b"\r\n") + decoder.flush()
    if not _checksum_ok(bytes(line)):
        assert records == []
        assert sum(decoder.stats()["errors"].values()) >= 1


@_FUZZ
@given(name=st.sampled_from(GPSD_LOGS), st_data=st.data())
def test_corrupted_log_only_yields_positions_from_intact_lines(name: str,
                                                               st_data: st.DataObject) -> None:
    clean = _log(f"{name}.log")
    truth = set()
    for line in _sentence_lines(clean):
        truth.update(_positions(_decode_one(line.decode())))
    corrupt = bytearray(clean)
    flips = st_data.draw(st.lists(st.tuples(st.integers(0, len(clean) - 1), st.integers(0, 7)),
                                  min_size=1, max_size=30))
    for pos, bit in flips:
        corrupt[pos] ^= 1 << bit
    # A corruption that leaves a line's XOR checksum right (two flips of one bit in one
    # line) cannot be told from data by anyone: such a line counts as intact.
    for line in _sentence_lines(bytes(corrupt)):
        if _checksum_ok(line):
            truth.update(_positions(_decode_one(line.decode("ascii"))))
    cuts = st_data.draw(st.lists(st.integers(0, len(clean)), max_size=30))
    decoder = NmeaDecoder(strict=True)
    records = _feed_chunked(decoder, bytes(corrupt), cuts)
    assert set(_positions(records)) <= truth


# -- chunking ----------------------------------------------------------------------------

@pytest.mark.parametrize("name", [*GPSD_LOGS, "pynmea2_examples_data"])
def test_byte_at_a_time_equals_one_chunk(name: str) -> None:
    data = _log(f"{name}.log")
    whole, stats = decode_capture(data)
    decoder = NmeaDecoder(strict=False)
    out: list[Record] = []
    for i in range(len(data)):
        out += decoder.feed(data[i : i + 1])
    out += decoder.flush()
    assert _json(out) == _json(whole)
    assert decoder.stats() == stats


@settings(max_examples=50, deadline=None)
@given(name=st.sampled_from(GPSD_LOGS), cuts=st.lists(st.integers(0, 20_000), max_size=200))
def test_random_chunks_equal_one_chunk(name: str, cuts: list[int]) -> None:
    data = _log(f"{name}.log")
    whole, stats = decode_capture(data)
    decoder = NmeaDecoder(strict=False)
    assert _json(_feed_chunked(decoder, data, cuts)) == _json(whole)
    assert decoder.stats() == stats


# -- the driver, without a port ----------------------------------------------------------

def test_driver_stamps_on_arrival_and_counts() -> None:
    published: list[Record] = []
    refs: list[tuple[int, int]] = []
    drv = NmeaDriver("loop://", 9600, published.append, Clock(),
                     time_reference=lambda utc, arrival: refs.append((utc, arrival)))
    assert drv.name == "nmea" and nmea.DEFAULT_BAUD == 9600
    data = _log("mtk-3301.log")
    half = len(data) // 2
    drv.on_bytes(data[:half], 1_000)
    drv.on_bytes(data[half:] + b"$GPGGA,garbage*00\r\n", 2_000)
    drv.on_idle(3_000)
    assert published
    assert all(r.t_ns == r.recv_ns and r.t_ns in (1_000, 2_000) for r in published)
    fix = _by_topic(published, "/gps/fix")[0]
    assert fix.data["timestamp"]["sec"] > 1_200_000_000  # GPS time stays in the payload
    snap = drv.health()
    assert snap["errors_by_kind"] == {"no_checksum": 3, "checksum": 1}
    assert snap["frames"] == 56 and snap["records"] == len(published)
    assert snap["skipped_bytes"] > 0
    valid_rmc = [ln for ln in _sentence_lines(data)
                 if ln[3:6] == b"RMC" and ln.split(b",")[2] == b"A"]
    assert len(refs) == len(valid_rmc) == 4
    assert all(arrival in (1_000, 2_000) for _, arrival in refs)
    assert all(math.isclose(utc / 1e9, 1_219_500_000, abs_tol=1e6) for utc, _ in refs)


def test_driver_drops_a_torn_line_on_close() -> None:
    published: list[Record] = []
    drv = NmeaDriver("loop://", 9600, published.append, Clock())
    drv.on_bytes(_rmc()[:30], 1)
    drv.on_close(2)
    drv.on_open()
    drv.on_bytes(_rmc()[30:], 3)  # the tail alone is no sentence
    drv.on_idle(4)
    assert published == []
    assert Counter(drv.health()["errors_by_kind"]) == Counter({"parse": 1})


def test_driver_survives_a_failing_subscriber() -> None:
    def publish(record: Record) -> None:
        raise RuntimeError("subscriber broke")

    drv = NmeaDriver("loop://", 9600, publish, Clock())
    drv.on_bytes(_rmc(), 1)
    drv.on_idle(2)
    assert drv.health()["errors_by_kind"]["publish"] == 3
