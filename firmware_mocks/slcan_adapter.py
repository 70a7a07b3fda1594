"""An emulated slcan (LAWICEL) USB-CAN adapter on a pty, bridging to an emulated CAN bus.

:class:`SlcanAdapterDevice` is the sans-IO adapter: the LAWICEL command set (``Sn``/``s``
bit rates while closed, ``O``/``L``/``C``, ``t``/``T``/``r``/``R`` transmit with ``z``/``Z``
acks, ``F`` status, ``Zn`` timestamps, ``V``/``v``/``N``, ``M``/``m`` acceptance
registers) with CR/BEL replies as in docs/devices/can.md, "LAWICEL / slcan protocol".
:class:`SlcanAdapterEmulator` runs it on a :class:`~firmware_mocks.pty_link.PtyPort` so
python-can's ``slcan`` interface opens the pty path like ``/dev/ttyACM0``; the CAN side
is a python-can ``virtual`` channel shared with the emulated nodes (WaveSculptor22, ...).
Unplugging powers the adapter down: after a replug it is closed and has no bit rate, like
a fresh USB device.
"""

from __future__ import annotations

import logging
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, field

import can

from drivers import lawicel
from drivers.can_frame import CanFrame, error_kinds, from_message, to_message
from firmware_mocks.can_node import CanNodeEmulator, open_virtual
from firmware_mocks.faults import FaultSchedule
from firmware_mocks.plant_interface import Plant
from firmware_mocks.pty_link import PtyPort
from firmware_mocks.serial_emulator import SerialEmulator
from gateway.core.clock import Clock

log = logging.getLogger(__name__)

_LATCHED = (lawicel.FLAG_BUS_ERROR | lawicel.FLAG_DATA_OVERRUN | lawicel.FLAG_ARBITRATION_LOST
            | lawicel.FLAG_RX_FIFO_FULL | lawicel.FLAG_TX_FIFO_FULL)


@dataclass
class SlcanAdapterDevice:
    """The adapter's command interpreter and CAN controller state, without I/O.

    ``F`` clears the latched event bits (bus error, overrun, arbitration lost, FIFO full);
    error-warning and error-passive stay set while the condition lasts. In bus-off the
    controller neither receives nor transmits.
    """

    hardware_version: int = 10
    software_version: int = 13
    serial: str = "SG01"
    ack_style: str = "z"  # "z": z/Z acks (CAN232/CANUSB); "cr": plain CR (many clones)
    bitrate: int | None = None
    btr: int | None = None
    is_open: bool = False
    listen_only: bool = False
    timestamps: bool = False
    acceptance_code: int = 0x0000_0000
    acceptance_mask: int = 0xFFFF_FFFF
    flags: int = 0
    passive: bool = False
    bus_off: bool = False
    rx_frames: int = 0
    tx_frames: int = 0
    replies: dict[str, int] = field(default_factory=dict)

    def power_cycle(self) -> None:
        """Unplugged: everything back to power-up state (closed, no bit rate)."""
        fresh = SlcanAdapterDevice(self.hardware_version, self.software_version, self.serial,
                                   self.ack_style)
        for name in ("bitrate", "btr", "is_open", "listen_only", "timestamps",
                     "acceptance_code", "acceptance_mask", "flags", "passive", "bus_off"):
            setattr(self, name, getattr(fresh, name))

    def status_flags(self) -> int:
        """The ``F`` byte now."""
        flags = self.flags
        if self.passive or self.bus_off:
            flags |= lawicel.FLAG_ERROR_PASSIVE | lawicel.FLAG_ERROR_WARNING
        if self.bus_off:
            flags |= lawicel.FLAG_BUS_ERROR
        return flags

    def _count(self, reply: bytes) -> bytes:
        key = {lawicel.ERROR: "BEL", lawicel.OK: "CR"}.get(reply) or reply[:1].decode("ascii")
        self.replies[key] = self.replies.get(key, 0) + 1
        return reply

    def handle(self, cmd: lawicel.Command) -> tuple[bytes, CanFrame | None]:
        """One host command → (reply bytes, frame to transmit on the bus or None)."""
        reply, frame = self._handle(cmd)
        return self._count(reply), frame

    def _handle(self, cmd: lawicel.Command) -> tuple[bytes, CanFrame | None]:
        ok, err = lawicel.OK, lawicel.ERROR
        k = cmd.kind
        if k == "S":
            if self.is_open or cmd.value not in lawicel.BITRATE_CODES:
                return err, None
            self.bitrate, self.btr = lawicel.BITRATE_CODES[cmd.value], None
            return ok, None
        if k == "s":
            if self.is_open:
                return err, None
            self.btr, self.bitrate = cmd.value, None
            return ok, None
        if k in ("O", "L"):
            if self.is_open or (self.bitrate is None and self.btr is None):
                return err, None
            self.is_open, self.listen_only = True, k == "L"
            return ok, None
        if k == "C":
            if not self.is_open:
                return err, None
            self.is_open = self.listen_only = False
            return ok, None
        if k in ("t", "T", "r", "R"):
            if not self.is_open or self.listen_only or self.bus_off or cmd.frame is None:
                return err, None
            self.tx_frames += 1
            ack = lawicel.tx_ack(cmd.frame.extended) if self.ack_style == "z" else ok
            return ack, cmd.frame
        if k == "F":
            flags = self.status_flags()
            self.flags &= ~_LATCHED
            return lawicel.status_reply(flags), None
        if k == "Z":
            if self.is_open or cmd.value not in (0, 1):
                return err, None
            self.timestamps = cmd.value == 1
            return ok, None
        if k == "M" or k == "m":
            if self.is_open or cmd.value is None:
                return err, None
            if k == "M":
                self.acceptance_code = cmd.value
            else:
                self.acceptance_mask = cmd.value
            return ok, None
        if k == "V":
            return lawicel.version_reply(self.hardware_version, self.software_version), None
        if k == "v":
            return lawicel.detailed_version_reply(1, 7), None
        if k == "N":
            return lawicel.serial_reply(self.serial), None
        return err, None  # empty line, unsupported (P, A, X, U, Q, W) or malformed

    def on_bus_frame(self, frame: CanFrame, t_ms: int) -> bytes:
        """A frame seen on the bus → the line sent to the host (empty when not forwarded)."""
        if frame.error:
            self.on_error_frame(frame)
            return b""
        if not self.is_open or self.bus_off:
            return b""
        self.rx_frames += 1
        return lawicel.encode_frame(frame, t_ms if self.timestamps else None)

    def on_error_frame(self, frame: CanFrame) -> None:
        """Bus errors reach the status flags (LAWICEL has no error-frame line)."""
        kinds = error_kinds(frame)
        if "bus_off" in kinds:
            self.bus_off = True
        if "restarted" in kinds:
            self.bus_off = False
            self.passive = False
        if "error_passive" in kinds:
            self.passive = True
        if "error_active" in kinds:
            self.passive = False
        if "bus_error" in kinds:
            self.flags |= lawicel.FLAG_BUS_ERROR
        if "overflow" in kinds:
            self.flags |= lawicel.FLAG_DATA_OVERRUN


class SlcanAdapterEmulator(SerialEmulator):
    """The adapter on a pty, bridged to a virtual CAN channel with the emulated nodes."""

    name = "slcan"

    def __init__(self, plant: Plant, clock: Clock, port: PtyPort, *,
                 channel: str | None = None, nodes: Sequence[CanNodeEmulator] = (),
                 device: SlcanAdapterDevice | None = None,
                 faults: FaultSchedule = FaultSchedule(), seed: int = 0,
                 poll_s: float = 0.002) -> None:
        super().__init__(plant, clock, port, faults=faults, seed=seed, poll_s=poll_s)
        self.channel = channel or f"sungate-slcan-{uuid.uuid4().hex[:12]}"
        self.nodes = list(nodes)
        self.device = device or SlcanAdapterDevice()
        self.commands = lawicel.CommandDecoder()
        self.bus: can.BusABC | None = None
        self._pending = bytearray()
        self._dropped_seen = 0

    def start(self) -> None:
        """Join the CAN channel, start the nodes, plug the adapter in."""
        self.bus = open_virtual(self.channel)
        for node in self.nodes:
            node.start()
        super().start()

    def stop(self) -> None:
        """Unplug, stop the nodes, leave the channel."""
        super().stop()
        for node in self.nodes:
            node.stop()
        if self.bus is not None:
            self.bus.shutdown()
            self.bus = None

    def step(self, t_s: float) -> None:
        """One pass; an unplug powers the adapter down."""
        was_plugged = self.port.plugged
        super().step(t_s)
        if was_plugged and not self.port.plugged:
            self.device.power_cycle()
            self._pending.clear()
        if not self.port.plugged:
            self._drain_bus(t_s, forward=False)

    def on_host_bytes(self, data: bytes, t_s: float) -> None:
        """Commands: replies queue for the host, frames go onto the bus."""
        for cmd in self.commands.feed(data):
            reply, frame = self.device.handle(cmd)
            self._pending += reply
            if frame is not None and self.bus is not None:
                try:
                    self.bus.send(to_message(frame))
                except can.CanError as exc:
                    log.debug("slcan: bus send failed: %s", exc)

    def _drain_bus(self, t_s: float, *, forward: bool) -> bytes:
        out = bytearray()
        bus = self.bus
        if bus is None:
            return b""
        # The adapter's millisecond counter runs on real time from its own crystal, not on
        # the emulation's (sped-up) clock, and stamps a frame when it arrives on the bus:
        # the virtual bus's send time (wall clock), carried onto the monotonic axis.
        to_mono = time.monotonic() - time.time()
        while True:
            msg = bus.recv(0)
            if msg is None:
                break
            t_ms = int((msg.timestamp + to_mono) * 1000) % lawicel.TIMESTAMP_WRAP_MS
            line = self.device.on_bus_frame(from_message(msg), t_ms)
            if forward:
                out += line
        return bytes(out)

    def produce(self, t_s: float) -> bytes:
        """Replies first, then the frames that arrived from the bus."""
        if self.port.dropped_bytes != self._dropped_seen:  # host not reading: overrun
            self._dropped_seen = self.port.dropped_bytes
            self.device.flags |= lawicel.FLAG_DATA_OVERRUN | lawicel.FLAG_RX_FIFO_FULL
        out = bytes(self._pending) + self._drain_bus(t_s, forward=True)
        self._pending.clear()
        return out


def mock_can_bus(plant: Plant, clock: Clock, port: PtyPort, *,
                 controller: str = "wavesculptor22", base_address: int = 0x400,
                 dc_base_address: int = 0x500, driver_controls: bool = True,
                 dbc: str | None = None, faults: FaultSchedule = FaultSchedule(),
                 seed: int = 0) -> SlcanAdapterEmulator:
    """The mock car's CAN bus behind an slcan adapter: the motor controller (and, for a
    WaveSculptor22, the driver-controls board commanding it) on one virtual channel."""
    channel = f"sungate-mock-can-{uuid.uuid4().hex[:12]}"
    nodes: list[CanNodeEmulator] = []
    if controller == "mitsuba":
        from firmware_mocks.mitsuba import MitsubaEmulator

        nodes.append(MitsubaEmulator(plant, clock, channel=channel, dbc=dbc or None,
                                     faults=faults, seed=seed))
    else:
        from firmware_mocks.wavesculptor22 import (
            DriverControlsEmulator,
            Ws22Device,
            Ws22Emulator,
        )

        nodes.append(Ws22Emulator(plant, clock, channel=channel, faults=faults, seed=seed,
                                  device=Ws22Device(base=base_address,
                                                    dc_base=dc_base_address,
                                                    require_drive=True)))
        if driver_controls:
            nodes.append(DriverControlsEmulator(plant, clock, channel=channel,
                                                dc_base=dc_base_address))
    return SlcanAdapterEmulator(plant, clock, port, channel=channel, nodes=nodes,
                                faults=faults, seed=seed + 100)
