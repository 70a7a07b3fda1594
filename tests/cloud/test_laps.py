"""Laps from the track: gate crossings, distance, energy, the twin's error per lap."""

from __future__ import annotations

import math

import pytest

from cloud.laps import crossings, distance_m, integrate_kwh, lap_table, value_at
from tests.cloud.service import LAP_S, VEHICLE, circle_fix, with_api
from tests.cloud.test_api import drive  # noqa: F401 - the module's shipped drive

NS = 1_000_000_000


def circle(seconds: float, hz: float = 10.0, t0: int = 0) -> list[tuple[int, float, float]]:
    return [(t0 + int(i / hz * NS), *circle_fix(i / hz)) for i in range(int(seconds * hz))]


def test_distance_is_haversine():
    assert distance_m(0, 0, 0, 1) == pytest.approx(111_195, rel=1e-4)
    assert distance_m(22.5, 114, 22.5, 114) == 0


def test_crossings_find_each_pass_once():
    fixes = circle(LAP_S * 3.5)
    marks = crossings(fixes, fixes[0][1:])
    # the start (inside the gate) is the first pass; each return is one more
    assert [round(t / NS / LAP_S) for t in marks] == [0, 1, 2, 3]
    marks = crossings(fixes[:355], fixes[0][1:])  # ends nearing the gate: not yet a pass
    assert len(marks) == 3


def test_lap_table_figures():
    fixes = circle(LAP_S * 3 + 1)
    bus = [(i * NS, 1000.0) for i in range(int(LAP_S * 3 + 2))]
    pv = [(i * NS, 250.0) for i in range(int(LAP_S * 3 + 2))]
    measured = [(i * NS, i * 1000.0 / 3.6e6) for i in range(40)]
    twin = [(i * NS, i * 1050.0 / 3.6e6) for i in range(40)]
    gate, laps = lap_table(fixes, bus, pv, measured, twin)
    assert gate == fixes[0][1:]
    assert [lap.number for lap in laps] == [1, 2, 3]
    for lap in laps:
        assert lap.time_s == pytest.approx(LAP_S, abs=0.15)
        assert lap.distance_m == pytest.approx(2 * math.pi * 21.0, rel=0.01)
        assert lap.mean_speed_kmh == pytest.approx(2 * math.pi * 21.0 / LAP_S * 3.6, rel=0.02)
        assert lap.energy_used_kwh == pytest.approx(1000 * lap.time_s / 3.6e6, rel=0.1)
        assert lap.energy_gained_kwh == pytest.approx(250 * lap.time_s / 3.6e6, rel=0.1)
        assert lap.twin_error_pct == pytest.approx(5.0, abs=1e-6)


def test_no_fixes_no_laps_and_missing_energy_is_none():
    assert lap_table([], [], [], [], []) == (None, [])
    _, laps = lap_table(circle(LAP_S * 2 + 1), [], [], [], [])
    assert laps and laps[0].energy_used_kwh is None and laps[0].twin_error_pct is None


def test_value_at_and_integrate_edges():
    s = [(0, 0.0), (10, 10.0)]
    assert value_at(s, 5) == 5.0 and value_at(s, 10) == 10.0
    assert value_at(s, -1) is None and value_at(s, 11) is None
    assert integrate_kwh([(0, 1.0)], 0, 10) is None


def test_laps_over_the_api(drive):  # noqa: F811
    async def go(client, rx):
        body = await (await client.get(f"/api/v1/vehicles/{VEHICLE}/laps")).json()
        assert body["gate"]["radius_m"] == 15.0
        laps = body["laps"]
        assert len(laps) == int(120 // LAP_S) - 1  # the last lap is not finished
        assert all(abs(lap["time_s"] - LAP_S) < 1.5 for lap in laps)
        assert all(lap["energy_used_kwh"] > 0 for lap in laps)
        sessions = await (await client.get(f"/api/v1/vehicles/{VEHICLE}/sessions")).json()
        (s,) = sessions
        assert body["from_ns"] == s["from_ns"] and body["to_ns"] == s["to_ns"]
        for params, named in [({"gate_lat": "1"}, "gate_lat"), ({"radius_m": "0"}, "radius_m"),
                              ({"gate_lat": "x", "gate_lon": "1"}, "gate_lat")]:
            r = await client.get(f"/api/v1/vehicles/{VEHICLE}/laps", params=params)
            assert r.status == 400 and named in (await r.json())["error"]

    with_api(drive[0], go)


def test_the_receivers_lap_gate_is_the_default(drive):  # noqa: F811
    from cloud.api import ApiSettings
    from cloud.auth import RateLimit
    from gateway.cli.cloud import lap_gate

    far = lap_gate("22.6,114.1,50")  # nowhere near the track: no laps
    assert far == (22.6, 114.1, 50.0)
    with pytest.raises(Exception, match="LAT,LON"):
        lap_gate("north")

    async def go(client, rx):
        body = await (await client.get(f"/api/v1/vehicles/{VEHICLE}/laps")).json()
        assert body["gate"] == {"lat": 22.6, "lon": 114.1, "radius_m": 50.0}
        assert body["laps"] == []

    with_api(drive[0], go, settings=ApiSettings(rate=RateLimit(1e6, 1e6), lap_gate=far))
