"""The cloud's alert rules: thresholds on the decoded record stream, and the built-ins.

Pure: state machines fed records (:class:`RecordAlerts`) and a clock tick of the
receiver's connection state (:class:`OfflineAlerts`), returning raise/clear events; the
only I/O is :func:`load_alerts` reading the ``--alerts`` TOML file (docs/ALERTS.md).
Storing and pushing the events is the caller's business.
"""

from __future__ import annotations

import math
import operator
import re
import tomllib
from collections.abc import Callable, Iterable, Mapping
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Literal, get_args

from gateway.core.errors import ConfigError

Severity = Literal["info", "warning", "critical"]
SEVERITIES: tuple[str, ...] = get_args(Severity)

OPS: dict[str, Callable[[float, float], bool]] = {
    ">": operator.gt, ">=": operator.ge, "<": operator.lt,
    "<=": operator.le, "==": operator.eq, "!=": operator.ne,
}

NAME_PATTERN = re.compile(r"[A-Za-z0-9_.:-]{1,64}")
HEALTH_TOPIC = "/gateway/health"
OFFLINE = "offline"
UPLINK_LAG = "uplink_lag"
DEVICE_ERRORS = "device_errors:"  # + the device's name
PLACEHOLDERS = ("vehicle", "value", "threshold", "field", "topic")
MIB = 2**20

# What a message is checked against at load: the types it will be formatted with.
_PROBE: dict[str, Any] = {"vehicle": "car1", "value": 0.5, "threshold": 0.5,
                          "field": "soc", "topic": "/twin/state"}
_FORMAT_ERRORS = (KeyError, ValueError, IndexError, AttributeError, TypeError)


def _number_problem(value: Any, minimum: float | None = None) -> str | None:
    """Why ``value`` is not a finite number (>= ``minimum``), or None; a bool is not one."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return f"must be a number, got {value!r}"
    if not math.isfinite(value):
        return f"must be a finite number, got {value!r}"
    if minimum is not None and value < minimum:
        return f"must be >= {minimum:g}, got {value!r}"
    return None


def _message_problem(message: Any) -> str | None:
    """Why ``message`` cannot be formatted with the placeholders, or None."""
    if not isinstance(message, str):
        return f"must be a string, got {message!r}"
    try:
        message.format_map(_PROBE)
    except KeyError as exc:
        return (f"unknown placeholder {{{exc.args[0]}}}; allowed: "
                + " ".join(f"{{{p}}}" for p in PLACEHOLDERS))
    except _FORMAT_ERRORS as exc:
        return f"cannot be formatted: {exc}"
    return None


def _rule_problem(v: Mapping[str, Any]) -> tuple[str, str] | None:
    """The first (key, reason) wrong in a rule's values, or None."""
    name = v["name"]
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name):
        return "name", f"must match {NAME_PATTERN.pattern}, got {name!r}"
    if name in (OFFLINE, UPLINK_LAG) or name.startswith(DEVICE_ERRORS):
        return "name", f"{name!r} is the name of a built-in rule"
    topic = v["topic"]
    if not isinstance(topic, str) or not topic.startswith("/"):
        return "topic", f"must be a topic starting with '/', got {topic!r}"
    fld = v["field"]
    if not isinstance(fld, str) or not all(fld.split(".")):
        return "field", f"must be a dotted path like 'soc' or 'devices.daq.errors', got {fld!r}"
    if not isinstance(v["op"], str) or v["op"] not in OPS:
        return "op", f"must be one of {' '.join(OPS)}, got {v['op']!r}"
    for key, minimum in (("threshold", None), ("hold_s", 0.0)):
        why = _number_problem(v[key], minimum)
        if why:
            return key, why
    if v["severity"] not in SEVERITIES:
        return "severity", f"must be one of {' '.join(SEVERITIES)}, got {v['severity']!r}"
    why = _message_problem(v["message"])
    return ("message", why) if why else None


@dataclass(frozen=True, slots=True)
class Rule:
    """A threshold on one numeric field of one topic, held for a while before it raises."""

    name: str  # unique; [A-Za-z0-9_.:-]{1,64}
    topic: str
    field: str  # dotted path into data, e.g. "soc" or "devices.daq.errors"
    op: str  # one of OPS
    threshold: float
    hold_s: float = 0.0  # the condition must hold this long (record time) before it raises
    severity: Severity = "warning"
    message: str = ""  # {vehicle} {value} {threshold} {field} {topic}; "" = a default one

    def __post_init__(self) -> None:
        problem = _rule_problem({f.name: getattr(self, f.name) for f in fields(self)})
        if problem:
            raise ConfigError(f"rule {self.name!r}: {problem[0]}: {problem[1]}")


def _builtin_problem(key: str, value: Any) -> str | None:
    """Why ``value`` is wrong for the ``[builtin]`` setting ``key``, or None."""
    if key == "device_errors":
        return None if isinstance(value, bool) else f"must be true or false, got {value!r}"
    if value is None and key in ("offline_s", "lag_mb"):
        return None
    return _number_problem(value, 0.0)


@dataclass(frozen=True, slots=True)
class AlertConfig:
    """The rules of ``--alerts`` and the built-ins' settings."""

    rules: tuple[Rule, ...] = ()
    offline_s: float | None = 60.0  # built-in "offline": not connected for longer; None = off
    device_errors: bool = True  # built-in "device_errors:<device>": its error count rose
    device_errors_clear_s: float = 60.0  # cleared when it has not risen for this long
    lag_mb: float | None = 50.0  # built-in "uplink_lag": car's backlog over this; None = off

    def __post_init__(self) -> None:
        for key in ("offline_s", "device_errors", "device_errors_clear_s", "lag_mb"):
            why = _builtin_problem(key, getattr(self, key))
            if why:
                raise ConfigError(f"alert config: builtin.{key}: {why}")
        seen: set[str] = set()
        for r in self.rules:
            if r.name in seen:
                raise ConfigError(f"alert config: rule {r.name!r}: name: duplicate")
            seen.add(r.name)


def default_alerts() -> AlertConfig:
    """The built-ins at their defaults and no rules: what the cloud runs without --alerts."""
    return AlertConfig()


_RULE_KEYS = tuple(f.name for f in fields(Rule))
_RULE_REQUIRED = ("name", "topic", "field", "op", "threshold")
_RULE_DEFAULTS = {f.name: f.default for f in fields(Rule) if f.name not in _RULE_REQUIRED}
_BUILTIN_KEYS = ("offline_s", "device_errors", "device_errors_clear_s", "lag_mb")


def _unknown(table: Mapping[str, Any], allowed: Iterable[str]) -> str | None:
    """The first key of ``table`` not in ``allowed``, or None."""
    allowed = set(allowed)
    return next((k for k in table if k not in allowed), None)


def _parse_builtin(doc: Any, src: str) -> dict[str, Any]:
    """``[builtin]`` as AlertConfig keyword arguments (false → None where it turns one off)."""
    if not isinstance(doc, dict):
        raise ConfigError(f"{src}: builtin: must be a table ([builtin]), got {doc!r}")
    key = _unknown(doc, _BUILTIN_KEYS)
    if key is not None:
        raise ConfigError(f"{src}: builtin.{key}: unknown key; allowed: "
                          + " ".join(_BUILTIN_KEYS))
    out: dict[str, Any] = {}
    for key, value in doc.items():
        if key in ("offline_s", "lag_mb") and value is False:
            out[key] = None
            continue
        if key in ("offline_s", "lag_mb") and value is True:
            raise ConfigError(f"{src}: builtin.{key}: must be a number or false, got true")
        why = _builtin_problem(key, value)
        if why:
            raise ConfigError(f"{src}: builtin.{key}: {why}")
        out[key] = value if key == "device_errors" else float(value)
    return out


def _parse_rule(doc: Any, where: str) -> Rule:
    """One ``[[rule]]`` table; ``where`` (file: rule[n]) prefixes every error."""
    if not isinstance(doc, dict):
        raise ConfigError(f"{where}: must be a table ([[rule]]), got {doc!r}")
    key = _unknown(doc, _RULE_KEYS)
    if key is not None:
        raise ConfigError(f"{where}.{key}: unknown key; allowed: " + " ".join(_RULE_KEYS))
    missing = next((k for k in _RULE_REQUIRED if k not in doc), None)
    if missing is not None:
        raise ConfigError(f"{where}.{missing}: missing (required: {' '.join(_RULE_REQUIRED)})")
    values = {**_RULE_DEFAULTS, **doc}
    problem = _rule_problem(values)
    if problem:
        raise ConfigError(f"{where}.{problem[0]}: {problem[1]}")
    values["threshold"] = float(values["threshold"])
    values["hold_s"] = float(values["hold_s"])
    return Rule(**values)


def _parse(doc: dict[str, Any], src: str) -> AlertConfig:
    """The parsed TOML document as an AlertConfig; ConfigError naming ``src`` and the key."""
    key = _unknown(doc, ("builtin", "rule"))
    if key is not None:
        raise ConfigError(f"{src}: {key}: unknown key; allowed: builtin rule")
    builtin = _parse_builtin(doc.get("builtin", {}), src)
    tables = doc.get("rule", [])
    if not isinstance(tables, list):
        raise ConfigError(f"{src}: rule: must be an array of tables ([[rule]]), got {tables!r}")
    rules: list[Rule] = []
    first: dict[str, int] = {}
    for i, table in enumerate(tables, 1):
        rule = _parse_rule(table, f"{src}: rule[{i}]")
        if rule.name in first:
            raise ConfigError(f"{src}: rule[{i}].name: {rule.name!r} is already the name "
                              f"of rule[{first[rule.name]}]")
        first[rule.name] = i
        rules.append(rule)
    return AlertConfig(rules=tuple(rules), **builtin)


def load_alerts(path: Path) -> AlertConfig:
    """The ``--alerts`` file; ConfigError naming the file and the key for any bad input."""
    src = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{src}: not UTF-8 text (byte {exc.start})") from None
    except OSError as exc:
        raise ConfigError(f"{src}: cannot read: {exc.strerror or exc}") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        where = "" if "line" in str(exc) else f" (line {text.count(chr(10)) + 1})"
        raise ConfigError(f"{src}: TOML syntax: {exc}{where}") from None
    return _parse(doc, src)


# -- events -------------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class AlertEvent:
    """One rule raised or cleared for one vehicle; ``AlertEvent(**e.to_obj())`` is ``e``."""

    vehicle: str
    rule: str
    severity: Severity
    state: Literal["raised", "cleared"]
    t_ns: int  # the record's measurement time (a tick's time for "offline")
    value: float | None
    message: str

    def to_obj(self) -> dict[str, Any]:
        """The JSON form: the field names as keys."""
        return asdict(self)


def active_pairs(events: Iterable[AlertEvent]) -> set[tuple[str, str]]:
    """The (vehicle, rule) pairs whose last event (``events`` oldest first) is a raise."""
    last: dict[tuple[str, str], str] = {}
    for e in events:
        last[(e.vehicle, e.rule)] = e.state
    return {k for k, state in last.items() if state == "raised"}


def _number(value: Any) -> float | None:
    """``value`` as a float when it is a finite int/float (not a bool), else None."""
    if type(value) is float:  # the common case first
        return value if math.isfinite(value) else None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    try:
        f = float(value)
    except OverflowError:
        return None
    return f if math.isfinite(f) else None


_MISSING = object()


def _resolve(data: Any, path: tuple[str, ...]) -> Any:
    """``data`` at the dotted ``path`` (a digit segment indexes a list), or _MISSING."""
    for key in path:
        if isinstance(data, (dict, Mapping)):  # a decoded record's dict: the fast check
            data = data.get(key, _MISSING)
            if data is _MISSING:
                return _MISSING
        elif isinstance(data, list) and key.isdigit() and int(key) < len(data):
            data = data[int(key)]
        else:
            return _MISSING
    return data


def _error_count(errors: Any) -> int | None:
    """A device's ``errors``: an int, or a dict by kind counted as the sum; else None."""
    if isinstance(errors, int) and not isinstance(errors, bool):
        return errors
    if isinstance(errors, Mapping):
        total = 0
        for n in errors.values():
            if isinstance(n, bool) or not isinstance(n, int):
                return None
            total += n
        return total
    return None


@dataclass(frozen=True, slots=True)
class _Compiled:
    """A rule made ready to evaluate: its path split, operator and hold looked up once."""

    rule: Rule
    path: tuple[str, ...]
    test: Callable[[float, float], bool]
    hold_ns: float

    @classmethod
    def of(cls, rule: Rule) -> _Compiled:
        return cls(rule, tuple(rule.field.split(".")), OPS[rule.op], rule.hold_s * 1e9)


@dataclass(slots=True)
class _Device:
    """One device of one vehicle: its last error count and when it last rose."""

    rule: str  # "device_errors:<device>"
    count: int | None = None
    last_rise_ns: int | None = None


def _rule_message(r: Rule, vehicle: str, value: float) -> str:
    """The raise message: the rule's own, formatted, else 'car1: /t field = v < th'."""
    if r.message:
        try:
            return r.message.format_map({"vehicle": vehicle, "value": value,
                                         "threshold": r.threshold, "field": r.field,
                                         "topic": r.topic})
        except _FORMAT_ERRORS:
            pass  # e.g. {vehicle[9]} of a short id: the default one then
    held = f" for {r.hold_s:g} s" if r.hold_s else ""
    return f"{vehicle}: {r.topic} {r.field} = {value:g} {r.op} {r.threshold:g}{held}"


class RecordAlerts:
    """The rules evaluated on the decoded stream of records, state per (vehicle, rule)."""

    def __init__(self, cfg: AlertConfig, active: Iterable[tuple[str, str]] = ()) -> None:
        """``active``: pairs raised before a restart, not raised again, cleared as usual.

        A restored pair of a rule no longer configured is cleared on that vehicle's next
        record ("offline" is left to :class:`OfflineAlerts`)."""
        self.cfg = cfg
        by_topic: dict[str, list[_Compiled]] = {}
        for r in cfg.rules:
            by_topic.setdefault(r.topic, []).append(_Compiled.of(r))
        self._health = cfg.device_errors or cfg.lag_mb is not None
        if self._health:
            by_topic.setdefault(HEALTH_TOPIC, [])
        self._by_topic = {t: tuple(rs) for t, rs in by_topic.items()}
        self._lag_bytes = None if cfg.lag_mb is None else cfg.lag_mb * MIB
        self._clear_ns = cfg.device_errors_clear_s * 1e9
        self._active: set[tuple[str, str]] = set()
        self._since: dict[tuple[str, str], int] = {}  # the hold's start of a true condition
        self._devices: dict[str, dict[str, _Device]] = {}
        self._orphans: dict[str, list[str]] = {}
        names = {r.name for r in cfg.rules}
        if cfg.lag_mb is not None:
            names.add(UPLINK_LAG)
        for vehicle, rule in active:
            if rule in names:
                self._active.add((vehicle, rule))
            elif rule.startswith(DEVICE_ERRORS) and cfg.device_errors:
                self._active.add((vehicle, rule))
                dev = rule[len(DEVICE_ERRORS):]
                self._devices.setdefault(vehicle, {})[dev] = _Device(rule)
            elif rule != OFFLINE:
                self._orphans.setdefault(vehicle, []).append(rule)

    def active(self) -> set[tuple[str, str]]:
        """The (vehicle, rule) pairs raised now."""
        return set(self._active)

    def feed(self, vehicle: str, topic: str, t_ns: int,
             data: Mapping[str, Any]) -> list[AlertEvent]:
        """One decoded record: the events it causes (usually none)."""
        rules = self._by_topic.get(topic)
        if rules is None and not self._orphans:
            return []  # the common case: one lookup
        out: list[AlertEvent] = []
        if self._orphans and vehicle in self._orphans:
            out.extend(AlertEvent(vehicle, rule, "info", "cleared", t_ns, None,
                                  f"{vehicle}: {rule} cleared: no longer configured")
                       for rule in self._orphans.pop(vehicle))
        if rules is None:
            return out
        active, since = self._active, self._since
        for c in rules:
            value = _number(_resolve(data, c.path))
            if value is None:
                continue
            r = c.rule
            key = (vehicle, r.name)
            if c.test(value, r.threshold):
                if key in active:
                    continue
                start = since.setdefault(key, t_ns)
                if t_ns - start >= c.hold_ns:
                    del since[key]
                    active.add(key)
                    out.append(AlertEvent(vehicle, r.name, r.severity, "raised", t_ns, value,
                                          _rule_message(r, vehicle, value)))
            else:
                since.pop(key, None)
                if key in active:
                    active.discard(key)
                    out.append(AlertEvent(
                        vehicle, r.name, r.severity, "cleared", t_ns, value,
                        f"{vehicle}: {r.name} cleared: {r.topic} {r.field} = {value:g}"))
        if self._health and topic == HEALTH_TOPIC:
            if self.cfg.device_errors:
                self._device_errors(vehicle, t_ns, data, out)
            if self._lag_bytes is not None:
                self._uplink_lag(vehicle, t_ns, data, out)
        return out

    def _device_errors(self, vehicle: str, t_ns: int, data: Mapping[str, Any],
                       out: list[AlertEvent]) -> None:
        """Per device: a rise of its error count raises, no rise for a while clears."""
        devices = self._devices.setdefault(vehicle, {})
        health = data.get("devices")
        rose: set[str] = set()
        if isinstance(health, Mapping):
            for name, h in health.items():
                count = _error_count(h.get("errors")) if isinstance(h, Mapping) else None
                if count is None:
                    continue
                dev = devices.get(name)
                if dev is None:
                    dev = devices[name] = _Device(f"{DEVICE_ERRORS}{name}")
                before, dev.count = dev.count, count
                if before is None or count <= before:
                    continue  # the first count, or a new baseline (the gateway restarted)
                dev.last_rise_ns = t_ns
                rose.add(name)
                key = (vehicle, dev.rule)
                if key not in self._active:
                    self._active.add(key)
                    out.append(AlertEvent(
                        vehicle, dev.rule, "warning", "raised", t_ns, float(count),
                        f"{vehicle}: device {name}: errors rose from {before} to {count}"))
        for name, dev in devices.items():
            key = (vehicle, dev.rule)
            if key not in self._active or name in rose:
                continue
            if dev.last_rise_ns is None:  # restored: the clock starts at its first record
                dev.last_rise_ns = t_ns
            if t_ns - dev.last_rise_ns >= self._clear_ns:
                self._active.discard(key)
                out.append(AlertEvent(
                    vehicle, dev.rule, "warning", "cleared", t_ns,
                    None if dev.count is None else float(dev.count),
                    f"{vehicle}: device {name}: errors have not risen for "
                    f"{self.cfg.device_errors_clear_s:g} s (count {dev.count})"))

    def _uplink_lag(self, vehicle: str, t_ns: int, data: Mapping[str, Any],
                    out: list[AlertEvent]) -> None:
        """The car's uplink backlog over ``lag_mb`` MiB raises, at or under it clears."""
        uplink = data.get("uplink")
        backlog = _number(uplink.get("backlog_bytes")) if isinstance(uplink, Mapping) else None
        if backlog is None:
            return
        assert self._lag_bytes is not None and self.cfg.lag_mb is not None
        key = (vehicle, UPLINK_LAG)
        mib = backlog / MIB
        if backlog > self._lag_bytes:
            if key not in self._active:
                self._active.add(key)
                out.append(AlertEvent(
                    vehicle, UPLINK_LAG, "warning", "raised", t_ns, backlog,
                    f"{vehicle}: uplink backlog {mib:.1f} MiB > {self.cfg.lag_mb:g} MiB"))
        elif key in self._active:
            self._active.discard(key)
            out.append(AlertEvent(vehicle, UPLINK_LAG, "warning", "cleared", t_ns, backlog,
                                  f"{vehicle}: uplink backlog {mib:.1f} MiB, caught up"))


class OfflineAlerts:
    """The built-in 'offline' rule, evaluated on a clock tick from the receiver's
    connection state (no record comes from a car that is away)."""

    def __init__(self, cfg: AlertConfig, active: Iterable[tuple[str, str]] = ()) -> None:
        """``active``: restored pairs; only the "offline" ones are this rule's."""
        self.cfg = cfg
        self._limit_ns = None if cfg.offline_s is None else cfg.offline_s * 1e9
        self._active = {(v, r) for v, r in active if r == OFFLINE}

    def active(self) -> set[tuple[str, str]]:
        """The (vehicle, "offline") pairs raised now."""
        return set(self._active)

    def tick(self, vehicles: Mapping[str, tuple[bool, int | None]],
             now_ns: int) -> list[AlertEvent]:
        """``vehicles``: id -> (online now, last seen ns or None); the events at ``now_ns``.

        Raised when offline and last seen more than ``offline_s`` ago, cleared when
        online again (or, the rule turned off, at once for any restored pair)."""
        out: list[AlertEvent] = []
        if self._limit_ns is None:
            out.extend(AlertEvent(v, OFFLINE, "warning", "cleared", now_ns, None,
                                  f"{v}: offline alert cleared: no longer configured")
                       for v, _ in sorted(self._active))
            self._active.clear()
            return out
        for vehicle, (online, last_seen_ns) in vehicles.items():
            key = (vehicle, OFFLINE)
            if online:
                if key in self._active:
                    self._active.discard(key)
                    out.append(AlertEvent(vehicle, OFFLINE, "warning", "cleared", now_ns,
                                          None, f"{vehicle}: online again"))
            elif (key not in self._active and last_seen_ns is not None
                  and now_ns - last_seen_ns > self._limit_ns):
                self._active.add(key)
                away_s = (now_ns - last_seen_ns) / 1e9
                out.append(AlertEvent(
                    vehicle, OFFLINE, "warning", "raised", now_ns, away_s,
                    f"{vehicle}: offline for {away_s:.0f} s (over {self.cfg.offline_s:g} s)"))
        return out
