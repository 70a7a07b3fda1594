"""Car configuration: defaults, TOML parsing, errors that name the file, key and choices."""

from __future__ import annotations

import pytest

from gateway.core.errors import ConfigError
from gateway.runtime import config


def test_default_is_reference_car():
    cfg = config.default()
    assert cfg.vehicle.id == "sun-shuttle-3"
    assert cfg.devices.wtgahrs1.baud == 115200 and cfg.devices.wtgahrs1.rate_hz == 10.0
    assert cfg.devices.wtgahrs1.rsw == 0x07DE
    assert cfg.devices.nmea.rate_hz == 5.0


def test_parse_file(tmp_path):
    p = tmp_path / "car.toml"
    p.write_text('[vehicle]\nid = "car1"\n[devices.wtgahrs1]\nport = "/dev/ttyUSB3"\n'
                 'baud = 9600\nconfigure = true\nrate_hz = 20\nrsw = 0x025E\n'
                 '[devices.nmea]\nenabled = false\n')
    cfg = config.load(p)
    w = cfg.devices.wtgahrs1
    assert (w.port, w.baud, w.configure, w.rate_hz, w.rsw) == ("/dev/ttyUSB3", 9600, True,
                                                               20.0, 0x025E)
    assert cfg.devices.nmea.enabled is False
    assert cfg.source == str(p) and len(cfg.config_hash) == 64


@pytest.mark.parametrize(("text", "message"), [
    ("[devices.wtgahrs1]\nbauds = 9600\n", "unknown key devices.wtgahrs1.bauds; allowed: baud"),
    ("[devices.wtgahrs1]\nbaud = 1234\n", "devices.wtgahrs1.baud = 1234; allowed: 4800"),
    ("[devices.wtgahrs1]\nrate_hz = 3\n", "rate_hz = 3; allowed: 0.2"),
    ("[devices.wtgahrs1]\nport = 5\n", "devices.wtgahrs1.port must be str"),
    ("[devices.wtgahrs1]\nground_speed_unit = 'knots'\n", "allowed: km/h, m/s"),
    ("[vehicle]\nid = '../etc'\n", "vehicle.id = '../etc'"),
    ("[logging]\nflush_interval_s = 0\n", "must be > 0"),
    ("devices = 3\n", "[devices] must be a table"),
    ("[devices\n", "car.toml:"),
])
def test_errors_name_file_key_and_choices(text, message):
    with pytest.raises(ConfigError) as err:
        config.parse(text, "car.toml")
    assert message in str(err.value) and str(err.value).startswith("car.toml")


def test_missing_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        config.load(tmp_path / "nope.toml")


def test_overrides():
    cfg = config.with_overrides(config.default(), **{"devices.nmea.port": "/dev/pts/9"})
    assert cfg.devices.nmea.port == "/dev/pts/9"
    with pytest.raises(ConfigError, match="no configuration key"):
        config.with_overrides(cfg, **{"devices.can.port": "x"})


def test_a_car_file_reads_exactly_the_devices_it_names():
    def enabled(cfg):
        return [n for n in ("wtgahrs1", "nmea", "can", "daq") if getattr(cfg.devices, n).enabled]

    assert enabled(config.default()) == ["wtgahrs1", "nmea", "can", "daq"]  # --mock, demo
    assert enabled(config.parse('[vehicle]\nid = "c"\n', "car.toml")) == []
    cfg = config.parse('[devices.nmea]\nport = "/dev/ttyACM3"\n[devices.can]\n', "car.toml")
    assert enabled(cfg) == ["nmea", "can"]
    assert cfg.devices.can.interface == "socketcan"  # an empty table: the defaults
    assert enabled(config.without_devices(config.default())) == []
