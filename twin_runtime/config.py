"""TwinConfig: the car as its team knows it (defaults = the paper's reference car)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, fields

from twin_runtime.adaptation import AdaptationConfig
from twin_runtime.battery import CELL_OCV_TABLES, EcmParams, capacity_ah
from twin_runtime.load import RoadLoadParams

CLIPPED_POLICIES = ("pv", "hold")
_OPTIONAL_INTS = ("battery_series_cells",)


@dataclass(frozen=True, slots=True)
class TwinConfig:
    """Vehicle, array, battery and twin-runtime settings.

    ``crr`` is the effective track value that seeds the lumped road load (B.1: ≈ 0.025 on
    the paper's athletics track). ``clipped_irradiance`` says what the twin does while the
    lux sensor is saturated: ``"pv"`` infers irradiance from the last measured array power
    (the array as its own sensor), ``"hold"`` holds the last calibrated estimate.
    ``battery_series_cells`` and ``battery_capacity_ah`` are the pack as built (cells in
    series, rated Ah) and ``battery_cell`` its cell's OCV curve (``battery.CELL_OCV_TABLES``);
    without them the pack is guessed from ``battery_kwh`` at ``battery_nominal_v``.
    ``learner_stale_s``: a learner that accepted nothing for this long while driving is a
    warning in /twin/params. The road-load learner skips a full-torque ramp: a measured
    torque above ``road_load_torque_gate`` × rated while accelerating faster than
    ``ramp_accel_m_s2``; ``torque_loss_at_start`` lets k learn from the first interval
    instead of after the first 60 (an experiment; off).
    """

    mass_kg: float = 600.0
    cd: float = 0.16
    frontal_area_m2: float = 1.45
    crr: float = 0.025
    wheel_radius_m: float = 0.28
    rotating_mass_factor: float = 1.03
    cornering_stiffness_per_rad: float = 10.0
    motor_max_torque_nm: float = 80.0
    regen: bool = False
    pv_area_m2: float = 5.0
    pv_strings: int = 3
    pv_system_efficiency: float = 0.95
    array_time_constant_s: float = 150.0
    lux_per_w_m2: float = 110.0
    lux_clip: float = 65535.0
    bus_current_max_a: float = 50.0
    clipped_irradiance: str = "pv"
    battery_kwh: float = 20.0
    battery_nominal_v: float = 96.0
    battery_series_cells: int | None = None
    battery_capacity_ah: float | None = None
    battery_cell: str = "generic"
    initial_soc: float | None = None
    aux_power_w: float = 60.0
    step_s: float = 1.0
    warmup_s: float = 300.0
    params_period_s: float = 10.0
    wind_is_headwind: bool = False
    adapt_road_load: bool = True
    adapt_lux: bool = True
    adapt_resistance: bool = True
    adapt_aux: bool = True
    soc_ocv_correction: bool = True
    road_load_torque_gate: float = 0.9
    ramp_accel_m_s2: float = 0.1
    torque_loss_at_start: bool = False
    forgetting: float = 0.998
    learner_stale_s: float = 300.0

    def __post_init__(self) -> None:
        positive = ("mass_kg", "cd", "frontal_area_m2", "wheel_radius_m", "motor_max_torque_nm",
                    "pv_area_m2", "pv_system_efficiency", "array_time_constant_s",
                    "lux_per_w_m2", "lux_clip", "bus_current_max_a",
                    "battery_kwh", "battery_nominal_v", "step_s", "params_period_s")
        bad = [n for n in positive
               if not (getattr(self, n) > 0 and math.isfinite(getattr(self, n)))]
        if self.crr < 0 or self.aux_power_w < 0 or self.warmup_s < 0:
            bad += [n for n in ("crr", "aux_power_w", "warmup_s") if getattr(self, n) < 0]
        if self.initial_soc is not None and not 0.0 <= self.initial_soc <= 1.0:
            bad.append("initial_soc")
        if not 0.9 <= self.forgetting <= 1.0:
            bad.append("forgetting")
        if self.pv_strings < 1:
            bad.append("pv_strings")
        if self.clipped_irradiance not in CLIPPED_POLICIES:
            bad.append("clipped_irradiance")
        if self.battery_series_cells is not None and not 1 <= self.battery_series_cells <= 400:
            bad.append("battery_series_cells")
        if self.battery_capacity_ah is not None and not (
                self.battery_capacity_ah > 0 and math.isfinite(self.battery_capacity_ah)):
            bad.append("battery_capacity_ah")
        if self.battery_cell not in CELL_OCV_TABLES:
            bad.append("battery_cell")
        if not self.learner_stale_s > 0:
            bad.append("learner_stale_s")
        if bad:
            raise ValueError(f"twin config: bad value for {', '.join(bad)}")

    @classmethod
    def from_mapping(cls, m: Mapping[str, object]) -> TwinConfig:
        """Build from a TOML ``[twin]`` table; ValueError naming unknown or mistyped keys."""
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(m) - set(known))
        if unknown:
            raise ValueError(f"twin config: unknown key(s) {', '.join(unknown)}; "
                             f"allowed: {', '.join(sorted(known))}")
        kw: dict[str, object] = {}
        wrong: list[str] = []
        for k, v in m.items():
            default = known[k].default
            if k in _OPTIONAL_INTS:
                ok = v is None or (isinstance(v, int | float) and not isinstance(v, bool)
                                   and float(v).is_integer())
                v = int(v) if ok and isinstance(v, int | float) else v
            elif isinstance(default, bool):
                ok = isinstance(v, bool)
            elif isinstance(default, int):
                ok = isinstance(v, int) and not isinstance(v, bool)
            elif isinstance(default, str):
                ok = isinstance(v, str)
            else:  # float or float | None
                ok = (isinstance(v, int | float) and not isinstance(v, bool)) or (
                    v is None and default is None)
                v = float(v) if ok and v is not None else v
            if not ok:
                wrong.append(f"{k} ({type(v).__name__})")
            kw[k] = v
        if wrong:
            raise ValueError(f"twin config: wrong type for {', '.join(wrong)}")
        return cls(**kw)  # type: ignore[arg-type]

    def replace(self, **kw: object) -> TwinConfig:
        """A copy with some fields changed."""
        return dataclasses.replace(self, **kw)  # type: ignore[arg-type]

    @property
    def cda_m2(self) -> float:
        """C_d·A_f."""
        return self.cd * self.frontal_area_m2

    @property
    def pack_nominal_v(self) -> float:
        """The pack's nominal voltage: 3.6 V per series cell when the build is known."""
        if self.battery_series_cells is not None:
            return self.battery_series_cells * 3.6
        return self.battery_nominal_v

    def pack_ecm(self) -> EcmParams:
        """The pack's circuit from the car file: the build (cells, Ah, cell curve) when
        given, else ``battery_kwh`` at ``battery_nominal_v`` on the generic curve."""
        cap = self.battery_capacity_ah or capacity_ah(self.battery_kwh, self.pack_nominal_v)
        if self.battery_series_cells is not None:
            return EcmParams.for_cells(self.battery_series_cells, cap, self.battery_cell)
        return dataclasses.replace(EcmParams.for_pack(self.battery_kwh,
                                                      self.battery_nominal_v), capacity_ah=cap)

    def road_load_params(self) -> RoadLoadParams:
        """The load model's parameters."""
        return RoadLoadParams(mass_kg=self.mass_kg, cda_m2=self.cda_m2, crr=self.crr,
                              rotating_mass_factor=self.rotating_mass_factor,
                              cornering_stiffness_per_rad=self.cornering_stiffness_per_rad)

    def adaptation(self) -> AdaptationConfig:
        """The learners' settings."""
        return AdaptationConfig(road_load=self.adapt_road_load, lux_factor=self.adapt_lux,
                                battery_resistance=self.adapt_resistance,
                                forgetting=self.forgetting, lux_clip=self.lux_clip,
                                torque_loss_at_start=self.torque_loss_at_start)
