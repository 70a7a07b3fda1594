"""SlcanBus on a pty: bursts read in one go, frames carried to the driver, unplug seen."""

from __future__ import annotations

import contextlib
import copy
import itertools
import os
import pty
import threading
import time
import tty

import can
import pytest

from drivers import lawicel
from drivers.can_frame import CanFrame, FrameMessage, frame_message, from_message
from drivers.slcan_bus import SlcanBus


@pytest.fixture
def pty_pair():
    master, slave = pty.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    yield master, os.ttyname(slave)
    for fd in (master, slave):
        with contextlib.suppress(OSError):  # a test may have closed it already
            os.close(fd)


def test_a_burst_is_read_and_parsed_in_one_go(pty_pair):
    master, path = pty_pair
    bus = SlcanBus(path, bitrate=500_000, sleep_after_open=0)
    try:
        frames = [CanFrame(0x400 + i, bytes(range(i, i + 8))) for i in range(20)]
        frames.append(CanFrame(0x08850225, b"\x01\x02", extended=True))
        os.write(master, b"F04\r" + b"".join(lawicel.encode_frame(f) for f in frames))
        got = [bus.recv(1.0) for _ in frames]
        assert all(type(m) is FrameMessage for m in got)
        assert [from_message(m) for m in got] == frames
        assert got[-1].is_extended_id and got[-1].channel == path
        assert bus.last_status == 0x04
        assert bus.recv(0.01) is None
    finally:
        bus.shutdown()


def test_unplug_raises_can_operation_error(pty_pair):
    master, path = pty_pair
    bus = SlcanBus(path, bitrate=500_000, sleep_after_open=0)
    try:
        os.close(master)  # the adapter goes away: the slave reads EIO or end of file
        with pytest.raises(can.CanOperationError):
            bus.recv(1.0)
    finally:
        with contextlib.suppress(can.CanError):  # its "C" cannot reach a vanished adapter
            bus.shutdown()


def test_frame_message_carries_its_frame_and_copies_are_plain():
    frame = CanFrame(0x402, bytes.fromhex("28E35A4100000000"))
    msg = frame_message(frame, timestamp=12.5, channel="can0")
    assert from_message(msg) is frame
    assert (msg.arbitration_id, bytes(msg.data), msg.timestamp, msg.channel) == (
        0x402, frame.data, 12.5, "can0")
    plain = copy.deepcopy(msg)  # what python-can's virtual bus hands each receiver
    assert type(plain) is can.Message and from_message(plain) == frame
    rtr = CanFrame(0x402, remote=True, dlc=8)
    assert from_message(frame_message(rtr)) is rtr


def test_rx_batch_reads_at_most_once_per_period(pty_pair):
    master, path = pty_pair
    with pytest.raises(ValueError, match="rx_batch_s"):
        SlcanBus(path, bitrate=500_000, sleep_after_open=0, rx_batch_s=1.0)
    bus = SlcanBus(path, bitrate=500_000, sleep_after_open=0, rx_batch_s=0.05)
    reads: list[float] = []
    real = bus._read_chunk

    def counting(timeout: float | None) -> bytes:
        data = real(timeout)
        if data:
            reads.append(time.monotonic())
        return data

    bus._read_chunk = counting  # type: ignore[method-assign]
    try:
        line = lawicel.encode_frame(CanFrame(0x402, bytes(8)))

        def adapter() -> None:
            for _ in range(100):  # one frame every ~5 ms for ~0.5 s
                os.write(master, line)
                time.sleep(0.005)

        writer = threading.Thread(target=adapter)
        writer.start()
        got = 0
        while bus.recv(0.2) is not None:  # as the Notifier calls it (timeout 0.1 s)
            got += 1
        writer.join()
        assert got == 100
        gaps = [b - a for a, b in itertools.pairwise(reads)]
        assert len(reads) <= 0.6 / 0.05 + 3 and min(gaps) >= 0.045
    finally:
        bus.shutdown()
