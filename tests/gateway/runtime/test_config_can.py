"""``[devices.can]``: defaults of the reference car and errors that name the key."""

from __future__ import annotations

import pytest

from gateway.core.errors import ConfigError
from gateway.runtime import config


def test_reference_car_has_a_wavesculptor22_on_socketcan():
    c = config.default().devices.can
    assert (c.enabled, c.controller, c.interface, c.channel, c.bitrate) == (
        True, "wavesculptor22", "socketcan", "can0", 500000)
    assert c.base_address is None and c.dc_base_address == 0x500
    assert c.drive.enabled is False and c.poll.mode == "none"


def test_parse_can_section():
    cfg = config.parse('[devices.can]\ninterface = "slcan"\nchannel = "/dev/ttyACM0"\n'
                       'bitrate = 250000\nbase_address = 0x600\n'
                       '[devices.can.signals]\nphase_current_a = '
                       '"PhaseCurrentMeasurement.PhaseCurrentC"\n'
                       '[devices.can.drive]\nenabled = true\ncurrent = 0.25\n', "car.toml")
    c = cfg.devices.can
    assert (c.interface, c.channel, c.bitrate, c.base_address) == ("slcan", "/dev/ttyACM0",
                                                                   250000, 0x600)
    assert c.signals.phase_current_a.endswith("PhaseCurrentC") and c.drive.current == 0.25


@pytest.mark.parametrize(("text", "message"), [
    ("[devices.can]\ninterface = 'cann'\n", "devices.can.interface = 'cann'; allowed: "),
    ("[devices.can]\ncontroller = 'ws20'\n", "devices.can.controller = 'ws20'; allowed: "
                                              "wavesculptor22, mitsuba"),
    ("[devices.can]\nbase_address = 0x410\n", "devices.can.base_address = 0x410; must be a "
                                               "multiple of 0x20"),
    ("[devices.can]\ninterface = 'slcan'\nbitrate = 800000\n", "devices.can.bitrate = 800000; "
                                                               "slcan allows"),
    ("[devices.can.poll]\nmode = 'rtrs'\n", "devices.can.poll.mode = 'rtrs'; allowed: none"),
    ("[devices.can.poll]\nrate_hz = 0\n", "devices.can.poll.rate_hz = 0"),
    ("[devices.can.drive]\nperiod_s = 0.25\n", "devices.can.drive.period_s = 0.25"),
    ("[devices.can.drive]\ncurrent = 20.0\n", "devices.can.drive.current = 20.0; must be a "
                                              "fraction"),
    ("[devices.can]\ncontroller = 'mitsuba'\n[devices.can.drive]\nenabled = true\n",
     "only the wavesculptor22 takes drive commands"),
    ("[devices.can.signals]\nrpm = 'A.b'\n", "unknown key devices.can.signals.rpm"),
    ("[devices.can]\nbitrate = '500k'\n", "devices.can.bitrate must be int"),
])
def test_errors_name_the_key(text, message):
    with pytest.raises(ConfigError) as err:
        config.parse(text, "car.toml")
    assert message in str(err.value) and str(err.value).startswith("car.toml")
