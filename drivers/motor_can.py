"""The CAN motor-controller driver: any python-can interface, DBC decoding, polls, health.

A receive thread per connection reads the bus (a burst at a time: ``recv_frames`` where
the bus has it, as :class:`drivers.slcan_bus.SlcanBus` does, else ``recv`` until empty) and
hands the frames to :class:`drivers.can_dbc.MotorDecoder` (``/can/raw``,
``/motor/<message>``, ``/motor/state``), the burst's records to the Bus in one
``publish_many``; it replaces python-can's Notifier, whose thread would add a wake-up,
a lock and a callback per frame. A supervisor thread owns the bus:
it sends the configured polls (WaveSculptor22 RTRs, the Mitsuba request bitmask), the
optional drive command, the slcan status poll, and reopens the bus with capped backoff
when the adapter goes away. Error frames, bus-off, error-passive, unknown ids and short
frames are counted for ``/gateway/health``. :func:`decode_capture` decodes python-can
log files for ``sungate decode can``.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from types import MappingProxyType
from typing import Any

import can
from cantools.database.can import Database

from drivers import lawicel
from drivers.can_config import (
    CanConfig,
    CanDriveConfig,
    CanPollConfig,
)
from drivers.can_dbc import (
    PRESETS,
    WINDOW,
    WS22_DC_BASE,
    WS22_MC_BASE,
    IdMap,
    MotorDecoder,
    SignalMap,
    builtin_dbc_path,
    dbc_base,
    id_map_for,
    load_dbc,
)
from drivers.can_frame import CanFrame, error_kinds, from_message, to_message
from drivers.counters import DeviceCounters
from gateway.core.backoff import Backoff
from gateway.core.clock import Clock
from gateway.core.errors import ConfigError, DecodeError
from gateway.core.record import Record

log = logging.getLogger(__name__)

Publish = Callable[[Record], None]
PublishMany = Callable[[Sequence[Record]], None]
#: The WS22 halts motor control this long after the last drive command
#: (docs/devices/can.md, "WaveSculptor22: drive commands and watchdog").
LINK_ERRORS = (can.CanError, OSError)
#: Interfaces whose ``msg.timestamp`` is host wall-clock receive time (SocketCAN: the
#: kernel's; virtual: the sender's; slcan: parse time), so a frame's age can be trusted.
HOST_TIMESTAMPED = frozenset({"socketcan", "virtual", "slcan"})
#: The receive linger by interface when the settings leave it unset: where frames carry
#: their own receive time, waiting for a batch costs no timestamp accuracy.
#: Each wake-up of the receive thread costs ~0.25–0.5 ms of CPU on a small VM (20 ms
#: batches cost 1–2.5 % of a core, 50 ms 0.5–1 %: docs/PERFORMANCE.md). SocketCAN
#: stays at 20 ms: a socket's default 212 kB receive buffer holds only a few hundred
#: frames (each charged as a whole kernel buffer), tens of ms of a saturated bus.
DEFAULT_RX_LINGER_S: Mapping[str, float] = MappingProxyType({"socketcan": 0.02,
                                                             "virtual": 0.05})
MAX_FRAME_AGE_S = 0.5  # older (or from another clock): stamp with the time of handling
BUS_STATES = ("active", "warning", "passive", "bus_off")
RX_TIMEOUT_S = 0.1  # the receive thread's longest wait in recv: how soon it sees a stop
RX_BATCH_MAX = 512  # frames handled per hand-off at most (a backlog goes in slices)
#: The supervisor's longest sleep between ticks (shorter when a poll or drive command is
#: due sooner; a lost bus or stop() wakes it at once).
SUPERVISOR_MAX_WAIT_S = 0.25


# -- sans-IO schedules -------------------------------------------------------------------


class PollPlan:
    """The poll frames and when they are due (nothing is sent here)."""

    def __init__(self, poll: CanPollConfig, db: Database, id_map: IdMap,
                 window: int | None) -> None:
        self.period_ns = int(1e9 / poll.rate_hz) if poll.rate_hz > 0 else 0
        self.frames: tuple[CanFrame, ...] = ()
        self._next_ns: int | None = None
        if poll.mode == "rtr":
            names = poll.message_names or tuple(
                m.name for m in db.messages
                if m.cycle_time and not m.is_extended_frame
                and (window is None or window <= m.frame_id < window + WINDOW))
            frames = []
            for name in names:
                try:
                    msg = db.get_message_by_name(name)
                except KeyError:
                    raise ConfigError(f"poll.messages: no message {name!r} in the DBC") from None
                wire = id_map.to_wire(msg.frame_id, msg.is_extended_frame)
                frames.append(CanFrame(wire, extended=msg.is_extended_frame, remote=True,
                                       dlc=msg.length))
            self.frames = tuple(frames)
        elif poll.mode == "mitsuba":
            self.frames = (CanFrame(poll.request_id, bytes((poll.request_mask & 0xFF,)),
                                    extended=True),)

    def due(self, now_ns: int) -> list[CanFrame]:
        """Frames to send at ``now_ns`` (phase kept; missed periods are skipped)."""
        if not self.frames or not self.period_ns:
            return []
        if self._next_ns is None or now_ns >= self._next_ns:
            nxt = (self._next_ns or now_ns) + self.period_ns
            self._next_ns = max(nxt, now_ns + self.period_ns // 2)
            return list(self.frames)
        return []

    def next_due_ns(self) -> int | None:
        """When the next poll is due (None when there is nothing to poll)."""
        return self._next_ns if self.frames and self.period_ns else None


class DriveCommander:
    """Drive and power command frames at a fixed period while a setpoint is valid."""

    def __init__(self, drive: CanDriveConfig, db: Database, id_map: IdMap) -> None:
        self.settings = drive
        self.period_ns = int(drive.period_s * 1e9)
        try:
            self._drive = db.get_message_by_name("MotorDriveCommand")
            self._power = db.get_message_by_name("MotorPowerCommand")
        except KeyError:
            raise ConfigError("drive.enabled needs a DBC with MotorDriveCommand and "
                              "MotorPowerCommand (the built-in WaveSculptor22 DBC)") from None
        self._drive_id = id_map.to_wire(self._drive.frame_id, False)
        self._power_id = id_map.to_wire(self._power.frame_id, False)
        self.velocity_rpm = drive.velocity_rpm
        self.current = drive.current
        self.bus_current = drive.bus_current
        self._set_ns: int | None = None  # None: the static setpoint from the settings
        self._next_ns: int | None = None
        self.sent = 0

    def set(self, velocity_rpm: float, current: float, bus_current: float | None,
            now_ns: int) -> None:
        """A new setpoint (current and bus current are fractions 0..1)."""
        if not 0.0 <= current <= 1.0 or (bus_current is not None
                                        and not 0.0 <= bus_current <= 1.0):
            raise ValueError("current and bus_current are fractions 0.0..1.0")
        if not math.isfinite(velocity_rpm):
            raise ValueError("velocity_rpm must be finite")
        self.velocity_rpm, self.current = float(velocity_rpm), float(current)
        if bus_current is not None:
            self.bus_current = float(bus_current)
        self._set_ns = now_ns

    def expired(self, now_ns: int) -> bool:
        """True when the last setpoint is older than ``hold_s``."""
        hold = self.settings.hold_s
        return hold > 0 and self._set_ns is not None and now_ns - self._set_ns > hold * 1e9

    def frames(self, velocity_rpm: float, current: float) -> list[CanFrame]:
        """The drive + power frames for a setpoint."""
        drive = self._drive.encode({"MotorVelocitySetpoint": velocity_rpm,
                                    "MotorCurrentSetpoint": current})
        power = self._power.encode({"ReservedMotorPower": 0.0,
                                    "BusCurrentLimit": self.bus_current})
        return [CanFrame(self._drive_id, drive), CanFrame(self._power_id, power)]

    def due(self, now_ns: int) -> list[CanFrame]:
        """Frames to send at ``now_ns``."""
        if self._next_ns is not None and now_ns < self._next_ns:
            return []
        nxt = (self._next_ns or now_ns) + self.period_ns
        self._next_ns = max(nxt, now_ns + self.period_ns // 2)
        if self.expired(now_ns):
            return []
        self.sent += 1
        return self.frames(self.velocity_rpm, self.current)

    def next_due_ns(self) -> int | None:
        """When the next command is due."""
        return self._next_ns


class BusStateTracker:
    """active / warning / passive / bus_off from error frames or slcan ``F`` flags."""

    def __init__(self, counters: DeviceCounters) -> None:
        self.counters = counters
        self.state = "active"
        self.changes = 0

    def set(self, state: str) -> None:
        """Move to ``state``; entering error-passive or bus-off is counted."""
        if state == self.state:
            return
        log.warning("%s: CAN bus state %s -> %s", self.counters.device, self.state, state)
        self.state = state
        self.changes += 1
        if state == "bus_off":
            self.counters.error("bus_off")
        elif state == "passive":
            self.counters.error("error_passive")

    def on_error_frame(self, frame: CanFrame) -> None:
        """SocketCAN error classes → state (counting of the frame itself is the decoder's)."""
        kinds = error_kinds(frame)
        if "bus_off" in kinds:
            self.set("bus_off")
        elif "error_passive" in kinds:
            self.set("passive")
        elif "error_warning" in kinds:
            self.set("warning")
        elif "restarted" in kinds or "error_active" in kinds:
            self.set("active")

    def on_frame(self) -> None:
        """A data frame arrived: the controller is not bus-off."""
        if self.state == "bus_off":
            self.set("active")

    def on_status(self, flags: int, frames_since_last: int) -> None:
        """An slcan ``F`` reply. LAWICEL has no bus-off bit: error warning + error passive
        with nothing received since the previous poll is taken as bus-off."""
        c = self.counters
        if flags & lawicel.FLAG_BUS_ERROR:
            c.error("error_frame")
        if flags & lawicel.FLAG_DATA_OVERRUN:
            c.error("data_overrun")
        if flags & lawicel.FLAG_ARBITRATION_LOST:
            c.error("arbitration_lost")
        if flags & (lawicel.FLAG_RX_FIFO_FULL | lawicel.FLAG_TX_FIFO_FULL):
            c.error("fifo_full")
        warn = bool(flags & lawicel.FLAG_ERROR_WARNING)
        passive = bool(flags & lawicel.FLAG_ERROR_PASSIVE)
        if warn and passive and frames_since_last == 0:
            self.set("bus_off")
        elif passive:
            self.set("passive")
        elif warn:
            self.set("warning")
        else:
            self.set("active")


# -- the driver --------------------------------------------------------------------------


def load_database(settings: CanConfig) -> tuple[Database, bool]:
    """The DBC to use and whether it is the built-in one."""
    if settings.dbc:
        return load_dbc(settings.dbc), False
    return load_dbc(builtin_dbc_path(settings.controller)), True


def open_bus(settings: CanConfig, on_status: Callable[[int], None] | None = None,
             on_nak: Callable[[], None] | None = None) -> can.BusABC:
    """Open the configured python-can interface (slcan through :class:`SlcanBus`)."""
    kwargs: dict[str, Any] = settings.bus_options()
    if settings.bitrate is not None:
        kwargs["bitrate"] = settings.bitrate
    if settings.interface == "slcan":
        from drivers.slcan_bus import SlcanBus

        return SlcanBus(settings.channel, on_status=on_status, on_nak=on_nak, **kwargs)
    return can.Bus(interface=settings.interface, channel=settings.channel, **kwargs)


def batch_publisher(publish: Publish) -> PublishMany:
    """The batch form of ``publish``: ``publish_many`` of the object whose bound
    ``publish`` method it is (the gateway Bus: one queue hand-off per frame, not per
    record), else a loop over ``publish``."""
    many = getattr(getattr(publish, "__self__", None), "publish_many", None)
    if callable(many) and getattr(publish, "__name__", "") == "publish":
        return many

    def publish_each(records: Sequence[Record]) -> None:
        for record in records:
            publish(record)

    return publish_each


BusFactory = Callable[[CanConfig, Callable[[int], None], Callable[[], None]], can.BusABC]


class _Listener(can.Listener):
    """``receive = "notifier"``: python-can's Notifier calls this for every frame."""

    def __init__(self, driver: MotorCanDriver) -> None:
        self.driver = driver

    def on_message_received(self, msg: can.Message) -> None:
        try:
            frame = from_message(msg)
        except ValueError:
            with self.driver._lock:
                self.driver.counters.error("bad_frame")
            return
        self.driver._on_frames([(frame, msg.timestamp)])

    def on_error(self, exc: Exception) -> None:
        self.driver._on_bus_error(exc)

    def stop(self) -> None:
        """Nothing to flush."""


class MotorCanDriver:
    """A motor controller on CAN; survives adapter unplug/replug without a restart."""

    @classmethod
    def from_config(cls, settings: CanConfig, publish: Publish, clock: Clock, *,
                    source: str = "") -> MotorCanDriver:
        """The driver of a ``[devices.can]`` table."""
        return cls(settings, publish, clock)

    def __init__(self, settings: CanConfig, publish: Publish, clock: Clock, *,
                 name: str = "can", bus_factory: BusFactory = open_bus,
                 backoff: Backoff | None = None, database: Database | None = None) -> None:
        self.name = name
        self.settings = settings
        self.publish = publish
        self._publish_many = batch_publisher(publish)
        self.clock = clock
        self.counters = DeviceCounters(name)
        if database is None:
            database, builtin = load_database(settings)
        else:
            builtin = not settings.dbc
        self.db = database
        base = settings.base_address
        if builtin and settings.controller == "wavesculptor22" and base is None:
            base = WS22_MC_BASE
        self.id_map = id_map_for(settings.controller, database, builtin=builtin,
                                 base_address=base, dc_base_address=settings.dc_base_address)
        try:
            smap = SignalMap.build(settings.controller, database, settings.signals.overrides(),
                                   wheel_radius_m=settings.wheel_radius_m)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        self.decoder = MotorDecoder(database, id_map=self.id_map, signal_map=smap,
                                    channel=str(settings.channel))
        # RTR polls default to the controller's window, in the DBC's own ids.
        window = WS22_MC_BASE if builtin and settings.controller == "wavesculptor22" else (
            dbc_base(database) if base is not None else None)
        self.polls = PollPlan(settings.poll, database, self.id_map, window)
        self.commander: DriveCommander | None = None
        settings.check("can")
        if settings.drive.enabled:
            self.commander = DriveCommander(settings.drive, database, self.id_map)
        self.states = BusStateTracker(self.counters)
        linger = settings.rx_linger_s
        if linger is None:
            linger = DEFAULT_RX_LINGER_S.get(settings.interface, 0.0)
        self.rx_linger_s = linger
        self._host_stamped = settings.interface in HOST_TIMESTAMPED
        self.bus: can.BusABC | None = None
        self._rx_thread: threading.Thread | None = None
        self._notifier: can.Notifier | None = None
        self._rx_stop = threading.Event()
        self._rx_error: Exception | None = None  # raised by recv after part of a burst
        self.tx_frames = 0
        self._factory = bus_factory
        self._backoff = backoff or Backoff()
        self._stop = threading.Event()
        self._lost = threading.Event()
        self._wake = threading.Event()  # stop() and a lost bus wake the supervisor early
        self._lock = threading.Lock()  # decoder and counters vs. health snapshots
        self._send_lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._ever_connected = False
        self._last_frame_ns: int | None = None
        self._frames_at_status = 0
        self._next_status_ns = 0

    # -- life cycle ----------------------------------------------------------------------
    def start(self) -> None:
        """Start the supervisor thread (it opens the bus)."""
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"driver-{self.name}",
                                        daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop sending, close the bus, join the thread."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def health(self) -> dict[str, Any]:
        """Counters snapshot for ``/gateway/health``."""
        with self._lock:
            snap = self.counters.snapshot()
            dc = self.decoder.counters
            snap["frames"] = dc.frames
            snap["records"] = self.counters.records
            by_kind = dict(snap["errors_by_kind"])
            for kind, n in dc.errors.items():
                by_kind[kind] = by_kind.get(kind, 0) + n
            unknown = sum(dc.unknown_ids.values())
            top = dc.unknown_ids.most_common(8)
            bus_state = self.states.state
        snap["errors_by_kind"] = by_kind
        snap["errors"] = sum(by_kind.values())
        snap.update({
            "decoded": dc.decoded,
            "unknown_ids": unknown,
            "unknown_id_list": [f"0x{k & 0x1FFF_FFFF:X}" for k, _ in top],
            "bus_state": bus_state,
            "interface": self.settings.interface,
            "channel": str(self.settings.channel),
            "bitrate": self.settings.bitrate,
            "controller": self.settings.controller,
            "tx_frames": self.tx_frames,
            "drive_commands": self.commander.sent if self.commander else 0,
        })
        return snap

    # -- commands ------------------------------------------------------------------------
    def set_drive(self, velocity_rpm: float, current: float,
                  bus_current: float | None = None) -> None:
        """Change the drive setpoint (only with ``drive.enabled``)."""
        if self.commander is None:
            raise ConfigError("drive commands are off: set devices.can.drive.enabled")
        self.commander.set(velocity_rpm, current, bus_current, self.clock.monotonic_ns())

    def send(self, frame: CanFrame) -> bool:
        """Send one frame; False when there is no bus or the send failed (counted)."""
        bus = self.bus
        if bus is None:
            return False
        try:
            with self._send_lock:
                bus.send(to_message(frame), timeout=0.05)
        except can.CanOperationError as exc:
            self.counters.error("send")
            log.debug("%s: send failed: %s", self.name, exc)
            if isinstance(exc.__cause__, OSError):  # the adapter's port went away
                self._lost.set()
            return False
        except (can.CanError, OSError, ValueError) as exc:
            self.counters.error("send")
            log.debug("%s: send failed: %s", self.name, exc)
            return False
        self.tx_frames += 1
        return True

    # -- receive thread ------------------------------------------------------------------
    def _receive(self, bus: can.BusABC, stop: threading.Event) -> None:
        """Read bursts until ``stop`` or the bus fails (then the supervisor reconnects)."""
        recv_frames = getattr(bus, "recv_frames", None)
        while not stop.is_set():
            try:
                if recv_frames is not None:
                    batch = recv_frames(RX_TIMEOUT_S)
                else:
                    batch = self._recv_burst(bus)
            except Exception as exc:  # python-can raises many kinds for a vanished device
                if not self._on_bus_error(exc):
                    return
                continue
            fresh = bool(batch) and self._on_frames(batch)
            rx_error, self._rx_error = self._rx_error, None
            if rx_error is not None and not self._on_bus_error(rx_error):
                return
            if fresh and self.rx_linger_s:
                # A fresh burst: the reader had been waiting, so the queue is empty. Let
                # the next frames gather (a backlog is old and handled without waiting). A
                # plain sleep: an Event.wait costs twice its CPU here; stop() waits for it.
                time.sleep(self.rx_linger_s)

    def _recv_burst(self, bus: can.BusABC) -> list[tuple[CanFrame, float]]:
        """One blocking ``recv``, then whatever else is queued, as (frame, time) pairs."""
        msg = bus.recv(RX_TIMEOUT_S)
        out: list[tuple[CanFrame, float]] = []
        while msg is not None:
            try:
                out.append((from_message(msg), msg.timestamp))
            except ValueError:
                with self._lock:
                    self.counters.error("bad_frame")
            if len(out) >= RX_BATCH_MAX:
                break
            try:
                msg = bus.recv(0)
            except Exception as exc:  # the frames read so far still count
                self._rx_error = exc
                break
        return out

    def _on_frames(self, batch: Sequence[tuple[CanFrame, float]]) -> bool:
        """Decode a burst and publish its records in one hand-off; True when its first
        frame was fresh (received less than half the linger ago)."""
        now_ns = self.clock.now_ns()
        now_s = time.time()
        host_stamped = self._host_stamped
        scale = self.clock.speedup * 1e9
        fresh = host_stamped and 0.0 <= now_s - batch[0][1] < self.rx_linger_s / 2
        decode = self.decoder.decode
        states = self.states
        records: list[Record] = []
        with self._lock:  # counts and bus state change together: health is consistent
            for frame, received_s in batch:
                t_ns = now_ns
                if host_stamped:
                    # Stamp with the interface's receive time: exact however late we are.
                    age_s = now_s - received_s
                    if 0.0 < age_s < MAX_FRAME_AGE_S:
                        t_ns -= int(age_s * scale)
                try:
                    out = decode(frame, t_ns, t_ns)
                    if frame.error:
                        states.on_error_frame(frame)
                    else:
                        self._last_frame_ns = t_ns
                        states.on_frame()
                except Exception:  # a bug must not end the receive thread
                    log.exception("%s: frame handling failed", self.name)
                    self.counters.error("internal")
                    continue
                records += out
            self.counters.records += len(records)
        try:
            self._publish_many(records)
        except Exception:
            log.exception("%s: publishing failed", self.name)
            self.counters.error("internal")
        return fresh

    def _on_bus_error(self, exc: Exception) -> bool:
        """Count a read error; False when the bus is lost (the supervisor reconnects)."""
        if isinstance(exc, ValueError) and not isinstance(exc, can.CanError):
            self.counters.error("bad_line")  # a malformed line from stock python-can slcan
            return True
        if not self._lost.is_set():
            log.warning("%s: bus error (%s); reconnecting", self.name, exc)
        self._lost.set()
        self._wake.set()
        return False

    def _on_status(self, flags: int) -> None:
        with self._lock:
            frames = self.decoder.counters.frames
            self.states.on_status(flags, frames - self._frames_at_status)
            self._frames_at_status = frames

    def _on_nak(self) -> None:
        # Not an error by itself: python-can's own start-up sequence draws three BELs.
        self.counters.extra["adapter_naks"] = self.counters.extra.get("adapter_naks", 0) + 1

    # -- supervisor ----------------------------------------------------------------------
    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                if self.bus is None and not self._connect():
                    continue
                if self._lost.is_set():
                    self._teardown(lost=True)
                    continue
                now = self.clock.monotonic_ns()
                self._tick(now)
                self._wake.wait(self._wait_s(now))
                self._wake.clear()
        finally:
            if self.commander is not None and self.bus is not None:
                self.send(self.commander.frames(self.commander.velocity_rpm, 0.0)[0])
            self._teardown(lost=False)

    def _wait_s(self, now_ns: int) -> float:
        dues = [d for d in (self.polls.next_due_ns(),
                            self.commander.next_due_ns() if self.commander else None) if d]
        wait_ns = min([*(d - now_ns for d in dues), int(SUPERVISOR_MAX_WAIT_S * 1e9)])
        return max(0.001, self.clock.wall_seconds(wait_ns / 1e9))

    def _tick(self, now_ns: int) -> None:
        for frame in self.polls.due(now_ns):
            self.send(frame)
        if self.commander is not None:
            for frame in self.commander.due(now_ns):
                self.send(frame)
        bus = self.bus
        if self.settings.interface == "slcan" and self.settings.status_poll_s > 0 \
                and now_ns >= self._next_status_ns and hasattr(bus, "request_status"):
            self._next_status_ns = now_ns + int(self.settings.status_poll_s * 1e9)
            try:
                bus.request_status()  # type: ignore[union-attr]
            except LINK_ERRORS:
                self._lost.set()
        self._check_stall(self.clock.now_ns())

    def _check_stall(self, t_ns: int) -> None:
        last = self._last_frame_ns
        if last is None:
            self._last_frame_ns = t_ns
            return
        silent_s = (t_ns - last) / 1e9
        if silent_s > self.settings.stall_s:
            self.counters.stall(f"no frame on {self.settings.interface} "
                                f"{self.settings.channel} for {silent_s:.0f} s")
        else:
            self.counters.unstall()

    def _connect(self) -> bool:
        try:
            bus = self._factory(self.settings, self._on_status, self._on_nak)
        except Exception as exc:  # python-can raises many kinds when a device is absent
            self.counters.disconnected(self.clock.now_ns())
            self.counters.error("open")
            delay = self._backoff.next_delay()
            self.counters.trouble(f"cannot open {self.settings.interface} "
                                  f"{self.settings.channel}: {exc}")
            log.debug("%s: retry in %.2f s", self.name, delay)
            self._stop.wait(delay)
            return False
        self.counters.fine(f"opened {self.settings.interface} {self.settings.channel}")
        self._lost.clear()
        self.bus = bus
        if self.settings.receive == "notifier":
            self._notifier = can.Notifier(bus, [_Listener(self)], timeout=RX_TIMEOUT_S)
        else:
            self._rx_stop = stop = threading.Event()
            self._rx_thread = threading.Thread(target=self._receive, args=(bus, stop),
                                               name=f"can-rx-{self.name}", daemon=True)
            self._rx_thread.start()
        self._backoff.reset()
        self._last_frame_ns = self.clock.now_ns()
        self.counters.connected_at(self.clock.now_ns(), first=not self._ever_connected)
        self._ever_connected = True
        log.info("%s: opened %s channel %s", self.name, self.settings.interface,
                 self.settings.channel)
        return True

    def _teardown(self, *, lost: bool) -> None:
        rx, bus, notifier = self._rx_thread, self.bus, self._notifier
        self._rx_thread = self._notifier = None
        self._rx_stop.set()
        if notifier is not None:
            notifier.stop(timeout=1.0)
        if rx is not None and rx is not threading.current_thread():
            rx.join(timeout=1.0)
        with self._send_lock:
            self.bus = None
        if bus is not None:
            try:
                bus.shutdown()
            except Exception as exc:  # a vanished adapter cannot be closed cleanly
                log.debug("%s: shutdown: %s", self.name, exc)
        if lost:
            t = self.clock.now_ns()
            self.counters.disconnected(t)
            self.counters.error("disconnect")
            self._stop.wait(self._backoff.next_delay())
        else:
            self.counters.disconnected(self.clock.now_ns())


# -- offline decoding --------------------------------------------------------------------

LOG_SUFFIXES = (".log", ".asc", ".blf", ".csv", ".trc")


def guess_controller(db: Database) -> str:
    """The preset whose signals a DBC has most of (for a DBC given by path)."""
    names = {f"{m.name}.{s.name}" for m in db.messages for s in m.signals}
    scores = {c: sum(v in names for v in p.values()) for c, p in PRESETS.items()}
    return max(scores, key=lambda c: scores[c])


def can_log_format(path: str | Path) -> str:
    """The python-can log format of ``path`` by its suffix (``.gz`` of a text format too);
    DecodeError naming the allowed ones."""
    p = Path(path)
    suffixes = [s.lower() for s in p.suffixes]
    fmt = suffixes[-2] if suffixes[-1:] == [".gz"] and len(suffixes) > 1 else (
        suffixes[-1] if suffixes else "")
    if fmt not in LOG_SUFFIXES:
        raise DecodeError(f"{p}: unknown CAN log format {fmt or '(no suffix)'!r}; allowed: "
                          f"{', '.join(LOG_SUFFIXES)} (text formats may end in .gz)")
    if not p.is_file():
        raise DecodeError(f"{p}: cannot read: no such file")
    return fmt


def iter_can_log(path: str | Path, extra: dict[str, Any] | None = None
                 ) -> Iterator[tuple[can.Message, CanFrame]]:
    """The frames of a python-can log file, with their messages (timestamp, channel).

    A file unreadable at its first frame is a DecodeError; one that breaks later ends the
    iteration there, noted in ``extra`` (``stopped_at_frame``) and logged.
    """
    p = Path(path)
    fmt = can_log_format(p)
    if extra is not None:
        extra["format"] = fmt
    try:
        reader = can.LogReader(str(p))
    except Exception as exc:
        raise DecodeError(f"{p}: cannot open as {fmt}: {exc}") from None
    n = 0
    try:
        for msg in reader:
            yield msg, from_message(msg)
            n += 1
    except DecodeError:
        raise
    except Exception as exc:  # python-can readers stop on the first malformed line
        if n == 0:
            raise DecodeError(f"{p}: not a readable {fmt} CAN log at frame 0: {exc}") from None
        if extra is not None:
            extra["stopped_at_frame"] = n
        log.warning("%s: unreadable after frame %d: %s", p, n, exc)
    finally:
        stop = getattr(reader, "stop", None)
        if stop is not None:
            stop()


def decode_capture(path: str | Path, dbc: str | Path | None = None,
                   base_address: int | None = None) -> tuple[list[Record], dict[str, Any]]:
    """Decode a python-can log file (``sungate decode can``): records and stats.

    Without ``dbc`` the built-in WaveSculptor22 DBC is used at ``base_address`` (default
    0x400; the driver controls stay at 0x500). With ``dbc`` frames are matched by
    that DBC's own ids unless ``base_address`` moves its lowest 32-id window there.
    """
    can_log_format(path)  # a bad name or a missing file before the DBC is loaded
    if dbc is None:
        db = load_dbc(builtin_dbc_path("wavesculptor22"))
        mc = WS22_MC_BASE if base_address is None else base_address
        id_map = id_map_for("wavesculptor22", db, builtin=True, base_address=mc,
                            dc_base_address=WS22_DC_BASE)
        controller = "wavesculptor22"
    else:
        db = load_dbc(dbc)
        controller = guess_controller(db)
        id_map = id_map_for(controller, db, builtin=False, base_address=base_address)
    smap = SignalMap.build(controller, db, {})
    decoder = MotorDecoder(db, id_map=id_map, signal_map=smap)
    records: list[Record] = []
    stats_extra: dict[str, Any] = {}
    for msg, frame in iter_can_log(path, stats_extra):
        decoder.channel = "" if msg.channel is None else str(msg.channel)
        t_ns = round(msg.timestamp * 1e9) if msg.timestamp is not None else None
        records += decoder.decode(frame, t_ns)
    if "stopped_at_frame" in stats_extra:
        decoder.counters.errors["unreadable"] += 1
    stats = decoder.counters.stats()
    stats.update(stats_extra)
    return records, stats
