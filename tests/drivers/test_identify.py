"""Recognising a device from its bytes: real captures, frames of the drivers' own
encoders, the read-only queries' answers, and random bytes (never an exception)."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import lawicel
from drivers.daq import stream_protocol as sp
from drivers.identify import DAQ_QUERY, QUERIES, Listener
from drivers.wtgahrs1 import encode_packet


def _verdict(data: bytes) -> str | None:
    listener = Listener()
    for i in range(0, len(data), 64):  # in pieces, as a port gives them
        listener.feed(data[i:i + 64])
    found = listener.verdict()
    return found.device if found else None


def test_real_captures_are_recognised(shared_data):
    wit = (shared_data / "witmotion" / "wtgahrs2_heyjdp_readme.bin").read_bytes()
    assert _verdict(wit) == "wtgahrs1"
    for name in ("bu353s4.log", "mtk-3301.log", "beidou-bd.log"):
        assert _verdict((shared_data / "nmea" / name).read_bytes()) == "nmea", name


def test_frames_of_the_drivers_own_encoders_are_recognised():
    wit = b"".join(encode_packet(t, [100, 200, 300, 400]) for t in (0x51, 0x52, 0x53) * 2)
    assert _verdict(wit) == "wtgahrs1"
    one_type = b"".join(encode_packet(0x51, [1, 2, 3, 4]) for _ in range(5))
    assert _verdict(one_type) is None  # one packet type is not enough, as for the driver
    assert _verdict(sp.encode_reply(f"{DAQ_QUERY[1:]}=01D3A5F2")) == "usb2000"
    assert _verdict(lawicel.version_reply(0x10, 0x13)) == "slcan"
    line = b"$GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*47\r\n"
    assert _verdict(line * 2) == "nmea" and _verdict(line) is None


def test_the_serial_number_is_read_from_the_daq_answer():
    listener = Listener()
    listener.feed(sp.encode_reply("DEV:MFGSER=01D3A5F2"))
    found = listener.verdict()
    assert found is not None and "01D3A5F2" in found.detail


def test_the_queries_are_the_slcan_then_the_daq_question():
    assert [device for device, _ in QUERIES] == ["slcan", "usb2000"]
    slcan_q, daq_q = (q for _, q in QUERIES)
    assert slcan_q.startswith(b"\r") and slcan_q.endswith(b"V\r")
    assert daq_q == b"\n?DEV:MFGSER\n\r"


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=2000))
def test_random_bytes_never_raise(data: bytes):
    listener = Listener()
    listener.feed(data)
    listener.verdict()
    assert listener.heard == len(data)
