"""The plant's track as lookup tables along the lap: curvature, heading, grade, shade.

The geometry is :class:`firmware_mocks.trajectory.OvalTrack` (two straights, two
semicircles, counter-clockwise laps). The per-step loop reads plain lists indexed by
``int(s_lap / ds)``, so a position costs one multiply and one list read.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from firmware_mocks.scenario import DriverConfig, TrackConfig
from firmware_mocks.trajectory import OvalTrack

SHADE_EDGE_M = 2.0  # penumbra: shade ramps in over this distance
BEND_PREVIEW_M = 12.0  # the driver eases off this far before a bend


@dataclass(frozen=True, slots=True)
class TrackTables:
    """Per-bin values over one lap; bin ``i`` covers ``[i·ds, (i+1)·ds)``."""

    oval: OvalTrack
    ds_m: float
    curvature: np.ndarray  # 1/m, left turn positive
    heading_deg: np.ndarray
    grade: np.ndarray  # dz/ds
    elevation_m: np.ndarray  # relative to the origin's altitude
    shade: np.ndarray  # irradiance multiplier
    bend_speed: np.ndarray  # the driver's target multiplier

    @property
    def n(self) -> int:
        """Number of bins per lap."""
        return len(self.curvature)

    def index(self, s_m: np.ndarray) -> np.ndarray:
        """Bin index of each distance driven."""
        return (np.mod(s_m, self.oval.length_m) / self.ds_m).astype(np.int64) % self.n


def build_track(track: TrackConfig, driver: DriverConfig) -> TrackTables:
    """Tables for ``track``; bins of ≤ 5 cm (coarser only on very long tracks)."""
    oval = OvalTrack(length_m=track.length_m, curve_radius_m=track.curve_radius_m,
                     origin_lat=track.origin_lat, origin_lon=track.origin_lon)
    length = track.length_m
    n = max(math.ceil(length / 0.05), 1)
    n = min(n, 400_000)
    ds = length / n
    s = (np.arange(n) + 0.5) * ds
    poses = [oval.pose(x) for x in s]
    heading = np.array([p[2] for p in poses])
    kappa = np.array([p[3] for p in poses])
    phase = 2 * math.pi * s / length
    elevation = track.undulation_m * np.sin(phase)
    grade = track.undulation_m * 2 * math.pi / length * np.cos(phase)
    shade = np.ones(n)
    for z in track.shade:
        # Trapezoid: full shade inside, linear penumbra of SHADE_EDGE_M at both ends.
        edge = min(SHADE_EDGE_M, (z.end_m - z.start_m) / 2)
        depth = np.clip(np.minimum(s - z.start_m, z.end_m - s) / edge, 0.0, 1.0)
        shade *= 1.0 - (1.0 - z.factor) * depth
    in_bend = (kappa > 0).astype(float)
    shift = round(BEND_PREVIEW_M / ds)
    ahead = np.maximum(in_bend, np.roll(in_bend, -shift))  # eases off before the bend
    win = max(1, round(BEND_PREVIEW_M / ds))
    kernel = np.ones(win) / win
    padded = np.concatenate([ahead[-win:], ahead, ahead[:win]])
    smooth = np.convolve(padded, kernel, mode="same")[win:win + n]
    bend_speed = 1.0 - driver.bend_slowdown * smooth
    return TrackTables(oval, ds, kappa, heading, grade, elevation, shade, bend_speed)
