"""SlcanBus on a pty: bursts read in one go, frames carried to the driver, unplug seen."""

from __future__ import annotations

import contextlib
import copy
import itertools
import os
import pty
import select
import threading
import time
import tty

import can
import pytest

from drivers import lawicel
from drivers.can_frame import CanFrame, FrameMessage, frame_message, from_message
from drivers.slcan_bus import AUTO_BATCH_S, SlcanBus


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

    def counting(timeout: float | None, **kwargs: bool) -> bytes:
        data = real(timeout, **kwargs)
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


def _host_bytes(master: int) -> bytes:
    out = b""
    while True:
        ready, _, _ = select.select([master], [], [], 0.05)
        if not ready:
            return out
        out += os.read(master, 4096)


def test_adapter_timestamps_are_switched_on_while_closed(pty_pair):
    master, path = pty_pair
    bus = SlcanBus(path, bitrate=500_000, sleep_after_open=0)
    try:
        sent = _host_bytes(master)
        # python-can's own start-up, then C, Z1 (only accepted while closed), O again
        assert sent.endswith(b"O\rC\rZ1\rO\r"), sent
        assert bus.batch_s == 0.0  # nothing stamped yet: no batching
    finally:
        bus.shutdown()
    bus = SlcanBus(path, bitrate=500_000, sleep_after_open=0, adapter_timestamps=False)
    try:
        assert b"Z1" not in _host_bytes(master)
    finally:
        bus.shutdown()


def test_stamped_frames_keep_the_adapter_receive_time_and_turn_batching_on(pty_pair):
    master, path = pty_pair
    bus = SlcanBus(path, bitrate=500_000, sleep_after_open=0)
    try:
        _host_bytes(master)
        frame = CanFrame(0x402, bytes(8))
        t0_ms = 12_345
        # a first frame read at once: it fixes the offset between the two clocks
        os.write(master, lawicel.encode_frame(frame, t0_ms))
        ((got, t_first),) = bus.recv_frames(1.0)
        assert got == frame and bus.adapter_stamped and bus.batch_s == AUTO_BATCH_S
        # frames stamped 10..50 ms later, read late (after 0.2 s) and in one go
        time.sleep(0.2)
        os.write(master, b"".join(lawicel.encode_frame(frame, t0_ms + 10 * i)
                                  for i in range(1, 6)))
        batch = bus.recv_frames(1.0)
        assert [f for f, _ in batch] == [frame] * 5
        for i, (_, t) in enumerate(batch, 1):
            assert abs(t - (t_first + 0.010 * i)) < 0.002  # the adapter's time, not the read's
        assert time.time() - batch[-1][1] > 0.1  # read well after the adapter stamped
        msg = (os.write(master, lawicel.encode_frame(frame, t0_ms + 300)), bus.recv(1.0))[1]
        assert type(msg) is FrameMessage and abs(msg.timestamp - (t_first + 0.3)) < 0.05
        # an adapter that stops stamping: host read times again, and no batching
        os.write(master, lawicel.encode_frame(frame))
        ((_, t_plain),) = bus.recv_frames(1.0)
        assert abs(time.time() - t_plain) < 0.05 and bus.batch_s == 0.0
    finally:
        bus.shutdown()


def test_a_batch_never_outgrows_the_os_buffer(pty_pair):
    master, path = pty_pair
    bus = SlcanBus(path, bitrate=500_000, sleep_after_open=0, rx_batch_s=0.05)
    try:
        lines = b"".join(lawicel.encode_frame(CanFrame(0x402, bytes(8)), 100) for _ in range(100))
        stop = threading.Event()

        def adapter() -> None:  # ~260 kB/s: 50 ms of it would not fit the tty's 4 kB
            while not stop.is_set():
                os.write(master, lines)
                time.sleep(0.01)

        writer = threading.Thread(target=adapter)
        writer.start()
        try:
            deadline = time.monotonic() + 0.5
            while time.monotonic() < deadline:
                bus.recv_frames(0.1)
        finally:
            stop.set()
            writer.join()
        # BATCH_BUDGET_BYTES at that rate: ~12 ms, well below the 50 ms asked for (a
        # loaded machine writes slower, so the bound is the one asked for, not 12 ms)
        assert bus.batch_s < 0.05
    finally:
        bus.shutdown()
