"""Fault injection for emulators: corrupted bytes, stalls, unplug and replug, on a schedule."""

from __future__ import annotations

import random
from dataclasses import dataclass

from gateway.core.errors import ConfigError

KINDS = ("corrupt", "stall", "unplug", "error_frames", "bus_off",
         "drop_blocks", "bad_crc", "overrun")  # the last three: the DAQ's data blocks


@dataclass(frozen=True, slots=True)
class Fault:
    """``kind`` active from ``start_s`` for ``duration_s`` of simulation time.

    For ``corrupt``, ``rate`` is the probability that a byte gets one bit flipped; for
    ``error_frames`` (CAN) the probability that a frame is hit by a bus error.
    """

    kind: str
    start_s: float
    duration_s: float
    rate: float = 0.01

    def active(self, t_s: float) -> bool:
        """True while the fault is on at simulation time ``t_s``."""
        return self.start_s <= t_s < self.start_s + self.duration_s

    @classmethod
    def parse(cls, text: str) -> Fault:
        """Parse ``KIND@START+DURATION[:RATE]``, e.g. ``unplug@3+2`` or ``corrupt@0+60:0.001``."""
        try:
            kind, rest = text.split("@", 1)
            span, _, rate = rest.partition(":")
            start, duration = span.split("+", 1)
            fault = cls(kind.strip(), float(start), float(duration), float(rate) if rate else 0.01)
        except ValueError:
            raise ConfigError(
                f"bad fault {text!r}: expected KIND@START+DURATION[:RATE], e.g. unplug@3+2"
            ) from None
        if fault.kind not in KINDS:
            raise ConfigError(f"bad fault kind {fault.kind!r}: allowed {', '.join(KINDS)}")
        if fault.duration_s <= 0 or fault.start_s < 0 or not 0 <= fault.rate <= 1:
            raise ConfigError(f"bad fault {text!r}: need START >= 0, DURATION > 0, 0 <= RATE <= 1")
        return fault


@dataclass(frozen=True, slots=True)
class FaultSchedule:
    """The faults of one emulator."""

    faults: tuple[Fault, ...] = ()

    def active(self, kind: str, t_s: float) -> Fault | None:
        """The first ``kind`` fault active at ``t_s``, if any."""
        for f in self.faults:
            if f.kind == kind and f.active(t_s):
                return f
        return None

    def corrupt(self, data: bytes, t_s: float, rng: random.Random) -> bytes:
        """``data`` with bits flipped at the active corruption rate."""
        fault = self.active("corrupt", t_s)
        if fault is None or not data:
            return data
        out = bytearray(data)
        for i in range(len(out)):
            if rng.random() < fault.rate:
                out[i] ^= 1 << rng.randrange(8)
        return bytes(out)
