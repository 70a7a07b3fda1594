"""`[devices.daq]`: defaults, channel tables, errors that name the file, key and choices."""

from __future__ import annotations

import pytest

from gateway.core.errors import ConfigError
from gateway.runtime import config


def test_default_is_the_reference_car_daq():
    d = config.default().devices.daq
    assert (d.enabled, d.backend, d.rate_hz, d.publish_hz) == (True, "stream", 200.0, 10.0)
    cmap = d.channel_map()
    assert len(cmap) == 16 and cmap.channels[1].name == "bus_current"


def test_channel_tables_replace_the_map(tmp_path):
    p = tmp_path / "car.toml"
    p.write_text('[devices.daq]\nbackend = "uldaq"\ndevice = "USB-2408"\nrate_hz = 1000\n'
                 '[devices.daq.channels.bus_current]\nai = 2\nsensor = "hall"\ngain = 20.0\n'
                 'trim_offset = -0.12\ntopic = "/power/bus"\nfield = "current_a"\n'
                 '[devices.daq.channels.rear]\nai = 3\nsensor = "ratiometric"\nhi = 5.0\n'
                 'topic = "/tire/pressure"\nfield = "rear"\n')
    cfg = config.load(p)
    cmap = cfg.devices.daq.channel_map(cfg.source)
    assert cmap.names == ("bus_current", "rear")
    assert cmap.channels[0].trim_offset == -0.12 and cmap.channels[0].min == -50.0
    assert cfg.devices.daq.device == "USB-2408"


@pytest.mark.parametrize(("text", "message"), [
    ('[devices.daq]\nbackend = "ni"\n', "devices.daq.backend = 'ni'; allowed: stream, uldaq"),
    ("[devices.daq]\nrate_hz = 0\n", "devices.daq.rate_hz = 0.0; must be > 0"),
    ("[devices.daq]\npublish_hz = 500\n", "publish_hz = 500; must not exceed rate_hz"),
    ("[devices.daq]\nbogus = 1\n", "unknown key devices.daq.bogus; allowed: backend"),
    ("[devices.daq]\nchannels = 3\n", "[devices.daq.channels] must hold one table per name"),
    ('[devices.daq.channels.x]\nai = 0\nsensor = "pt100"\nvia = "wire"\n',
     "devices.daq.channels.x.via = 'wire'; allowed: transmitter, current_loop, resistance"),
    ('[devices.daq.channels.x]\nai = 0\ntopic = "/power/bus"\nfield = "power_w"\n',
     "x.field = 'power_w'; allowed for /power/bus: voltage_v, current_a"),
    ('[devices.daq.channels.x]\nai = 0\ntopic = "/imu/accel"\nfield = "x_m_s2"\n',
     "x.topic = '/imu/accel'; allowed: /power/bus"),
    ('[devices.daq.channels.x]\nai = 0\ntopic = "/tire/pressure"\nfield = "segment"\n',
     "a wheel name such as fl"),
])
def test_errors_name_file_key_and_choices(text, message):
    with pytest.raises(ConfigError) as err:
        config.parse(text, "car.toml")
    assert message in str(err.value) and str(err.value).startswith("car.toml")
