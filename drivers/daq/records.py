"""DAQ blocks → sungate records: ``/daq/volts`` for every scan, engineering topics as means.

Engineering values come from the channel map (drivers/daq/sensors.py); each configured
(topic, field) is published as the mean over a window of ``rate / publish_hz`` scans,
stamped at the window's centre. Derived fields (bus and PV power, irradiance) are
computed per scan before averaging. A field whose window held any out-of-range scan is
named in the record's ``out_of_range`` list; its value is never clipped.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from drivers.daq.api import Block
from drivers.daq.sensors import ChannelMap, Scaled
from drivers.daq.timing import BlockTimes
from gateway.core.record import Record

log = logging.getLogger(__name__)

TOPIC_VOLTS = "/daq/volts"
ENGINEERING_TOPICS = ("/power/bus", "/power/pv", "/env/light", "/env/temperature",
                      "/env/wind", "/tire/pressure")
#: Fields the driver computes itself (a channel cannot feed them directly).
DERIVED_FIELDS = ("power_w", "irradiance_w_m2")
#: Fields beyond the catalogue's that a channel may feed.
EXTRA_FIELDS: dict[str, list[str]] = {"/env/temperature": ["array_celsius"]}
VOLTS_DECIMALS = 6  # 1 µV: far below the 153 µV LSB of 16 bits on ±5 V


@dataclass(frozen=True, slots=True)
class Derived:
    """A field computed per scan as the product of two configured fields."""

    topic: str
    field: str
    left: tuple[str, str]
    right: tuple[str, str]


#: Power from voltage × current; PV power uses the bus voltage (the PV current is
#: measured on the bus side of the MPPT in the reference car).
DERIVED: tuple[Derived, ...] = (
    Derived("/power/bus", "power_w", ("/power/bus", "voltage_v"), ("/power/bus", "current_a")),
    Derived("/power/pv", "power_w", ("/power/bus", "voltage_v"), ("/power/pv", "current_a")),
)


@dataclass(frozen=True, slots=True)
class _TopicPlan:
    """Which columns feed which fields of one topic."""

    topic: str
    fields: tuple[tuple[str, int], ...]  # (field, column)
    derived: tuple[tuple[str, int, tuple[int, int]], ...]  # (field, product index, columns)
    ratios: tuple[tuple[str, int, float], ...]  # (field, column, divisor): irradiance


class RecordBuilder:
    """Turns converted blocks into records; holds the open averaging window."""

    def __init__(self, channels: ChannelMap, *, publish_hz: float | None = 10.0,
                 rate_hz: float = 200.0) -> None:
        self.channels = channels
        self.publish_hz = publish_hz
        self.names = list(channels.names)
        self.inputs = [c.ai for c in channels.channels]
        where = {(c.topic, c.field): i for i, c in enumerate(channels.channels) if c.topic}
        self._products: list[tuple[int, int]] = []
        plans = []
        for topic in dict.fromkeys(c.topic for c in channels.channels if c.topic):
            fields = tuple((f, col) for (t, f), col in where.items() if t == topic)
            derived = []
            for d in DERIVED:
                if d.topic == topic and d.left in where and d.right in where:
                    derived.append((d.field, len(self._products), (where[d.left], where[d.right])))
                    self._products.append((where[d.left], where[d.right]))
            ratios = []
            for _f, col in fields:
                sensor = channels.channels[col].sensor
                if isinstance(sensor, Scaled) and sensor.lux_per_w_m2:  # light → W/m²
                    ratios.append(("irradiance_w_m2", col, sensor.lux_per_w_m2))
            plans.append(_TopicPlan(topic, fields, tuple(derived), tuple(ratios)))
        self._plans = tuple(plans)
        self.window = 1
        self.set_rate(rate_hz)
        self._reset()

    def set_rate(self, rate_hz: float) -> None:
        """The actual scan rate: sets the averaging window (at least one scan)."""
        self.rate_hz = rate_hz
        self.window = 1 if not self.publish_hz else max(1, round(rate_hz / self.publish_hz))

    def _reset(self) -> None:
        n_ch = len(self.names)
        self._sum = np.zeros(n_ch)
        self._psum = np.zeros(len(self._products))
        self._bad = np.zeros(n_ch, dtype=bool)
        self._n = 0
        self._t_first: int | None = None
        self._t_last: int | None = None
        self._segment = 0

    # -- raw volts ---------------------------------------------------------------------

    def volts_record(self, block: Block, times: BlockTimes | None, segment: int,
                     recv_ns: int | None, rate_hz: float | None) -> Record:
        """The block as recorded: every scan's volts, its first index, times and segment."""
        data = {
            "first_index": block.first_index,
            "rate_hz": rate_hz,
            "channels": self.names,
            "ai": self.inputs,
            "volts": np.round(block.volts, VOLTS_DECIMALS).tolist(),
            "segment": segment,
            "run": block.run,
            "t0_ns": times.t0_ns if times else None,
            "period_ns": times.period_ns if times else None,
        }
        t = times.t0_ns if times else None
        return Record(TOPIC_VOLTS, t, data, recv_ns if recv_ns is not None else t)

    # -- engineering topics ------------------------------------------------------------

    def add(self, values: np.ndarray, bad: np.ndarray, times: BlockTimes | None, segment: int,
            recv_ns: int | None) -> list[Record]:
        """Accumulate one block's converted values; return the windows it completed."""
        if not self._plans:
            return []
        out = self.flush(recv_ns) if self._n and segment != self._segment else []
        self._segment = segment
        n = values.shape[0]
        prods = (np.stack([values[:, a] * values[:, b] for a, b in self._products], axis=1)
                 if self._products else None)
        i = 0
        while i < n:
            take = min(n - i, self.window - self._n)
            part = slice(i, i + take)
            self._sum += values[part].sum(axis=0)
            if prods is not None:
                self._psum += prods[part].sum(axis=0)
            self._bad |= bad[part].any(axis=0)
            if times is not None:
                if self._n == 0:
                    self._t_first = times.at(i)
                self._t_last = times.at(i + take - 1)
            self._n += take
            i += take
            if self._n >= self.window:
                out += self._emit(recv_ns)
        return out

    def flush(self, recv_ns: int | None = None) -> list[Record]:
        """Publish the open (partial) window, e.g. at the end of a segment."""
        return self._emit(recv_ns) if self._n else []

    def _emit(self, recv_ns: int | None) -> list[Record]:
        n = self._n
        mean = self._sum / n
        pmean = self._psum / n
        bad = self._bad
        t = None
        if self._t_first is not None and self._t_last is not None:
            t = (self._t_first + self._t_last) // 2
        out = []
        for plan in self._plans:
            data: dict[str, object] = {}
            flagged: list[str] = []
            for f, col in plan.fields:
                data[f] = float(mean[col])
                if bad[col]:
                    flagged.append(f)
            for f, k, (a, b) in plan.derived:
                data[f] = float(pmean[k])
                if bad[a] or bad[b]:
                    flagged.append(f)
            for f, col, divisor in plan.ratios:
                data[f] = float(mean[col] / divisor)
                if bad[col]:
                    flagged.append(f)
            data["segment"] = self._segment
            data["out_of_range"] = flagged
            out.append(Record(plan.topic, t, data, recv_ns if recv_ns is not None else t))
        segment = self._segment
        self._reset()
        self._segment = segment
        return out

    @property
    def topics(self) -> Sequence[str]:
        """The engineering topics this map publishes."""
        return tuple(p.topic for p in self._plans)
