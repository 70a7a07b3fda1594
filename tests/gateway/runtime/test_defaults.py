"""The annotated default car file: it loads to the built-in reference car, and every key
is explained; `sungate config --check` reports a file or its first error."""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

import pytest

from gateway.cli.app import main
from gateway.runtime import config
from gateway.runtime.config import CarConfig
from gateway.runtime.defaults import defaults_toml, field_comments, leaf_keys


def _strip(cfg: CarConfig) -> CarConfig:
    return dataclasses.replace(cfg, source="", text="")


def test_the_defaults_load_to_the_built_in_reference_car():
    text = defaults_toml()
    tomllib.loads(text)  # valid TOML
    assert _strip(config.parse(text, "defaults.toml")) == _strip(config.default())


def test_every_key_of_the_car_file_is_explained_in_the_code():
    missing = [key for key, cls, name in leaf_keys(CarConfig()) if name not in field_comments(cls)]
    assert missing == []


def test_every_key_appears_in_the_defaults():
    text = defaults_toml()
    for key, _cls, name in leaf_keys(CarConfig()):
        assert f"\n{name} = " in text or f"# {name} = (unset)" in text or f"[{key}]" in text, key


def test_field_comments_read_inline_and_preceding_comments():
    @dataclasses.dataclass
    class Example:
        a: int = 1  # inline
        # above b,
        # on two lines
        b: int = 2
        c: int = 3

    assert field_comments(Example) == {"a": "inline", "b": "above b, on two lines"}


def test_config_check_reports_a_good_file_and_the_first_error(tmp_path: Path, capsys):
    good = tmp_path / "car.toml"
    good.write_text('[vehicle]\nid = "car7"\n[devices.can]\n[devices.wtgahrs1]\n'
                    'port = "/dev/ttyUSB9"\n[devices.daq]\nenabled = false\n')
    assert main(["config", "--check", str(good)]) == 0
    out = capsys.readouterr().out
    assert out.endswith("ok; vehicle car7, devices: wtgahrs1, can\n")  # the file's own
    bad = tmp_path / "bad.toml"
    bad.write_text('[devices.can]\ncontroller = "tesla"\n')
    assert main(["config", "--check", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "devices.can.controller = 'tesla'" in err[0]
    assert "wavesculptor22, mitsuba" in err[0]


def test_config_defaults_prints_the_file(capsys):
    assert main(["config", "--defaults"]) == 0
    assert capsys.readouterr().out == defaults_toml()


@pytest.mark.parametrize("text, message", [
    ('[logging]\nfsync = "sometimes"\n', "logging.fsync = 'sometimes'; allowed: every_flush"),
    ('[devices.wtgahrs1]\nground_speed_unit = "mph"\n', "allowed: km/h, m/s"),
    ('[devices.can.poll]\nmode = 3\n', "devices.can.poll.mode = 3; allowed: none, rtr"),
])
def test_literal_choices_are_checked_with_the_allowed_values(text: str, message: str):
    with pytest.raises(config.ConfigError, match=message):
        config.parse(text, "car.toml")
