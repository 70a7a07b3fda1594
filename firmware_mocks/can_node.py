"""The thread that runs one emulated CAN node on a python-can bus, with its fault schedule.

A node (the WaveSculptor22, its driver controls, a Mitsuba) is a sans-IO device model
behind :meth:`CanNodeEmulator.produce` and :meth:`CanNodeEmulator.on_frame`; this class
moves frames between it and a bus. The bus is python-can ``virtual`` by default: the
gateway's driver joins the same channel in-process, or the emulated slcan adapter
(:mod:`firmware_mocks.slcan_adapter`) bridges it to a pty for other processes. Faults:
``error_frames`` (bus errors hit frames at the fault's rate; the node's error counters
climb, error-passive at 128), ``bus_off`` (the bus goes dead: a bus-off error frame, no
traffic, then a restart), ``stall`` (the node falls silent).
"""

from __future__ import annotations

import logging
import random
import threading
from collections import deque

import can

from drivers.can_frame import (
    CAN_ERR_BUSERROR,
    CAN_ERR_BUSOFF,
    CAN_ERR_CRTL,
    CAN_ERR_CRTL_ACTIVE,
    CAN_ERR_CRTL_RX_PASSIVE,
    CAN_ERR_PROT,
    CAN_ERR_RESTARTED,
    CanFrame,
    error_frame,
    from_message,
    to_message,
)
from firmware_mocks.faults import FaultSchedule
from firmware_mocks.plant_interface import Plant
from gateway.core.clock import Clock

log = logging.getLogger(__name__)

PASSIVE_LIMIT = 128  # error counter at which a CAN node becomes error-passive
PROT_STUFF = 0x04  # data[2] of a protocol-error frame: bit-stuffing error


def open_virtual(channel: str) -> can.BusABC:
    """A python-can virtual bus on ``channel`` (in-process only: docs/devices/can.md,
    "python-can virtual interface")."""
    return can.Bus(interface="virtual", channel=channel, receive_own_messages=False)


class CanNodeEmulator:
    """Base of the CAN node emulators: paces output on the clock, answers frames, faults."""

    name = "can-node"

    def __init__(self, plant: Plant, clock: Clock, *, channel: str | None = None,
                 bus: can.BusABC | None = None, faults: FaultSchedule = FaultSchedule(),
                 seed: int = 0, max_wait_s: float = 0.02) -> None:
        if (channel is None) == (bus is None):
            raise ValueError("give exactly one of channel or bus")
        self.plant = plant
        self.clock = clock
        self.channel = channel
        self.bus = bus
        self.faults = faults
        self.rng = random.Random(seed)
        self.max_wait_s = max_wait_s
        self.frames_sent = 0
        self.error_frames_sent = 0
        self.tx_errors = 0  # transmit error counter (TEC)
        self.rx_errors = 0  # receive error counter (REC)
        self._passive = False
        self._bus_off = False
        self._own_bus = bus is None
        self._inbox: deque[CanFrame] = deque()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- device hooks ----------------------------------------------------------------
    def produce(self, t_s: float) -> list[CanFrame]:
        """Frames due at ``t_s`` (broadcasts)."""
        return []

    def on_frame(self, frame: CanFrame, t_s: float) -> list[CanFrame]:
        """A frame from the bus; returns the frames to send in reply."""
        return []

    def next_due_s(self, t_s: float) -> float:
        """Simulation time of the next scheduled output (``inf`` when none)."""
        return float("inf")

    # -- life cycle ------------------------------------------------------------------
    def start(self) -> None:
        """Join the bus and start the node's thread."""
        if self.bus is None and self.channel is not None:
            self.bus = open_virtual(self.channel)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"emu-{self.name}", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread; leave the bus (if the node opened it)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        if self._own_bus and self.bus is not None:
            self.bus.shutdown()
            self.bus = None

    # -- one pass --------------------------------------------------------------------
    def step(self, t_s: float) -> None:
        """Handle received frames and send what is due at ``t_s`` (tests call it directly)."""
        bus = self.bus
        assert bus is not None
        while True:
            msg = bus.recv(0)
            if msg is None:
                break
            self._inbox.append(from_message(msg))
        out: list[CanFrame] = []
        bus_off = self.faults.active("bus_off", t_s) is not None
        if bus_off != self._bus_off:
            self._bus_off = bus_off
            if bus_off:
                log.info("%s: bus-off at t=%.2f s", self.name, t_s)
                self._send(bus, error_frame(CAN_ERR_BUSOFF))
                self.tx_errors = 256
            else:
                log.info("%s: bus restarted at t=%.2f s", self.name, t_s)
                self.tx_errors = self.rx_errors = 0
                self._passive = False
                self._send(bus, error_frame(CAN_ERR_RESTARTED))
        while self._inbox:
            frame = self._inbox.popleft()
            if not bus_off and not frame.error:
                out += self.on_frame(frame, t_s)
        out += self.produce(t_s)
        if bus_off or self.faults.active("stall", t_s):
            return
        hit = self.faults.active("error_frames", t_s)
        for frame in out:
            if hit is not None and self.rng.random() < hit.rate:
                self._bus_error(bus)
            else:
                self._good_frame(bus)
            self._send(bus, frame)

    def _bus_error(self, bus: can.BusABC) -> None:
        # The frame is destroyed and re-sent: the bus sees an error frame first.
        self.tx_errors = min(255, self.tx_errors + 8)
        self.rx_errors = min(255, self.rx_errors + 1)
        self._send(bus, error_frame(CAN_ERR_PROT | CAN_ERR_BUSERROR,
                                    bytes((0, 0, PROT_STUFF, 0, 0, 0, 0, 0))))
        if not self._passive and self.tx_errors >= PASSIVE_LIMIT:
            self._passive = True
            self._send(bus, error_frame(CAN_ERR_CRTL,
                                        bytes((0, CAN_ERR_CRTL_RX_PASSIVE, 0, 0, 0, 0, 0, 0))))

    def _good_frame(self, bus: can.BusABC) -> None:
        self.tx_errors = max(0, self.tx_errors - 1)
        self.rx_errors = max(0, self.rx_errors - 1)
        if self._passive and self.tx_errors < PASSIVE_LIMIT:
            self._passive = False
            self._send(bus, error_frame(CAN_ERR_CRTL,
                                        bytes((0, CAN_ERR_CRTL_ACTIVE, 0, 0, 0, 0, 0, 0))))

    def _send(self, bus: can.BusABC, frame: CanFrame) -> None:
        try:
            bus.send(to_message(frame))
        except can.CanError as exc:
            log.debug("%s: send failed: %s", self.name, exc)
            return
        if frame.error:
            self.error_frames_sent += 1
        else:
            self.frames_sent += 1

    def _run(self) -> None:
        while not self._stop.is_set():
            t = self.clock.elapsed_s()
            try:
                self.step(t)
            except Exception:
                log.exception("%s emulator step failed", self.name)
            wait = min(self.max_wait_s, self.clock.wall_seconds(
                max(0.0, self.next_due_s(t) - self.clock.elapsed_s())))
            bus = self.bus
            if bus is None:
                return
            # Block on the bus until a frame arrives or the next output is due.
            msg = bus.recv(max(0.0005, wait))
            if msg is not None:
                self._inbox.append(from_message(msg))
