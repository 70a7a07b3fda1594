"""The annotated default car file: it loads to the built-in reference car, and every key
is explained; `sungate config --check` reports a file or its first error."""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path
from typing import Any

import pytest

from gateway.cli.app import main
from gateway.core.tables import ParamMap, TableMap
from gateway.runtime import config
from gateway.runtime.config import CarConfig
from gateway.runtime.defaults import defaults_toml, field_comments


def _keys(obj: Any, path: str = "") -> list[tuple[str, type, str]]:
    """(dotted key, owning class, field name) of every leaf key of the car file."""
    out = []
    for f in dataclasses.fields(obj):
        if f.name in ("source", "text"):
            continue
        value = getattr(obj, f.name)
        key = f"{path}.{f.name}" if path else f.name
        if dataclasses.is_dataclass(value) and not isinstance(value, (TableMap, ParamMap)):
            out += _keys(value, key)
        else:
            out.append((key, type(obj), f.name))
    return out


def _strip(cfg: CarConfig) -> CarConfig:
    return dataclasses.replace(cfg, source="", text="")


def test_the_defaults_load_to_the_built_in_reference_car():
    text = defaults_toml()
    tomllib.loads(text)  # valid TOML
    assert _strip(config.parse(text, "defaults.toml")) == _strip(config.default())


def test_every_key_of_the_car_file_is_explained_in_the_code():
    missing = [key for key, cls, name in _keys(CarConfig()) if name not in field_comments(cls)]
    assert missing == []


def test_every_key_appears_in_the_defaults():
    text = defaults_toml()
    for key, _cls, name in _keys(CarConfig()):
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
    good.write_text('[vehicle]\nid = "car7"\n[devices.daq]\nenabled = false\n')
    assert main(["config", "--check", str(good)]) == 0
    out = capsys.readouterr().out
    assert "car7" in out and "wtgahrs1, nmea, can" in out and "daq" not in out.split(":")[-1]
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
