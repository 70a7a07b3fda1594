"""Laps from the GPS track: crossings of a start/finish gate and what each lap cost.

A lap ends where the car passes closest to the gate point while within ``radius_m`` of it
(a line across the track, approximated by the circle it lies in; by default the
session's first position). Energy is integrated from the records (trapezoids): used from
``/power/bus`` power (U·I, eq. 15 of the paper), gained from ``/power/pv``; the twin's
error per lap compares the increments of ``/twin/energy``'s measured and twin consumed
energy over the lap. Pure functions: the API feeds them series from the store.
"""

from __future__ import annotations

import bisect
import itertools
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

EARTH_RADIUS_M = 6_371_008.8
DEFAULT_RADIUS_M = 15.0
MIN_LAP_S = 10.0  # crossings closer than this are one (GPS jitter at the gate)

Fix = tuple[int, float, float]  # (t_ns, latitude, longitude)
Sample = tuple[int, float]  # (t_ns, value)


@dataclass(frozen=True, slots=True)
class Lap:
    """One lap and its figures."""

    number: int
    start_ns: int
    end_ns: int
    time_s: float
    distance_m: float
    mean_speed_kmh: float
    energy_used_kwh: float | None
    energy_gained_kwh: float | None
    twin_error_pct: float | None

    def to_obj(self) -> dict[str, Any]:
        """JSON form."""
        return asdict(self)


def distance_m(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    """Great-circle distance (haversine)."""
    p1, p2 = math.radians(lat1), math.radians(lat2)
    dp, dl = p2 - p1, math.radians(lon2 - lon1)
    a = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    return 2 * EARTH_RADIUS_M * math.asin(min(1.0, math.sqrt(a)))


def crossings(fixes: Sequence[Fix], gate: tuple[float, float],
              radius_m: float = DEFAULT_RADIUS_M, min_lap_s: float = MIN_LAP_S) -> list[int]:
    """Times the car passed the gate: the closest fix of each visit inside the circle (a
    session that starts inside it passes at its start)."""
    out: list[int] = []
    inside = False
    best: tuple[float, int] | None = None
    for t, lat, lon in fixes:
        d = distance_m(lat, lon, *gate)
        if d < radius_m:
            inside = True
            if best is None or d < best[0]:
                best = (d, t)
        elif inside:
            inside = False
            assert best is not None
            if not out or best[1] - out[-1] >= min_lap_s * 1e9:
                out.append(best[1])
            best = None
    # the data ends inside the gate, past the closest point: that pass counts
    if inside and best is not None and best[1] != fixes[-1][0] and \
            (not out or best[1] - out[-1] >= min_lap_s * 1e9):
        out.append(best[1])
    return out


def integrate_kwh(samples: Sequence[Sample], start_ns: int, end_ns: int) -> float | None:
    """∫ value dt over [start, end] (W → kWh, trapezoids); None without two samples."""
    times = [t for t, _ in samples]
    i, j = bisect.bisect_left(times, start_ns), bisect.bisect_right(times, end_ns)
    part = samples[i:j]
    if len(part) < 2:
        return None
    joules = sum((t1 - t0) / 1e9 * (v0 + v1) / 2
                 for (t0, v0), (t1, v1) in itertools.pairwise(part))
    return joules / 3.6e6


def value_at(samples: Sequence[Sample], t_ns: int) -> float | None:
    """A cumulative figure at ``t_ns``, linearly interpolated (None outside the samples)."""
    times = [t for t, _ in samples]
    i = bisect.bisect_left(times, t_ns)
    if i < len(samples) and samples[i][0] == t_ns:
        return samples[i][1]
    if i == 0 or i == len(samples):
        return None
    (t0, v0), (t1, v1) = samples[i - 1], samples[i]
    return v0 + (v1 - v0) * (t_ns - t0) / (t1 - t0)


def lap_table(fixes: Sequence[Fix], bus_w: Sequence[Sample], pv_w: Sequence[Sample],
              measured_kwh: Sequence[Sample], twin_kwh: Sequence[Sample],
              gate: tuple[float, float] | None = None,
              radius_m: float = DEFAULT_RADIUS_M) -> tuple[tuple[float, float] | None,
                                                          list[Lap]]:
    """The gate used and the laps between its crossings (the first lap starts at the
    session's first fix when the gate is that fix)."""
    if not fixes:
        return gate, []
    if gate is None:
        gate = (fixes[0][1], fixes[0][2])
    marks = crossings(fixes, gate, radius_m)
    first = fixes[0]
    if distance_m(first[1], first[2], *gate) < radius_m and \
            (not marks or marks[0] - first[0] >= MIN_LAP_S * 1e9):
        marks.insert(0, first[0])  # the car started on the line
    times = [t for t, _, _ in fixes]
    laps = []
    for n, (a, b) in enumerate(itertools.pairwise(marks), start=1):
        i, j = bisect.bisect_left(times, a), bisect.bisect_right(times, b)
        path = fixes[i:j]
        dist = sum(distance_m(p[1], p[2], q[1], q[2])
                   for p, q in itertools.pairwise(path))
        secs = (b - a) / 1e9
        m0, m1 = value_at(measured_kwh, a), value_at(measured_kwh, b)
        w0, w1 = value_at(twin_kwh, a), value_at(twin_kwh, b)
        err = None
        if None not in (m0, m1, w0, w1):
            dm, dw = m1 - m0, w1 - w0  # type: ignore[operator]
            err = (dw - dm) / dm * 100.0 if abs(dm) > 1e-9 else None
        laps.append(Lap(n, a, b, secs, dist, dist / secs * 3.6 if secs > 0 else 0.0,
                        integrate_kwh(bus_w, a, b), integrate_kwh(pv_w, a, b), err))
    return gate, laps
