"""``[[uplink.destinations]]`` and repeated ``--cloud``: parsing, inheritance, errors."""

from __future__ import annotations

import argparse

import pytest

from gateway.cli.exits import UsageError
from gateway.cli.overrides import gateway_config, uplink_overrides
from gateway.core.errors import ConfigError
from gateway.runtime import config

TWO = """
[uplink]
token = "s3cret"
cafile = "ca.pem"
heartbeat_s = 15

[[uplink.destinations]]
name = "chase"
host = "10.0.0.2"
port = 7701
required = false
token = "chase-token"
cafile = ""
heartbeat_s = 5

[[uplink.destinations]]
name = "cloud"
host = "cloud.example.org"
alternates = "cloud2.example.org:7700, [::1]:7702"
"""


def test_two_destinations_each_over_the_uplink_defaults():
    cfg = config.parse(TWO, "car.toml")
    chase, cloud = config.destinations(cfg.uplink)
    assert (chase.name, chase.required, cloud.name, cloud.required) == ("chase", False,
                                                                          "cloud", True)
    assert (chase.uplink.host, chase.uplink.port) == ("10.0.0.2", 7701)
    assert (chase.uplink.token, chase.uplink.cafile, chase.uplink.heartbeat_s) == (
        "chase-token", "", 5.0)  # its own keys
    assert (cloud.uplink.host, cloud.uplink.port) == ("cloud.example.org", 7700)
    assert (cloud.uplink.token, cloud.uplink.cafile, cloud.uplink.heartbeat_s) == (
        "s3cret", "ca.pem", 15.0)  # inherited from [uplink]
    assert config.alternates(cloud.uplink) == (("cloud2.example.org", 7700), ("::1", 7702))
    assert config.required_destinations(cfg.uplink) == ("cloud",)
    assert all(d.uplink.destinations == () for d in (chase, cloud))


def test_the_single_uplink_host_is_one_destination_named_cloud():
    cfg = config.parse('[uplink]\nhost = "127.0.0.1"\nport = 7800\nalternates = "h:1"\n')
    [only] = config.destinations(cfg.uplink)
    assert (only.name, only.required, only.uplink) == ("cloud", True, cfg.uplink)
    assert config.destinations(config.default().uplink) == ()
    # no uplink: the confirmations of an earlier run with one still count for retention
    assert config.required_destinations(config.default().uplink) == ("cloud",)


def _dest(**keys: object) -> str:
    body = {"name": '"a"', "host": '"127.0.0.1"', **{k: v for k, v in keys.items()}}
    return "[[uplink.destinations]]\n" + "".join(f"{k} = {v}\n" for k, v in body.items()
                                                 if v is not None)


@pytest.mark.parametrize(("text", "message"), [
    (_dest() + _dest(), r"uplink.destinations\[1\].name = 'a': another destination has "
                        "this name"),
    (_dest(alternates='"nohost"'), r"uplink.destinations\[0\].alternates: 'nohost' is not "
                                   "HOST:PORT"),
    (_dest(port=0), r"uplink.destinations\[0\].port = 0; must be 1..65535"),
    (_dest(host=None), r"uplink.destinations\[0\].host is missing"),
    (_dest(name='"../x"'), r"uplink.destinations\[0\].name = '../x'; must match"),
    (_dest(name='"with.dot"'), r"uplink.destinations\[0\].name = 'with.dot'"),
    (_dest(name='"tmp"'), r"not be 'tmp'"),
    (_dest(name=None), r"uplink.destinations\[0\].name = ''"),
    (_dest(required="false"), "none has required = true"),
    (_dest(heartbeat_s=0.5), r"uplink.destinations\[0\].heartbeat_s = 0.5; must be 1..3600"),
    (_dest(compression='"lz4"'), r"uplink.destinations\[0\].compression = 'lz4'; allowed"),
    (_dest(token=5), r"uplink.destinations\[0\].token must be str"),
    (_dest(drain_timeout_s=3), r"unknown key uplink.destinations\[0\].drain_timeout_s"),
    ('[uplink]\nhost = "127.0.0.1"\n' + _dest(), "uplink.host and uplink.destinations are "
                                                 "exclusive"),
    ("[uplink]\ndestinations = 3\n", r"uplink.destinations must be an array of tables "
                                     r"\(\[\[uplink.destinations\]\]\)"),
    ("[uplink]\ndestinations = [3]\n", r"\[uplink.destinations\[0\]\] must be a table"),
])
def test_bad_destinations_name_the_key(text: str, message: str):
    with pytest.raises(ConfigError, match=message) as err:
        config.parse(text, "car.toml")
    assert str(err.value).startswith("car.toml: ")


def _args(*clouds: str, **kw: object) -> argparse.Namespace:
    base = dict(config=None, vehicle=None, port=None, cloud=list(clouds) or None, token=None,
                cafile=None, drain_timeout=None)
    base.update(kw)
    return argparse.Namespace(**base)


def test_one_cloud_option_is_one_destination_as_before():
    out = uplink_overrides(_args("127.0.0.1:7700,127.0.0.1:7701"))
    assert out == {"uplink.host": "127.0.0.1", "uplink.port": 7700,
                   "uplink.alternates": "127.0.0.1:7701"}
    cfg = gateway_config(_args("127.0.0.1:7700"), mock=True)
    assert [d.name for d in config.destinations(cfg.uplink)] == ["cloud"]


def test_cloud_given_twice_is_two_destinations_in_order():
    cfg = gateway_config(_args("127.0.0.1:7700", "127.0.0.1:7800,127.0.0.1:7801",
                               token="t"), mock=True)
    a, b = config.destinations(cfg.uplink)
    assert (a.name, a.uplink.port, a.uplink.token) == ("cloud", 7700, "t")
    assert (b.name, b.uplink.port, config.alternates(b.uplink)) == (
        "cloud-2", 7800, (("127.0.0.1", 7801),))
    assert cfg.uplink.host == "" and a.required and b.required


def test_named_cloud_options_keep_the_car_files_settings(tmp_path):
    car = tmp_path / "car.toml"
    car.write_text(TWO)
    cfg = gateway_config(_args("cloud=127.0.0.1:9000", "chase=127.0.0.1:9001",
                               config=str(car)), mock=True)
    cloud, chase = config.destinations(cfg.uplink)
    assert (cloud.name, cloud.uplink.port, cloud.uplink.alternates) == ("cloud", 9000, "")
    assert (chase.name, chase.uplink.port, chase.required, chase.uplink.token) == (
        "chase", 9001, False, "chase-token")
    # unnamed: the i-th takes the name (and settings) of the file's i-th destination
    cfg = gateway_config(_args("127.0.0.1:9001", "127.0.0.1:9000", config=str(car)),
                         mock=True)
    chase, cloud = config.destinations(cfg.uplink)
    assert (chase.name, chase.uplink.port, chase.required) == ("chase", 9001, False)
    assert (cloud.name, cloud.uplink.port, cloud.required) == ("cloud", 9000, True)
    # the one destination left must be one retention can wait for
    with pytest.raises(ConfigError, match="none has required = true"):
        gateway_config(_args("127.0.0.1:9001", config=str(car)), mock=True)


@pytest.mark.parametrize("clouds", [("127.0.0.1",), ("a=127.0.0.1:1", "a=127.0.0.1:2"),
                                    ("127.0.0.1:1", "cloud=127.0.0.1:2"),
                                    ("127.0.0.1:1", "x=127.0.0.1:2,nope")])
def test_bad_cloud_options_are_usage_errors(clouds: tuple[str, ...]):
    with pytest.raises(UsageError, match="--cloud"):
        gateway_config(_args(*clouds), mock=True)
