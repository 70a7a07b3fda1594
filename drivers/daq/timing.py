"""Sample index → host time for a device on its own clock, one segment at a time.

docs/TIME.md, "Sample index to time": within a segment of uninterrupted acquisition
``t(k) = a + b·k``.
Each block read gives a point (index of its last scan, arrival time); arrivals are
never early (latency ≥ 0), so the lower envelope (convex hull) of the points bounds the
line from above and approaches the minimum-latency line. The slope starts at the
nominal ``1 / f_actual`` and is taken from the hull once a segment spans
``min_fit_span_s`` (tracking the oscillator's ppm error), within ``max_rate_error``.

Published times must stay monotonic and evenly spaced although the estimate moves as
better (lower-latency) points arrive, so the published line is continuous from block to
block and steers towards the estimate with a period bounded to ``1 ± max_slew`` of the
estimated one. Anything that breaks continuity (overrun, counter gap, restart,
reconnect) starts a new segment with a new id.
"""

from __future__ import annotations

import itertools
import logging
from dataclasses import dataclass, field

log = logging.getLogger(__name__)

NS_PER_S = 1_000_000_000


@dataclass(frozen=True, slots=True)
class BlockTimes:
    """Times of one block's scans: scan i is at ``t0_ns + i · period_ns`` (host ns)."""

    segment: int
    t0_ns: int
    period_ns: float

    def at(self, i: float) -> int:
        """Time of scan ``i`` of the block (fractional ``i`` for window centres)."""
        return self.t0_ns + round(i * self.period_ns)


@dataclass(slots=True)
class _Segment:
    """One segment's points (relative to its origin) and what was published."""

    id: int
    k0: int
    t_origin_ns: int | None = None
    hull: list[tuple[float, float]] = field(default_factory=list)  # lower hull, x ascending
    x_first: float | None = None
    x_last: float = 0.0
    next_k: int | None = None
    next_t: float = 0.0
    last_period: float = 0.0


class ScanTimeline:
    """Places blocks of scans on the host clock; one instance per device."""

    def __init__(self, rate_hz: float, *, max_slew: float = 2e-3, min_fit_span_s: float = 10.0,
                 max_rate_error: float = 1e-3, max_hull: int = 64) -> None:
        if not rate_hz > 0:
            raise ValueError(f"rate must be > 0, got {rate_hz!r}")
        self.nominal_period_ns = NS_PER_S / rate_hz
        self.max_slew = max_slew
        self.min_fit_span_s = min_fit_span_s
        self.max_rate_error = max_rate_error
        self.max_hull = max_hull
        self.segment_id = 0
        self._seg: _Segment | None = None
        self._last_published_ns: float | None = None

    def set_rate(self, rate_hz: float) -> None:
        """The actual rate of a (re)started scan; call before its first segment."""
        if not rate_hz > 0:
            raise ValueError(f"rate must be > 0, got {rate_hz!r}")
        self.nominal_period_ns = NS_PER_S / rate_hz

    def new_segment(self, first_index: int) -> int:
        """Start a segment whose first scan is ``first_index``; return its id."""
        self.segment_id += 1
        self._seg = _Segment(self.segment_id, first_index)
        return self.segment_id

    @property
    def segment(self) -> int:
        """The current segment id (0 before the first)."""
        return self._seg.id if self._seg is not None else 0

    @property
    def expected_index(self) -> int | None:
        """The index the next block must start at to continue the segment."""
        return self._seg.next_k if self._seg is not None else None

    def place(self, first_index: int, n_scans: int, arrival_ns: int) -> BlockTimes:
        """Times for scans ``first_index .. first_index + n − 1`` that arrived at ``arrival_ns``.

        The block must continue the current segment (the caller starts a new segment on
        any gap).
        """
        seg = self._seg
        if seg is None:
            seg = self._seg = _Segment(self.segment_id + 1, first_index)
            self.segment_id = seg.id
        if seg.next_k is not None and first_index != seg.next_k:
            raise ValueError(f"block at scan {first_index} does not continue the segment "
                             f"(expected {seg.next_k}); start a new segment first")
        if seg.t_origin_ns is None:
            seg.t_origin_ns = arrival_ns
        self._observe(seg, float(first_index + n_scans - 1 - seg.k0),
                      float(arrival_ns - seg.t_origin_ns))
        a, b = self._estimate(seg)
        lo, hi = b * (1 - self.max_slew), b * (1 + self.max_slew)
        if seg.next_k is None:
            t0 = seg.t_origin_ns + a + b * (first_index - seg.k0)
            if self._last_published_ns is not None:  # monotonic across segments too
                t0 = max(t0, self._last_published_ns + lo)
            period = b
        else:
            t0 = seg.next_t
            target = seg.t_origin_ns + a + b * (first_index + n_scans - seg.k0)
            period = min(hi, max(lo, (target - t0) / n_scans))
        seg.next_k = first_index + n_scans
        seg.next_t = t0 + period * n_scans
        seg.last_period = period
        self._last_published_ns = t0 + period * (n_scans - 1)
        return BlockTimes(seg.id, round(t0), period)

    def estimate(self) -> tuple[float, float] | None:
        """(offset ns of scan k0 on the host clock, period ns) of the current segment."""
        seg = self._seg
        if seg is None or seg.t_origin_ns is None:
            return None
        a, b = self._estimate(seg)
        return seg.t_origin_ns + a, b

    def rate_error_ppm(self) -> float:
        """The fitted period's deviation from nominal, in ppm (0 until the span allows)."""
        seg = self._seg
        if seg is None or not seg.hull:
            return 0.0
        _a, b = self._estimate(seg)
        return (b / self.nominal_period_ns - 1.0) * 1e6

    # -- the lower envelope ------------------------------------------------------------

    def _observe(self, seg: _Segment, x: float, y: float) -> None:
        if seg.x_first is None:
            seg.x_first = x
        seg.x_last = x
        hull = seg.hull
        # Andrew's monotone chain, lower hull: pop points that lie on or above the chord.
        while len(hull) >= 2:
            (x1, y1), (x2, y2) = hull[-2], hull[-1]
            if (x2 - x1) * (y - y1) - (y2 - y1) * (x - x1) <= 0:
                hull.pop()
            else:
                break
        if hull and hull[-1][0] == x:  # same index again: keep the earlier arrival
            if y < hull[-1][1]:
                hull[-1] = (x, y)
        else:
            hull.append((x, y))
        if len(hull) > self.max_hull:
            del hull[0]

    def _estimate(self, seg: _Segment) -> tuple[float, float]:
        """(a, b): scan k is at ``t_origin + a + b·(k − k0)``."""
        b0 = self.nominal_period_ns
        b = b0
        hull = seg.hull
        span_scans = self.min_fit_span_s * NS_PER_S / b0
        if len(hull) >= 2 and hull[-1][0] - hull[0][0] >= span_scans:
            # The hull edge under the middle of the data: the minimum-latency line there.
            centre = ((seg.x_first or 0.0) + seg.x_last) / 2
            edge = next(((p, q) for p, q in itertools.pairwise(hull)
                         if q[0] >= centre), (hull[-2], hull[-1]))
            (x1, y1), (x2, y2) = edge
            slope = (y2 - y1) / (x2 - x1)
            if abs(slope / b0 - 1.0) <= self.max_rate_error:
                b = slope
        a = min(y - b * x for x, y in hull) if hull else 0.0
        return a, b
