"""Longitudinal road load plus cornering: the part CarSim played in the paper.

F = ½ρ·C_dA·v_air² + C_rr·m·g·cos θ + m·g·sin θ + δ·m·a + F_stray + F_corner, with
F_corner = m·a_lat²/(c_α·g) the tyre slip drag of a lateral acceleration a_lat = v·ψ̇
(docs/TWIN.md, "The models, and what the paper left open", **Load**).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

G_M_S2 = 9.80665
RHO_AIR_KG_M3 = 1.2


@dataclass(frozen=True, slots=True)
class RoadLoadParams:
    """The car as the load model sees it. ``crr`` is the *effective* track value (B.1)."""

    mass_kg: float = 600.0
    cda_m2: float = 0.16 * 1.45
    crr: float = 0.025
    rotating_mass_factor: float = 1.03
    stray_n: float = 0.0
    cornering_stiffness_per_rad: float = 10.0  # C_α/F_z; passenger-car value (C.2)
    rho_kg_m3: float = RHO_AIR_KG_M3
    g_m_s2: float = G_M_S2


@dataclass(frozen=True, slots=True)
class LoadBreakdown:
    """Each resistive force in N, and their sum (the tractive force the wheels must give)."""

    aero_n: float
    roll_n: float
    grade_n: float
    accel_n: float
    stray_n: float
    corner_n: float

    @property
    def total_n(self) -> float:
        """Sum of all terms."""
        return (self.aero_n + self.roll_n + self.grade_n + self.accel_n + self.stray_n
                + self.corner_n)


def aero_force_n(speed_m_s: float, headwind_m_s: float, cda_m2: float,
                 rho_kg_m3: float = RHO_AIR_KG_M3) -> float:
    """½ρC_dA·(v + w)·|v + w| (a tailwind faster than the car pushes)."""
    v_air = speed_m_s + headwind_m_s
    return 0.5 * rho_kg_m3 * cda_m2 * v_air * abs(v_air)


def aero_force_oval_n(speed_m_s: float, wind_m_s: float, cda_m2: float,
                      rho_kg_m3: float = RHO_AIR_KG_M3) -> float:
    """Drag averaged over all wind directions: ½ρC_dA·(v² + w²/2).

    A sensor that gives wind speed but no direction, on a closed track where the car's
    heading turns through 360° each lap, sees ⟨(v + w·cos φ)²⟩ = v² + w²/2.
    """
    return 0.5 * rho_kg_m3 * cda_m2 * (speed_m_s * speed_m_s + 0.5 * wind_m_s * wind_m_s)


def rolling_force_n(mass_kg: float, crr: float, grade_rad: float = 0.0,
                    g_m_s2: float = G_M_S2) -> float:
    """C_rr·m·g·cos θ."""
    return crr * mass_kg * g_m_s2 * math.cos(grade_rad)


def grade_force_n(mass_kg: float, grade_rad: float, g_m_s2: float = G_M_S2) -> float:
    """m·g·sin θ (positive uphill)."""
    return mass_kg * g_m_s2 * math.sin(grade_rad)


def accel_force_n(mass_kg: float, accel_m_s2: float, rotating_mass_factor: float = 1.0) -> float:
    """δ·m·a."""
    return rotating_mass_factor * mass_kg * accel_m_s2


def cornering_force_n(mass_kg: float, speed_m_s: float, yaw_rate_rad_s: float,
                      cornering_stiffness_per_rad: float = 10.0,
                      g_m_s2: float = G_M_S2) -> float:
    """Induced tyre drag in a curve: F_y·α with F_y = m·v·ψ̇ and α = a_lat/(c_α·g) (C.2)."""
    a_lat = speed_m_s * yaw_rate_rad_s
    return mass_kg * a_lat * a_lat / (cornering_stiffness_per_rad * g_m_s2)


def curvature_from_points(p1: tuple[float, float], p2: tuple[float, float],
                          p3: tuple[float, float]) -> float:
    """1/R of the circle through three planar points (m); 0 when they are collinear."""
    ax, ay = p1
    bx, by = p2
    cx, cy = p3
    ab = math.hypot(bx - ax, by - ay)
    bc = math.hypot(cx - bx, cy - by)
    ca = math.hypot(ax - cx, ay - cy)
    cross = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
    denom = ab * bc * ca
    if denom <= 1e-12:
        return 0.0
    return 2.0 * abs(cross) / denom


def grade_from_altitude(d_altitude_m: float, d_distance_m: float) -> float:
    """θ = atan(Δh/Δs); 0 when the car did not move."""
    if d_distance_m <= 0.1:
        return 0.0
    return math.atan2(d_altitude_m, d_distance_m)


def road_load(params: RoadLoadParams, speed_m_s: float, accel_m_s2: float = 0.0,
              grade_rad: float = 0.0, wind_m_s: float = 0.0, yaw_rate_rad_s: float = 0.0,
              *, wind_is_headwind: bool = False) -> LoadBreakdown:
    """All terms at one instant; ``wind_is_headwind`` picks the directional drag law."""
    p = params
    if wind_is_headwind:
        aero = aero_force_n(speed_m_s, wind_m_s, p.cda_m2, p.rho_kg_m3)
    else:
        aero = aero_force_oval_n(speed_m_s, wind_m_s, p.cda_m2, p.rho_kg_m3)
    moving = speed_m_s > 0.05
    roll = rolling_force_n(p.mass_kg, p.crr, grade_rad, p.g_m_s2) if moving else 0.0
    return LoadBreakdown(
        aero_n=aero if moving else 0.0,
        roll_n=roll,
        grade_n=grade_force_n(p.mass_kg, grade_rad, p.g_m_s2),
        accel_n=accel_force_n(p.mass_kg, accel_m_s2, p.rotating_mass_factor),
        stray_n=p.stray_n if moving else 0.0,
        corner_n=cornering_force_n(p.mass_kg, speed_m_s, yaw_rate_rad_s,
                                   p.cornering_stiffness_per_rad, p.g_m_s2),
    )
