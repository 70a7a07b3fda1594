"""The plant's "true" Li-ion pack: OCV–SOC curve, R0 + one RC pair, lumped thermal state.

The cell is a Panasonic NCR18650PF: its OCV table below is the mean of the C/20 discharge
and charge curves of Kollmeyer (2018), "Panasonic 18650PF Li-ion Battery Data", Mendeley
Data V1, doi:10.17632/wykht8y7tg.1 (CC BY 4.0), resampled to 5 % SOC steps (the mean of
the two branches cancels most of the hysteresis). Resistances follow the shape of
PyBaMM's ECM_Example (docs/PLANT.md §5): quadratic in SOC, Arrhenius in temperature.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

CELL_NOMINAL_V = 3.6
CELL_CAPACITY_AH = 2.9
OCV_SOC = np.linspace(0.0, 1.0, 21)
OCV_CELL_V = np.array([
    2.7131, 3.3138, 3.3708, 3.4398, 3.5003, 3.5443, 3.5774, 3.6070, 3.6383, 3.6743,
    3.7232, 3.7730, 3.8262, 3.8724, 3.9195, 3.9710, 4.0232, 4.0783, 4.1269, 4.1472,
    4.1852])
ACTIVATION_J_MOL = 20_000.0  # PyBaMM ECM_Example's E_a for the resistances
GAS_J_MOL_K = 8.314462618
T_REF_K = 298.15


@dataclass(frozen=True, slots=True)
class PackDesign:
    """Series × parallel cells sized from the pack's energy, and its circuit values."""

    series: int
    parallel: int
    r0_ohm: float  # pack R0 at 25 °C, 50 % SOC
    r1_ohm: float
    tau_s: float
    charge_efficiency: float

    @classmethod
    def sized(cls, battery_kwh: float, series: int, cell_r0_ohm: float, cell_r1_ohm: float,
              tau_s: float, charge_efficiency: float) -> PackDesign:
        """Enough parallel cells for ``battery_kwh`` at the nominal 3.6 V × 2.9 Ah."""
        cell_kwh = CELL_NOMINAL_V * CELL_CAPACITY_AH / 1000
        parallel = max(1, round(battery_kwh / (series * cell_kwh)))
        scale = series / parallel
        return cls(series, parallel, cell_r0_ohm * scale, cell_r1_ohm * scale, tau_s,
                   charge_efficiency)

    @property
    def capacity_ah(self) -> float:
        """Rated capacity of the pack."""
        return self.parallel * CELL_CAPACITY_AH

    @property
    def nominal_v(self) -> float:
        """Nominal pack voltage (3.6 V per cell)."""
        return self.series * CELL_NOMINAL_V

    def ocv_v(self, soc: float) -> float:
        """Open-circuit voltage of the pack at ``soc`` (clamped to 0..1)."""
        return self.series * float(np.interp(soc, OCV_SOC, OCV_CELL_V))

    def ocv_slope_v(self, soc: float) -> float:
        """dOCV/dSOC of the pack on the table segment holding ``soc``."""
        k = min(max(int(soc * 20), 0), 19)
        return self.series * float(OCV_CELL_V[k + 1] - OCV_CELL_V[k]) * 20

    def resistance_factor(self, soc: float, temp_c: float) -> float:
        """R(SOC, T)/R(50 %, 25 °C): ×1.2 at empty/full, Arrhenius in temperature."""
        s = min(max(soc, 0.0), 1.0)
        arrhenius = math.exp(ACTIVATION_J_MOL / GAS_J_MOL_K
                             * (1 / (temp_c + 273.15) - 1 / T_REF_K))
        return (1.0 + 0.8 * (s - 0.5) ** 2) * arrhenius

    def chemical_energy_j(self, soc_from: float, soc_to: float) -> float:
        """∫ OCV dQ between two SOCs (positive when discharging from → to), joules."""
        grid = np.linspace(soc_to, soc_from, 2001)
        ocv = self.series * np.interp(grid, OCV_SOC, OCV_CELL_V)
        area = float(np.sum((ocv[1:] + ocv[:-1]) * np.diff(grid)) / 2)  # trapezoid rule
        return area * self.capacity_ah * 3600
