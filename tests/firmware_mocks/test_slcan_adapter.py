"""The emulated slcan adapter: LAWICEL conformance, and python-can's slcan on its pty."""

from __future__ import annotations

import threading
import time

import can
import pytest

from drivers import lawicel
from drivers.can_frame import (
    CAN_ERR_BUSERROR,
    CAN_ERR_BUSOFF,
    CAN_ERR_PROT,
    CAN_ERR_RESTARTED,
    CanFrame,
    error_frame,
    to_message,
)
from drivers.slcan_bus import SlcanBus
from firmware_mocks.pty_link import PtyPort
from firmware_mocks.slcan_adapter import SlcanAdapterDevice, SlcanAdapterEmulator
from firmware_mocks.trajectory import TrackTrajectory
from gateway.core.clock import Clock
from tests.polling import wait_for


def talk(device: SlcanAdapterDevice, text: bytes) -> list[bytes]:
    """Replies to each command line of ``text``."""
    return [device.handle(cmd)[0] for cmd in lawicel.CommandDecoder().feed(text)]


CR, BEL = b"\r", b"\a"


def test_lawicel_conformance():
    d = SlcanAdapterDevice()
    # Power-up: closed, no bit rate. Close while closed, open without bit rate: BEL.
    assert talk(d, b"C\rO\r") == [BEL, BEL]
    assert talk(d, b"t1230\r") == [BEL]  # sending while closed
    assert talk(d, b"S9\rS6\r") == [BEL, CR] and d.bitrate == 500_000
    assert talk(d, b"S7\r") == [CR] and d.bitrate == 800_000  # LAWICEL S7 = 800k
    assert talk(d, b"s031C\r") == [CR] and d.btr == 0x031C and d.bitrate is None
    assert talk(d, b"S8\rZ1\rM00000000\rmFFFFFFFF\r") == [CR, CR, CR, CR]
    assert d.timestamps and d.bitrate == 1_000_000
    assert talk(d, b"V\rv\rN\r") == [b"V1013\r", b"v0107\r", b"NSG01\r"]
    assert talk(d, b"O\rO\r") == [CR, BEL] and d.is_open  # open twice: BEL
    assert talk(d, b"S6\rZ0\rM00000000\r") == [BEL, BEL, BEL]  # reset-mode only commands
    assert talk(d, b"t1232AABB\rT123456780\rr1238\rR000000018\r") == [b"z\r", b"Z\r",
                                                                    b"z\r", b"Z\r"]
    _reply, frame = d.handle(lawicel.CommandDecoder().feed(b"t1232AABB\r")[0])
    assert frame == CanFrame(0x123, b"\xaa\xbb")
    assert talk(d, b"F\r") == [b"F00\r"]
    assert talk(d, b"t12\rt1239\rq\r\rP\rA\r") == [BEL] * 6  # malformed, unknown, empty, polls
    assert talk(d, b"C\rC\r") == [CR, BEL]
    assert talk(d, b"L\rt1230\rC\r") == [CR, BEL, CR]  # listen-only refuses to send
    clone = SlcanAdapterDevice(ack_style="cr")
    assert talk(clone, b"S6\rO\rt1230\r") == [CR, CR, CR]


def test_frames_forwarded_only_while_open_with_optional_timestamps():
    d = SlcanAdapterDevice()
    f = CanFrame(0x402, bytes.fromhex("28E35A4100000000"))
    assert d.on_bus_frame(f, 100) == b""
    talk(d, b"S6\rZ1\rO\r")
    assert d.on_bus_frame(f, 59_999) == b"t402828E35A4100000000EA5F\r"
    assert d.on_bus_frame(f, 60_001) == b"t402828E35A41000000000001\r"  # wraps at 60 s
    talk(d, b"C\rZ0\rO\r")
    assert d.on_bus_frame(CanFrame(0x08850225, bytes(8), extended=True), 0) == \
        b"T0885022580000000000000000\r"


def test_error_frames_reach_the_status_flags():
    d = SlcanAdapterDevice()
    talk(d, b"S6\rO\r")
    d.on_bus_frame(error_frame(CAN_ERR_PROT | CAN_ERR_BUSERROR), 0)
    assert talk(d, b"F\r") == [b"F80\r"]
    assert talk(d, b"F\r") == [b"F00\r"]  # reading clears the latched bus-error bit
    d.on_bus_frame(error_frame(CAN_ERR_BUSOFF), 0)
    assert d.on_bus_frame(CanFrame(0x402, bytes(8)), 0) == b""  # bus-off: nothing received
    assert talk(d, b"F\rt1230\r") == [b"FA4\r", BEL]
    d.on_bus_frame(error_frame(CAN_ERR_RESTARTED), 0)
    assert talk(d, b"F\r") == [b"F00\r"]


@pytest.fixture
def adapter(tmp_path):
    clock = Clock()
    emu = SlcanAdapterEmulator(TrackTrajectory(), clock, PtyPort(tmp_path / "slcan"))
    emu.start()
    node = can.Bus(interface="virtual", channel=emu.channel)
    try:
        yield emu, node
    finally:
        node.shutdown()
        emu.stop()


def test_python_can_slcan_sends_and_receives_through_the_pty(adapter):
    emu, node = adapter
    bus = can.Bus(interface="slcan", channel=emu.port.path, bitrate=500_000, sleep_after_open=0)
    try:
        assert wait_for(lambda: emu.device.is_open, 3.0)
        assert emu.device.bitrate == 500_000
        assert bus.get_version(2.0) == (10, 13)
        assert bus.get_serial_number(2.0) == "SG01"
        bus.send(can.Message(arbitration_id=0x501, is_extended_id=False,
                             data=bytes.fromhex("0080BBC48FC2F53B")))
        bus.send(can.Message(arbitration_id=0x08F89540, is_extended_id=True, data=b"\x07"))
        bus.send(can.Message(arbitration_id=0x402, is_extended_id=False, is_remote_frame=True,
                             dlc=8))
        got = [node.recv(2.0) for _ in range(3)]
        assert [(m.arbitration_id, m.is_extended_id, m.is_remote_frame) for m in got] == [
            (0x501, False, False), (0x08F89540, True, False), (0x402, False, True)]
        assert bytes(got[0].data) == bytes.fromhex("0080BBC48FC2F53B")
        node.send(to_message(CanFrame(0x402, bytes.fromhex("28E35A4100000000"))))
        node.send(to_message(CanFrame(0x08850225, bytes.fromhex("ED0000C001000000"),
                                      extended=True)))
        rx = [bus.recv(2.0) for _ in range(2)]
        assert rx[0].arbitration_id == 0x402 and not rx[0].is_extended_id
        assert bytes(rx[0].data) == bytes.fromhex("28E35A4100000000")
        assert rx[1].arbitration_id == 0x08850225 and rx[1].is_extended_id
    finally:
        bus.shutdown()
    assert wait_for(lambda: not emu.device.is_open, 2.0)  # shutdown sent C


def test_project_slcan_bus_reads_status_and_survives_garbage(adapter):
    emu, node = adapter
    statuses: list[int] = []
    bus = SlcanBus(emu.port.path, bitrate=500_000, sleep_after_open=0,
                   on_status=statuses.append)
    try:
        assert wait_for(lambda: emu.device.is_open, 3.0)
        node.send(to_message(error_frame(CAN_ERR_PROT | CAN_ERR_BUSERROR)))
        assert wait_for(lambda: emu.device.flags & lawicel.FLAG_BUS_ERROR, 2.0)
        bus.request_status()
        assert bus.recv(0.3) is None
        assert wait_for(lambda: statuses, 2.0) and statuses[0] == lawicel.FLAG_BUS_ERROR
        # A non-ASCII byte and a malformed line: stock slcan would raise; this counts them.
        emu.port.write(b"\xff\xfet12\r")
        node.send(to_message(CanFrame(0x123, b"\x01")))
        msg = bus.recv(2.0)
        assert msg is not None and msg.arbitration_id == 0x123
        assert bus.decoder.bad_lines == 1
    finally:
        bus.shutdown()


def test_adapter_stamps_count_real_milliseconds_under_a_sped_up_clock(tmp_path):
    """A real adapter's counter runs on its crystal: an emulation at 20x must not make it
    run 20x fast (the host would map its stamps to nonsense and fall back to read times,
    stamping CAN records up to a batch late on the emulation's axis)."""
    clock = Clock(speedup=20.0)
    emu = SlcanAdapterEmulator(TrackTrajectory(), clock, PtyPort(tmp_path / "slcan"))
    emu.start()
    node = can.Bus(interface="virtual", channel=emu.channel)
    bus = SlcanBus(emu.port.path, bitrate=500_000, sleep_after_open=0)
    try:
        assert wait_for(lambda: emu.device.is_open and emu.device.timestamps, 3.0)
        sent: dict[int, float] = {}

        def send() -> None:
            for k in range(300):  # a frame every 5 ms for 1.5 s
                sent[k] = time.time()
                node.send(to_message(CanFrame(0x100 + k, bytes(8))))
                time.sleep(0.005)

        sender = threading.Thread(target=send)
        sender.start()
        got: list[tuple[int, float]] = []
        while sender.is_alive() or len(got) < 300:
            msg = bus.recv(0.5)
            if msg is None:
                break
            got.append((msg.arbitration_id - 0x100, msg.timestamp))
        sender.join()
        assert [k for k, _ in got] == list(range(300))
        # after the mapping has seen a few batches, each stamp is the arrival time
        errors = [stamp - sent[k] for k, stamp in got[100:]]
        assert max(abs(e) for e in errors) < 0.01, (min(errors), max(errors))
    finally:
        bus.shutdown()
        node.shutdown()
        emu.stop()
