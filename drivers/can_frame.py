"""One classic CAN frame as a value, its python-can conversion and the SocketCAN error classes.

:class:`CanFrame` is what the sans-IO parts (LAWICEL codec, DBC decoder, emulator device
models) exchange; :func:`from_message` / :func:`to_message` are the only places that know
python-can's ``Message``. Error frames follow the SocketCAN layout (``linux/can/error.h``):
the error class is in the identifier bits, details in the data bytes. python-can keeps
that layout on ``socketcan`` and the project's emulators use it on ``virtual`` too.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import can

from gateway.core.slots import slot_setter

MAX_STD_ID = 0x7FF
MAX_EXT_ID = 0x1FFF_FFFF
MAX_DLC = 8

# SocketCAN error classes (identifier bits of an error frame).
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
# data[1] of a CAN_ERR_CRTL frame: controller state.
CAN_ERR_CRTL_RX_OVERFLOW = 0x01
CAN_ERR_CRTL_TX_OVERFLOW = 0x02
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_CRTL_TX_WARNING = 0x08
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_ACTIVE = 0x40


@dataclass(frozen=True, slots=True, init=False)
class CanFrame:
    """A classic CAN frame: data frame, remote request (``remote``) or error frame.

    ``dlc`` defaults to ``len(data)``; a remote frame carries a DLC but no data.
    """

    arbitration_id: int
    data: bytes = b""
    extended: bool = False
    remote: bool = False
    error: bool = False
    dlc: int = field(default=-1)

    def __init__(self, arbitration_id: int, data: bytes = b"", extended: bool = False,
                 remote: bool = False, error: bool = False, dlc: int = -1) -> None:
        limit = MAX_EXT_ID if extended else MAX_STD_ID
        if not 0 <= arbitration_id <= limit:
            raise ValueError(f"CAN id 0x{arbitration_id:X} out of range (max 0x{limit:X})")
        if len(data) > MAX_DLC:
            raise ValueError(f"{len(data)} data bytes; classic CAN carries at most 8")
        if dlc < 0:
            dlc = len(data)
        elif dlc > MAX_DLC:
            raise ValueError(f"DLC {dlc} out of range 0..8")
        if remote and data:
            raise ValueError("a remote frame carries no data")
        # The slots' own setters: a third of the cost of frozen-dataclass assignment
        # (one frame per received CAN frame).
        _SET_ID(self, arbitration_id)
        _SET_DATA(self, data)
        _SET_EXTENDED(self, extended)
        _SET_REMOTE(self, remote)
        _SET_ERROR(self, error)
        _SET_DLC(self, dlc)

    @property
    def key(self) -> int:
        """A lookup key unique over standard and extended ids."""
        return self.arbitration_id | (1 << 29) if self.extended else self.arbitration_id


_SET_ID = slot_setter(CanFrame, "arbitration_id")
_SET_DATA = slot_setter(CanFrame, "data")
_SET_EXTENDED = slot_setter(CanFrame, "extended")
_SET_REMOTE = slot_setter(CanFrame, "remote")
_SET_ERROR = slot_setter(CanFrame, "error")
_SET_DLC = slot_setter(CanFrame, "dlc")


class FrameMessage(can.Message):
    """A python-can message that also carries the :class:`CanFrame` it was built from, so
    :func:`from_message` returns that frame instead of building another (the slcan
    reader makes these; nobody may change one afterwards). Copies are plain messages."""

    __slots__ = ("frame",)
    frame: CanFrame


def frame_message(frame: CanFrame, *, timestamp: float = 0.0, channel: str | int | None = None
                  ) -> FrameMessage:
    """:func:`to_message` that keeps ``frame`` on the message (see :class:`FrameMessage`)."""
    msg = FrameMessage(arbitration_id=frame.arbitration_id, is_extended_id=frame.extended,
                       is_remote_frame=frame.remote, is_error_frame=frame.error,
                       dlc=frame.dlc, data=None if frame.remote else frame.data,
                       timestamp=timestamp, channel=channel)
    msg.frame = frame
    return msg



def from_message(msg: can.Message) -> CanFrame:
    """A python-can message as a :class:`CanFrame` (CAN FD payloads are cut to 8 bytes)."""
    if type(msg) is FrameMessage:
        return msg.frame
    data = b"" if msg.is_remote_frame else bytes(msg.data[:MAX_DLC])
    extended = bool(msg.is_extended_id)
    ident = msg.arbitration_id & (MAX_EXT_ID if extended else MAX_STD_ID)
    dlc = min(msg.dlc, MAX_DLC) if msg.is_remote_frame else len(data)
    return CanFrame(ident, data, extended, bool(msg.is_remote_frame), bool(msg.is_error_frame),
                    dlc)


def to_message(frame: CanFrame, *, timestamp: float = 0.0, channel: str | int | None = None
               ) -> can.Message:
    """The python-can message for ``frame``.

    ``is_extended_id`` is set explicitly: python-can defaults to True (docs/devices/can.md,
    "python-can virtual interface").
    """
    return can.Message(arbitration_id=frame.arbitration_id, is_extended_id=frame.extended,
                       is_remote_frame=frame.remote, is_error_frame=frame.error,
                       dlc=frame.dlc, data=None if frame.remote else frame.data,
                       timestamp=timestamp, channel=channel)


def error_frame(error_class: int, data: bytes = bytes(8)) -> CanFrame:
    """A SocketCAN-style error frame of ``error_class`` (CAN_ERR_* bits)."""
    return CanFrame(error_class, data, extended=error_class > MAX_STD_ID, error=True)


def error_kinds(frame: CanFrame) -> tuple[str, ...]:
    """What an error frame reports: ``bus_off``, ``error_passive``, ``error_warning``,
    ``bus_error``, ``restarted``, ``overflow``, ... (SocketCAN classes)."""
    cls = frame.arbitration_id
    ctrl = frame.data[1] if len(frame.data) > 1 else 0
    kinds: list[str] = []
    if cls & CAN_ERR_BUSOFF:
        kinds.append("bus_off")
    if cls & CAN_ERR_CRTL:
        if ctrl & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE):
            kinds.append("error_passive")
        if ctrl & (CAN_ERR_CRTL_RX_WARNING | CAN_ERR_CRTL_TX_WARNING):
            kinds.append("error_warning")
        if ctrl & (CAN_ERR_CRTL_RX_OVERFLOW | CAN_ERR_CRTL_TX_OVERFLOW):
            kinds.append("overflow")
        if ctrl & CAN_ERR_CRTL_ACTIVE:
            kinds.append("error_active")
    if cls & (CAN_ERR_PROT | CAN_ERR_BUSERROR | CAN_ERR_ACK | CAN_ERR_TRX):
        kinds.append("bus_error")
    if cls & CAN_ERR_LOSTARB:
        kinds.append("arbitration_lost")
    if cls & CAN_ERR_TX_TIMEOUT:
        kinds.append("tx_timeout")
    if cls & CAN_ERR_RESTARTED:
        kinds.append("restarted")
    return tuple(kinds) or ("unspecified",)
