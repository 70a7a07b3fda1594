"""Transfer functions against the test vectors of docs/devices/daq.md, Pt100 against IEC
60751, round trips."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.daq import sensors as s
from gateway.core.errors import ConfigError

# docs/devices/daq.md, "Sensor transfer functions": (sensor, volts, expected value)
KSD_4U = s.Linear(30.0)
KXK_36 = s.Linear(10.0)
KXK_36_BIPOLAR = s.Hall(20.0, 2.5)
LIGHT = s.illuminance()
LIGHT_MA = s.illuminance(via="current_loop")
PT100_TX = s.pt100_transmitter()
PT100_MA = s.pt100_transmitter(via="current_loop")
YB_68 = s.Ratiometric(0.0, 5.0)
YB_68_0_5V = s.Linear(1.0)

VECTORS = [
    (KSD_4U, 0.0, 0.0), (KSD_4U, 1.0, 30.0), (KSD_4U, 2.5, 75.0), (KSD_4U, 5.0, 150.0),
    (KXK_36, 0.0, 0.0), (KXK_36, 2.5, 25.0), (KXK_36, 5.0, 50.0),
    (KXK_36_BIPOLAR, 0.0, -50.0), (KXK_36_BIPOLAR, 2.5, 0.0), (KXK_36_BIPOLAR, 5.0, 50.0),
    (LIGHT, 0.0, 0.0), (LIGHT, 1.0, 13107.0), (LIGHT, 2.5, 32767.5), (LIGHT, 5.0, 65535.0),
    # 4–20 mA over the assumed 250 Ω shunt: 4 mA = 1 V, 12 mA = 3 V, 20 mA = 5 V
    (LIGHT_MA, 1.0, 0.0), (LIGHT_MA, 3.0, 32767.5), (LIGHT_MA, 5.0, 65535.0),
    (PT100_TX, 0.0, -50.0), (PT100_TX, 1.0, 0.0), (PT100_TX, 2.5, 75.0), (PT100_TX, 5.0, 200.0),
    (PT100_MA, 3.0, 75.0), (PT100_MA, 1.0, -50.0), (PT100_MA, 5.0, 200.0),
    (YB_68, 0.5, 0.0), (YB_68, 2.5, 2.5), (YB_68, 4.5, 5.0), (YB_68, 1.0, 0.625),
    (YB_68_0_5V, 2.5, 2.5), (YB_68_0_5V, 1.0, 1.0),
]


@pytest.mark.parametrize(("sensor", "volts", "expected"), VECTORS)
def test_spec_vectors(sensor, volts, expected):
    assert float(sensor.forward(np.array([volts]))[0]) == pytest.approx(expected, abs=1e-9)
    assert float(sensor.inverse(np.array([expected]))[0]) == pytest.approx(volts, abs=1e-12)


def test_light_current_loop_matches_the_vendor_formula():
    # Vendor: E = 4095.9375 · I − 16383.75 (I in mA)
    i_ma = np.linspace(4, 20, 17)
    assert np.allclose(LIGHT_MA.forward(i_ma * 0.25), 4095.9375 * i_ma - 16383.75)


def test_pt100_current_loop_is_the_spec_formula():
    v = np.linspace(1, 5, 9)  # T = −50 + 62.5 · (V − 1) with 250 Ω
    assert np.allclose(PT100_MA.forward(v), -50 + 62.5 * (v - 1))


def test_ratiometric_follows_the_measured_supply():
    # P = 5 · (V/Vs − 0.1)/0.8: at Vs = 4.8 V a 2.4 V output is half scale, not 2.375 bar
    assert float(YB_68.forward(np.array([2.4]), np.array([4.8]))[0]) == pytest.approx(2.5)
    assert float(YB_68.forward(np.array([2.4]))[0]) == pytest.approx(2.375)
    assert float(YB_68.inverse(2.5, 4.8)) == pytest.approx(2.4)


def test_two_point_linear():
    lin = s.Linear.two_point(1.0, 0.0, 5.0, 100.0)
    assert lin.gain == pytest.approx(25.0) and lin.offset == pytest.approx(-25.0)
    with pytest.raises(ValueError):
        s.Linear.two_point(1.0, 0.0, 1.0, 5.0)


# -- Pt100, IEC 60751 ---------------------------------------------------------------------

IEC_60751 = [  # docs/devices/daq.md, "Pt100 reference values": (t °C, R Ω)
    (-50, 80.3063), (-40, 84.2707), (-30, 88.2217), (-20, 92.1599), (-10, 96.0859),
    (0, 100.0000), (10, 103.9025), (20, 107.7935), (25, 109.7347), (30, 111.6729),
    (40, 115.5408), (50, 119.3971), (60, 123.2419), (70, 127.0751), (80, 130.8968),
    (90, 134.7069), (100, 138.5055), (110, 142.2925), (120, 146.0680), (130, 149.8319),
    (140, 153.5843), (150, 157.3251), (160, 161.0544), (170, 164.7721), (180, 168.4783),
    (190, 172.1729), (200, 175.8560),
]


@pytest.mark.parametrize(("t", "r"), IEC_60751)
def test_pt100_against_the_iec_60751_table(t, r):
    assert float(s.cvd_resistance(t)) == pytest.approx(r, abs=5e-5)
    assert abs(float(s.cvd_temperature(r)) - t) <= 0.01  # the bound
    assert abs(float(s.cvd_temperature(r)) - t) <= 2e-4  # docs/devices/daq.md: rounding only


def test_pt100_inverse_is_exact_over_the_range():
    t = np.linspace(-50, 200, 2501)
    assert np.max(np.abs(s.cvd_temperature(s.cvd_resistance(t)) - t)) < 1e-9


def test_pt100_quadratic_alone_would_fail_below_zero():
    # Why Newton (docs/devices/daq.md): the quadratic is 0.0198 °C off at −50 °C.
    r = float(s.cvd_resistance(-50.0))
    quad = (-s.CVD_A + math.sqrt(s.CVD_A**2 - 4 * s.CVD_B * (1 - r / 100))) / (2 * s.CVD_B)
    assert quad - (-50.0) == pytest.approx(-0.0198, abs=2e-4)
    assert float(s.cvd_temperature(r)) == pytest.approx(-50.0, abs=1e-9)


def test_pt100_resistance_sensor_through_excitation_and_gain():
    pt = s.Pt100Resistance(excitation_ma=1.0, amp_gain=20.0)  # 2 V per 100 Ω
    assert float(pt.inverse(0.0)) == pytest.approx(2.0)
    assert float(pt.forward(np.array([pt.inverse(25.0)]))[0]) == pytest.approx(25.0, abs=1e-9)


# -- round trips --------------------------------------------------------------------------

ALL_KINDS = [KSD_4U, KXK_36_BIPOLAR, LIGHT, LIGHT_MA, PT100_TX, PT100_MA, YB_68,
             s.CurrentLoop(0.0, 10.0, 100.0), s.Pt100Resistance(1.0, 10.0)]


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(ALL_KINDS), st.floats(0.0, 5.0))
def test_volts_units_volts_round_trip(sensor, volts):
    back = sensor.inverse(sensor.forward(np.array([volts])))
    assert float(back[0]) == pytest.approx(volts, abs=1e-9)


def test_reference_map_round_trips_every_channel():
    cmap = s.reference_channels()
    rng = np.random.default_rng(3)
    volts = rng.uniform(0.5, 4.5, (50, len(cmap)))
    supply = cmap.index("supply_5v")
    volts[:, supply] = 2.5  # the rail through its 2:1 divider
    values, _bad = cmap.convert(volts)
    for i, ch in enumerate(cmap.channels):
        vs = values[:, supply] if ch.supply_channel else None
        assert np.allclose(ch.inverse(values[:, i], vs), volts[:, i], atol=1e-9), ch.name


def test_a_kxk36_at_42_amps_gives_4_2_volts():
    cmap = s.reference_channels()
    volts = cmap.inverse({"bus_current": 42.0})
    assert volts[cmap.index("bus_current")] == pytest.approx(4.2)


# -- channels: trim, range flags ----------------------------------------------------------

def _map(**kw):
    ch = s.Channel("i", 0, s.Linear(10.0), min=0.0, max=50.0, topic="/power/bus",
                   field="current_a", **kw)
    return s.ChannelMap((ch,))


def test_calibration_trim_applies_to_the_value_not_the_emulator():
    cmap = _map(trim_gain=1.01, trim_offset=-0.2)
    values, _ = cmap.convert(np.array([[2.0]]))
    assert values[0, 0] == pytest.approx(1.01 * 20.0 - 0.2)
    assert cmap.inverse({"i": 20.0})[0] == pytest.approx(2.0)  # the true sensor's volts


def test_out_of_range_is_flagged_not_clipped():
    cmap = _map()
    volts = np.array([[1.0], [5.2], [-0.2], [-0.04], [np.nan]])
    values, bad = cmap.convert(volts)
    assert values[1, 0] == pytest.approx(52.0) and values[2, 0] == pytest.approx(-2.0)
    assert bad[:, 0].tolist() == [False, True, True, False, True]  # −0.4 A: within 1 %


def test_a_saturated_input_is_flagged():
    cmap = _map(tolerance=0.5)
    top = 5.0 - 10.0 / 65536  # code 65535 on BIP5V
    _values, bad = cmap.convert(np.array([[top], [top - 2 * 10.0 / 65536], [-5.0]]))
    assert bad[:, 0].tolist() == [True, False, True]


# -- the reference map and its parsing ----------------------------------------------------

def test_reference_map_marks_every_assumed_conversion():
    cmap = s.reference_channels()
    assert len(cmap) == 16 and [c.ai for c in cmap.channels] == list(range(16))
    marked = s.assumptions(cmap.channels)
    for name in ("bus_voltage", "bus_current", "pv_current", "light", "ambient_temp",
                 "array_temp", "tire_fl", "tire_fr", "tire_rl", "tire_rr", "wind"):
        assert name in marked, name
    assert "PM6252B" in marked["wind"] and "not an analog output" in marked["wind"]
    assert "ASSUMPTION" in s.reference_channels_text()


@pytest.mark.parametrize(("table", "message"), [
    ({"x": {"ai": 0, "sensor": "nope"}}, "sensor = 'nope'; allowed: linear"),
    ({"x": {"ai": 0, "sensor": "hall"}}, "x.gain is required for sensor 'hall'"),
    ({"x": {"ai": 0, "gainn": 2}}, "unknown key 'gainn' for sensor 'linear'"),
    ({"x": {"ai": 0, "range": "BIP7V"}}, "range = 'BIP7V'; allowed: BIP10V"),
    ({"x": {"ai": 0, "mode": "PSEUDO"}}, "mode = 'PSEUDO'; allowed: SE, DIFF"),
    ({"x": {"ai": 0, "sensor": "pt100", "via": "magic"}}, "via = 'magic'; allowed"),
    ({"x": {"ai": 0, "gain": "ten"}}, "x.gain must be float"),
    ({"x": {"ai": 0}, "y": {"ai": 0}}, "y.ai = 0: already used by x"),
    ({"x": {"ai": 0, "sensor": "ratiometric", "hi": 5.0, "supply_channel": "rail"}},
     "supply_channel = 'rail'; must name another channel"),
    ({"x": {"ai": 0, "topic": "/power/bus"}}, "give topic and field together"),
    ({"x": {"ai": 0, "points": [[1, 0], [1, 5]]}}, "points must be"),
    ({"x": {"ai": 0, "min": 5.0, "max": 1.0}}, "min (5.0) must be below max"),
    ({"x": {}}, "x.ai is required"),
    ({}, "no channels"),
])
def test_parse_errors_name_file_key_and_choices(table, message):
    with pytest.raises(ConfigError) as err:
        s.parse_channels(table, "car.toml: devices.daq.channels", "car.toml")
    assert message in str(err.value) and str(err.value).startswith("car.toml: devices.daq")


def test_parse_two_point_and_supply():
    cmap = s.parse_channels({
        "rail": {"ai": 3, "gain": 2.0},
        "p": {"ai": 4, "sensor": "ratiometric", "hi": 10.0, "supply_channel": "rail",
              "topic": "/tire/pressure", "field": "fl"},
        "t": {"ai": 5, "points": [[1.0, 0.0], [5.0, 100.0]], "min": 0, "max": 100},
    }, "car.toml: devices.daq.channels", "car.toml")
    values, bad = cmap.convert(np.array([[2.4, 2.4, 3.0]]))
    assert values[0].tolist() == pytest.approx([4.8, 5.0, 50.0])
    assert not bad.any()
