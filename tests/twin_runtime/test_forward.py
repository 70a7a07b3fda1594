"""Forward mode: PI driver on the same component models, the paper's test conditions."""

from __future__ import annotations

import numpy as np
import pytest

from twin_runtime.forward import ForwardConditions, oval_curvature, simulate


def test_oval_curvature_layout() -> None:
    length, r = 400.0, 36.8
    straight = (length - 2 * np.pi * r) / 2
    assert oval_curvature(1.0, length, r) == 0.0
    assert oval_curvature(straight + 1.0, length, r) == pytest.approx(1 / r)
    assert oval_curvature(2 * straight + np.pi * r - 1, length, r) == 0.0
    assert oval_curvature(length - 1.0, length, r) == pytest.approx(1 / r)


def test_paper_conditions_reach_target_and_give_plausible_energy() -> None:
    res = simulate(ForwardConditions(duration_s=600.0, shade=((150.0, 190.0, 0.25),)))
    late = res.speed_m_s[res.t_s > 120]
    assert np.mean(late) == pytest.approx(40 / 3.6, rel=0.03)
    # ~2 kW at 40 km/h on the track (B.1) → 0.2–0.5 kWh in 10 min
    assert 0.2 < res.consumed_kwh < 0.5
    assert 0.05 < res.solar_kwh < 0.2
    assert isinstance(res.consumed_kwh, float)
    assert res.summary()["duration_s"] == pytest.approx(600.0)


def test_shade_and_cloud_reduce_solar() -> None:
    base = simulate(ForwardConditions(duration_s=300.0))
    shaded = simulate(ForwardConditions(duration_s=300.0, shade=((0.0, 200.0, 0.2),),
                                        cloud=((0.0, 150.0, 0.5),)))
    dark = simulate(ForwardConditions(duration_s=300.0, irradiance_w_m2=0.0))
    assert shaded.solar_kwh < 0.7 * base.solar_kwh
    assert dark.solar_kwh == 0.0
    assert dark.consumed_kwh == pytest.approx(base.consumed_kwh, rel=1e-9)


def test_bad_geometry_rejected() -> None:
    with pytest.raises(ValueError, match="straight"):
        ForwardConditions(track_length_m=200.0, curve_radius_m=40.0)
