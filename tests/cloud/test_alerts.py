"""The cloud's alert rules: the --alerts file, holds, restored state, the built-ins."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cloud.alerts import (
    OPS,
    AlertConfig,
    AlertEvent,
    OfflineAlerts,
    RecordAlerts,
    Rule,
    active_pairs,
    default_alerts,
    load_alerts,
)
from gateway.core.errors import ConfigError
from tests.conftest import ROOT

S = 1_000_000_000  # ns
MIB = 2**20

EXAMPLE = """\
[builtin]
offline_s = 30
device_errors = true
device_errors_clear_s = 60
lag_mb = 20

[[rule]]
name = "soc_low"
topic = "/twin/state"
field = "soc"
op = "<"
threshold = 0.2
hold_s = 5
severity = "critical"
message = "SOC {value:.0%} under 20 %"
"""

SOC_LOW = Rule("soc_low", "/twin/state", "soc", "<", 0.2, hold_s=5.0)
NO_BUILTINS = AlertConfig(offline_s=None, device_errors=False, lag_mb=None)


def write(tmp_path: Path, text: str | bytes) -> Path:
    path = tmp_path / "alerts.toml"
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text)
    return path


def rules_only(*rules: Rule) -> AlertConfig:
    return AlertConfig(rules=rules, offline_s=None, device_errors=False, lag_mb=None)


def health(errors: dict[str, Any] | None = None, backlog: int | None = None) -> dict[str, Any]:
    """A /gateway/health data object of the car's shape (Gateway.health)."""
    devices = {name: {"frames": 10, "errors": n, "errors_by_kind": {}, "reconnects": 0,
                      "drops": 0, "connected": True} for name, n in (errors or {}).items()}
    uplink: dict[str, Any] = ({"configured": False} if backlog is None else
                              {"configured": True, "connected": True, "backlog_bytes": backlog})
    return {"devices": devices, "bus": {}, "logger": {}, "uplink": uplink}


# -- the file ---------------------------------------------------------------------------

def test_load_example(tmp_path: Path) -> None:
    cfg = load_alerts(write(tmp_path, EXAMPLE))
    assert cfg == AlertConfig(
        rules=(Rule("soc_low", "/twin/state", "soc", "<", 0.2, hold_s=5.0,
                    severity="critical", message="SOC {value:.0%} under 20 %"),),
        offline_s=30.0, device_errors=True, device_errors_clear_s=60.0, lag_mb=20.0)
    assert isinstance(cfg.rules[0].hold_s, float)


def test_empty_file_and_false_builtins(tmp_path: Path) -> None:
    assert load_alerts(write(tmp_path, "")) == default_alerts() == AlertConfig()
    cfg = load_alerts(write(tmp_path, "[builtin]\noffline_s = false\nlag_mb = false\n"))
    assert cfg.offline_s is None and cfg.lag_mb is None and cfg.device_errors


def test_docs_example_loads(tmp_path: Path) -> None:
    """Every TOML block of docs/ALERTS.md is a valid alerts file."""
    blocks = re.findall(r"```toml\n(.*?)```", (ROOT / "docs" / "ALERTS.md").read_text(), re.S)
    assert blocks
    for block in blocks:
        load_alerts(write(tmp_path, block))


RULE = 'name = "r"\ntopic = "/t"\nfield = "x"\nop = ">"\nthreshold = 1\n'


@pytest.mark.parametrize(("text", "expected"), [
    ("rule = [", "TOML syntax: "),  # and the line, checked below
    ("[builtin]\nlag_mb = 2 0\n", "TOML syntax: "),
    ("[builtins]\n", "alerts.toml: builtins: unknown key"),
    ("[builtin]\noffline = 3\n", "alerts.toml: builtin.offline: unknown key"),
    ("[builtin]\noffline_s = true\n", "alerts.toml: builtin.offline_s: must be a number or false"),
    ("[builtin]\noffline_s = -1\n", "alerts.toml: builtin.offline_s: must be >= 0"),
    ("[builtin]\nlag_mb = 'x'\n", "alerts.toml: builtin.lag_mb: must be a number"),
    ("[builtin]\ndevice_errors = 1\n", "alerts.toml: builtin.device_errors: must be true or"),
    ("[builtin]\ndevice_errors_clear_s = false\n",
     "alerts.toml: builtin.device_errors_clear_s: must be a number, got False"),
    ("builtin = 3\n", "alerts.toml: builtin: must be a table"),
    ("rule = 5\n", "alerts.toml: rule: must be an array of tables"),
    ("[rule]\n" + RULE, "alerts.toml: rule: must be an array of tables"),
    ("rule = [1]\n", "alerts.toml: rule[1]: must be a table"),
    ("[[rule]]\n" + RULE + "thresh = 2\n", "alerts.toml: rule[1].thresh: unknown key"),
    ("[[rule]]\n" + RULE.replace("threshold = 1\n", ""),
     "alerts.toml: rule[1].threshold: missing"),
    ("[[rule]]\n" + RULE.replace('op = ">"\n', ""), "alerts.toml: rule[1].op: missing"),
    ("[[rule]]\n" + RULE + "[[rule]]\n" + RULE.replace('"r"', '"s"').replace('">"', '"=>"'),
     "alerts.toml: rule[2].op: must be one of > >= < <= == !=, got '=>'"),
    ("[[rule]]\n" + RULE.replace('op = ">"', "op = 1"), "alerts.toml: rule[1].op: must be one"),
    ("[[rule]]\n" + RULE.replace("= 1\n", "= true\n"),
     "alerts.toml: rule[1].threshold: must be a number, got True"),
    ("[[rule]]\n" + RULE.replace("= 1\n", "= '1'\n"),
     "alerts.toml: rule[1].threshold: must be a number"),
    ("[[rule]]\n" + RULE.replace("= 1\n", "= nan\n"),
     "alerts.toml: rule[1].threshold: must be a finite number"),
    ("[[rule]]\n" + RULE + "hold_s = -1\n", "alerts.toml: rule[1].hold_s: must be >= 0"),
    ("[[rule]]\n" + RULE + "hold_s = true\n", "alerts.toml: rule[1].hold_s: must be a number"),
    ("[[rule]]\n" + RULE + "severity = 'fatal'\n",
     "alerts.toml: rule[1].severity: must be one of info warning critical, got 'fatal'"),
    ("[[rule]]\n" + RULE + "[[rule]]\n" + RULE,
     "alerts.toml: rule[2].name: 'r' is already the name of rule[1]"),
    ("[[rule]]\n" + RULE.replace('"r"', '"soc low"'), "alerts.toml: rule[1].name: must match"),
    ("[[rule]]\n" + RULE.replace('"r"', '"' + "x" * 65 + '"'), "rule[1].name: must match"),
    ("[[rule]]\n" + RULE.replace('"r"', "1"), "alerts.toml: rule[1].name: must match"),
    ("[[rule]]\n" + RULE.replace('"r"', '"offline"'), "rule[1].name: 'offline' is the name of"),
    ("[[rule]]\n" + RULE.replace('"r"', '"device_errors:daq"'), "rule[1].name: 'device_"),
    ("[[rule]]\n" + RULE.replace('"/t"', '"t"'), "alerts.toml: rule[1].topic: must be a topic"),
    ("[[rule]]\n" + RULE.replace('"x"', '"a..b"'), "alerts.toml: rule[1].field: must be a"),
    ("[[rule]]\n" + RULE + "message = '{speed} high'\n",
     "alerts.toml: rule[1].message: unknown placeholder {speed}; allowed: {vehicle}"),
    ("[[rule]]\n" + RULE + "message = '{vehicle:.0%}'\n",
     "alerts.toml: rule[1].message: cannot be formatted"),
    ("[[rule]]\n" + RULE + "message = '{} high'\n",
     "alerts.toml: rule[1].message: cannot be formatted"),
    ("[[rule]]\n" + RULE + "message = 3\n", "alerts.toml: rule[1].message: must be a string"),
])
def test_bad_file_names_file_and_key(tmp_path: Path, text: str, expected: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_alerts(write(tmp_path, text))
    msg = str(info.value)
    assert msg.startswith(str(tmp_path / "alerts.toml") + ": ")
    assert expected in msg
    if "syntax" in expected:
        assert re.search(r"line \d", msg)


def test_unreadable_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"nothere\.toml: cannot read"):
        load_alerts(tmp_path / "nothere.toml")
    with pytest.raises(ConfigError, match=re.escape(f"{tmp_path}: cannot read")):
        load_alerts(tmp_path)  # a directory
    with pytest.raises(ConfigError, match=r"alerts\.toml: not UTF-8 text"):
        load_alerts(write(tmp_path, b"\xff\xfe[builtin]\n"))


def test_programmatic_config_checked() -> None:
    with pytest.raises(ConfigError, match=r"rule 'r': op: must be one of"):
        Rule("r", "/t", "x", "=>", 1.0)
    with pytest.raises(ConfigError, match=r"rule 'r': message: unknown placeholder \{nope\}"):
        Rule("r", "/t", "x", ">", 1.0, message="{nope}")
    with pytest.raises(ConfigError, match=r"rule 'r': name: duplicate"):
        AlertConfig(rules=(Rule("r", "/t", "x", ">", 1.0), Rule("r", "/u", "y", "<", 2.0)))
    with pytest.raises(ConfigError, match=r"builtin\.lag_mb: must be >= 0"):
        AlertConfig(lag_mb=-1.0)


# -- rules on records -------------------------------------------------------------------

def test_hold_raise_and_clear() -> None:
    a = RecordAlerts(rules_only(SOC_LOW))
    assert a.feed("car1", "/twin/state", 0, {"soc": 0.1}) == []
    assert a.feed("car1", "/twin/state", 4 * S, {"soc": 0.15}) == []
    assert a.feed("car1", "/twin/state", 4 * S + 1, {"speed_m_s": 3.0}) == []  # no field
    assert a.feed("car1", "/twin/state", 4 * S + 2, {"soc": "x"}) == []  # not a number
    [ev] = a.feed("car1", "/twin/state", 5 * S, {"soc": 0.18})
    assert ev == AlertEvent("car1", "soc_low", "warning", "raised", 5 * S, 0.18,
                            "car1: /twin/state soc = 0.18 < 0.2 for 5 s")
    assert a.active() == {("car1", "soc_low")}
    assert a.feed("car1", "/twin/state", 6 * S, {"soc": 0.1}) == []  # not again
    [ev] = a.feed("car1", "/twin/state", 7 * S, {"soc": 0.3})
    assert (ev.state, ev.t_ns, ev.value, ev.severity) == ("cleared", 7 * S, 0.3, "warning")
    assert "soc_low" in ev.message and a.active() == set()
    # the hold starts again from the next true record, and a false one resets it
    assert a.feed("car1", "/twin/state", 8 * S, {"soc": 0.1}) == []
    assert a.feed("car1", "/twin/state", 12 * S, {"soc": 0.2}) == []  # 0.2 < 0.2 is false
    assert a.feed("car1", "/twin/state", 13 * S, {"soc": 0.1}) == []
    assert a.feed("car1", "/twin/state", 17 * S, {"soc": 0.1}) == []
    assert [e.state for e in a.feed("car1", "/twin/state", 18 * S, {"soc": 0.1})] == ["raised"]


def test_hold_zero_vehicles_and_topics_apart() -> None:
    r = Rule("hot", "/env/temperature", "celsius", ">=", 60, severity="critical")
    a = RecordAlerts(rules_only(r))
    assert a.feed("car1", "/imu/temperature", 0, {"celsius": 99.0}) == []  # another topic
    for bad in (True, float("nan"), float("inf"), None, [1], {"v": 1}, 10**400):
        assert a.feed("car1", "/env/temperature", 0, {"celsius": bad}) == []
    [ev] = a.feed("car1", "/env/temperature", 1, {"celsius": 60})
    assert (ev.rule, ev.severity, ev.value) == ("hot", "critical", 60.0)
    assert isinstance(ev.value, float)
    assert a.feed("car2", "/env/temperature", 2, {"celsius": 20}) == []
    assert a.active() == {("car1", "hot")}


def test_dotted_field_paths() -> None:
    rules = (Rule("daq_err", "/gateway/health", "devices.daq.errors", ">", 3),
             Rule("ch1", "/daq/volts", "volts.1.0", "<", 0))
    a = RecordAlerts(rules_only(*rules))
    assert a.feed("car1", "/gateway/health", 0, {"devices": {"gps": {"errors": 9}}}) == []
    assert a.feed("car1", "/gateway/health", 0, {"devices": 5}) == []
    [ev] = a.feed("car1", "/gateway/health", 1, {"devices": {"daq": {"errors": 4}}})
    assert ev.rule == "daq_err"
    assert a.feed("car1", "/daq/volts", 0, {"volts": [[1.0]]}) == []  # index 1 is missing
    [ev] = a.feed("car1", "/daq/volts", 0, {"volts": [[1.0], [-0.5, 2.0]]})
    assert (ev.rule, ev.value) == ("ch1", -0.5)


def test_restored_active_not_raised_again_but_cleared() -> None:
    r = Rule("soc_low", "/twin/state", "soc", "<", 0.2)
    a = RecordAlerts(rules_only(r), active=[("car1", "soc_low")])
    assert a.active() == {("car1", "soc_low")}
    assert a.feed("car1", "/twin/state", 0, {"soc": 0.1}) == []
    [ev] = a.feed("car1", "/twin/state", S, {"soc": 0.5})
    assert (ev.vehicle, ev.rule, ev.state) == ("car1", "soc_low", "cleared")
    assert [e.state for e in a.feed("car1", "/twin/state", 2 * S, {"soc": 0.1})] == ["raised"]


def test_restored_pairs_of_rules_no_longer_configured_clear() -> None:
    a = RecordAlerts(rules_only(SOC_LOW), active=[("car1", "gone"), ("car1", "offline"),
                                                  ("car1", "uplink_lag")])
    assert a.active() == set()
    assert a.feed("car2", "/x", 0, {}) == []
    events = a.feed("car1", "/x", 7, {})
    assert sorted((e.rule, e.state, e.t_ns) for e in events) == [
        ("gone", "cleared", 7), ("uplink_lag", "cleared", 7)]  # offline: OfflineAlerts'
    assert a.feed("car1", "/x", 8, {}) == []


def test_message_placeholders() -> None:
    r = Rule("soc_low", "/twin/state", "soc", "<", 0.2,
             message="{vehicle}: SOC {value:.0%} under {threshold:.0%} ({topic} {field})")
    [ev] = RecordAlerts(rules_only(r)).feed("car7", "/twin/state", 0, {"soc": 0.18})
    assert ev.message == "car7: SOC 18% under 20% (/twin/state soc)"
    # a message that fails on this vehicle's id: the default one, not an exception
    r = Rule("x", "/t", "v", ">", 1, message="{vehicle[3]}")
    [ev] = RecordAlerts(rules_only(r)).feed("c1", "/t", 0, {"v": 2})
    assert ev.message == "c1: /t v = 2 > 1"


def test_events_json_and_active_pairs() -> None:
    e1 = AlertEvent("car1", "r", "info", "raised", 1, 2.5, "m")
    e2 = AlertEvent("car1", "r", "info", "cleared", 2, None, "m")
    e3 = AlertEvent("car2", "r", "critical", "raised", 3, 1.0, "m")
    obj = json.loads(json.dumps(e1.to_obj()))
    assert obj == {"vehicle": "car1", "rule": "r", "severity": "info", "state": "raised",
                   "t_ns": 1, "value": 2.5, "message": "m"}
    assert AlertEvent(**obj) == e1
    assert active_pairs([e1, e2, e3]) == {("car2", "r")}
    assert active_pairs([e2, e1]) == {("car1", "r")}
    assert active_pairs([]) == set()


# -- the built-ins ----------------------------------------------------------------------

def test_device_errors_rise_clear_and_reset() -> None:
    a = RecordAlerts(AlertConfig(offline_s=None, lag_mb=None, device_errors_clear_s=60))
    assert a.feed("car1", "/gateway/health", 0, health({"daq": 5, "gps": 0})) == []  # baseline
    assert a.feed("car1", "/gateway/health", S, health({"daq": 5, "gps": 0})) == []
    [ev] = a.feed("car1", "/gateway/health", 2 * S, health({"daq": 7, "gps": 0}))
    assert (ev.rule, ev.severity, ev.state, ev.value) == ("device_errors:daq", "warning",
                                                          "raised", 7.0)
    assert "daq" in ev.message and "7" in ev.message
    assert a.feed("car1", "/gateway/health", 30 * S, health({"daq": 8, "gps": 0})) == []
    assert a.feed("car1", "/gateway/health", 89 * S, health({"daq": 8, "gps": 0})) == []
    [ev] = a.feed("car1", "/gateway/health", 90 * S, health({"daq": 8, "gps": 0}))
    assert (ev.rule, ev.state, ev.t_ns, ev.value) == ("device_errors:daq", "cleared", 90 * S, 8)
    assert a.active() == set()
    # the gateway restarted: a lower count is the new baseline, a rise from it raises
    assert a.feed("car1", "/gateway/health", 91 * S, health({"daq": 0, "gps": 0})) == []
    [ev] = a.feed("car1", "/gateway/health", 92 * S, health({"daq": 1, "gps": 0}))
    assert ev.rule == "device_errors:daq" and ev.state == "raised"
    # other vehicles, other topics: apart
    assert a.feed("car2", "/gateway/health", 93 * S, health({"daq": 50})) == []
    assert a.feed("car1", "/twin/state", 93 * S, health({"daq": 50})) == []


def test_device_errors_by_kind_and_odd_shapes() -> None:
    a = RecordAlerts(AlertConfig(offline_s=None, lag_mb=None))
    assert a.feed("car1", "/gateway/health", 0, health({"can": {"crc": 1, "stall": 1}})) == []
    [ev] = a.feed("car1", "/gateway/health", S, health({"can": {"crc": 1, "stall": 2}}))
    assert (ev.rule, ev.value) == ("device_errors:can", 3.0)
    for odd in ({"devices": None}, {"devices": {"can": 5}}, {"devices": {"can": {}}},
                health({"can": "many"}), health({"can": True}), {}):
        assert a.feed("car1", "/gateway/health", 2 * S, odd) == []


def test_device_errors_restored_clear_after_quiet_time() -> None:
    a = RecordAlerts(AlertConfig(offline_s=None, lag_mb=None, device_errors_clear_s=10),
                     active=[("car1", "device_errors:daq")])
    assert a.active() == {("car1", "device_errors:daq")}
    assert a.feed("car1", "/gateway/health", 100 * S, health({"daq": 4})) == []
    assert a.feed("car1", "/gateway/health", 109 * S, health({"daq": 4})) == []
    [ev] = a.feed("car1", "/gateway/health", 110 * S, health({"daq": 4}))
    assert (ev.rule, ev.state) == ("device_errors:daq", "cleared")


def test_device_errors_off() -> None:
    a = RecordAlerts(AlertConfig(device_errors=False, lag_mb=None),
                     active=[("car1", "device_errors:daq")])
    assert [e.state for e in a.feed("car1", "/gateway/health", 0, health({"daq": 1}))] == [
        "cleared"]  # a restored one of a turned-off built-in
    assert a.feed("car1", "/gateway/health", S, health({"daq": 9})) == []


def test_uplink_lag() -> None:
    a = RecordAlerts(AlertConfig(offline_s=None, device_errors=False, lag_mb=50))
    assert a.feed("car1", "/gateway/health", 0, health(backlog=50 * MIB)) == []
    [ev] = a.feed("car1", "/gateway/health", S, health(backlog=60 * MIB))
    assert (ev.rule, ev.severity, ev.state, ev.value) == ("uplink_lag", "warning", "raised",
                                                          60 * MIB)
    assert "60.0 MiB" in ev.message
    assert a.feed("car1", "/gateway/health", 2 * S, health(backlog=55 * MIB)) == []
    assert a.feed("car1", "/gateway/health", 3 * S, health()) == []  # no backlog: unchanged
    assert a.active() == {("car1", "uplink_lag")}
    [ev] = a.feed("car1", "/gateway/health", 4 * S, health(backlog=10 * MIB))
    assert (ev.rule, ev.state, ev.t_ns) == ("uplink_lag", "cleared", 4 * S)
    off = RecordAlerts(NO_BUILTINS)
    assert off.feed("car1", "/gateway/health", 0, health({"daq": 1}, backlog=10**12)) == []
    assert off.feed("car1", "/gateway/health", 1, health({"daq": 9}, backlog=10**12)) == []


def test_health_rules_and_builtins_together() -> None:
    r = Rule("drops", "/gateway/health", "devices.daq.drops", ">", 0)
    a = RecordAlerts(AlertConfig(rules=(r,), offline_s=None, lag_mb=1))
    a.feed("car1", "/gateway/health", 0, health({"daq": 0}))
    data = health({"daq": 1}, backlog=2 * MIB)
    data["devices"]["daq"]["drops"] = 3
    assert sorted(e.rule for e in a.feed("car1", "/gateway/health", S, data)) == [
        "device_errors:daq", "drops", "uplink_lag"]


def test_offline_tick_raise_and_clear() -> None:
    o = OfflineAlerts(AlertConfig(offline_s=60))
    last = 1000 * S
    assert o.tick({"car1": (False, last), "car2": (True, last), "car3": (False, None)},
                  last + 60 * S) == []  # exactly 60 s: not over it
    [ev] = o.tick({"car1": (False, last), "car2": (True, last), "car3": (False, None)},
                  last + 75 * S)
    assert (ev.vehicle, ev.rule, ev.state, ev.t_ns, ev.value) == ("car1", "offline", "raised",
                                                                 last + 75 * S, 75.0)
    assert "car1" in ev.message and "75 s" in ev.message
    assert o.tick({"car1": (False, last)}, last + 90 * S) == []
    assert o.active() == {("car1", "offline")}
    [ev] = o.tick({"car1": (True, last + 95 * S)}, last + 95 * S)
    assert (ev.rule, ev.state, ev.t_ns) == ("offline", "cleared", last + 95 * S)
    assert o.active() == set()


def test_offline_restored_and_turned_off() -> None:
    o = OfflineAlerts(AlertConfig(offline_s=60), active=[("car1", "offline"), ("car1", "x")])
    assert o.active() == {("car1", "offline")}
    assert o.tick({"car1": (False, 0)}, 600 * S) == []  # not raised again
    assert [e.state for e in o.tick({"car1": (True, 600 * S)}, 601 * S)] == ["cleared"]
    off = OfflineAlerts(AlertConfig(offline_s=None), active=[("car1", "offline")])
    assert [e.state for e in off.tick({"car1": (False, 0)}, 600 * S)] == ["cleared"]
    assert off.tick({"car1": (False, 0)}, 6000 * S) == []


# -- the property -----------------------------------------------------------------------

VALUES = st.one_of(st.sampled_from([0.0, 0.25, 0.5, 0.75, 1.0, 1, 0]),
                   st.sampled_from([None, "x", True, float("nan")]))


@settings(max_examples=150, deadline=None)
@given(op=st.sampled_from(sorted(OPS)),
       hold_s=st.one_of(st.just(0.0), st.floats(0.0, 3.0)),
       restored=st.booleans(),
       steps=st.lists(st.tuples(st.integers(0, 1500), VALUES), max_size=60))
def test_events_alternate_and_raise_exactly_after_hold(
        op: str, hold_s: float, restored: bool, steps: list[tuple[int, Any]]) -> None:
    """Raised and cleared alternate, and a raise comes at the first record of a run of
    true conditions that has lasted hold_s; a clear at the first false one after it."""
    rule = Rule("r", "/t", "v", op, 0.5, hold_s=hold_s)
    a = RecordAlerts(rules_only(rule), active=[("car1", "r")] if restored else [])
    active, run_start, t = restored, None, 0
    states: list[str] = []
    for dt_ms, value in steps:
        t += dt_ms * 1_000_000
        events = a.feed("car1", "/t", t, {"v": value})
        numeric = (isinstance(value, (int, float)) and not isinstance(value, bool)
                   and value == value)
        expected: list[str] = []
        if numeric:
            cond = OPS[op](value, 0.5)
            if cond:
                run_start = t if run_start is None else run_start
                if not active and t - run_start >= hold_s * 1e9:
                    expected, active = ["raised"], True
            else:
                run_start = None
                if active:
                    expected, active = ["cleared"], False
        assert [e.state for e in events] == expected
        assert all(e.t_ns == t and e.value == value for e in events)
        states += expected
        assert a.active() == ({("car1", "r")} if active else set())
    # never two raises (or two clears) in a row
    first = "cleared" if restored else "raised"
    assert states == [first if i % 2 == 0 else ({"raised", "cleared"} - {first}).pop()
                      for i in range(len(states))]
