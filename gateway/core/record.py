"""The Record: one timestamped reading, the unit that flows from drivers to every sink."""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from json.encoder import c_make_encoder, encode_basestring_ascii  # type: ignore[attr-defined]
from typing import Any

import orjson

from gateway.core.slots import slot_setter


@dataclass(frozen=True, slots=True, init=False)
class Record:
    """A reading: ``topic``, measurement time ``t_ns`` (UTC ns, gateway clock), ``data``.

    ``recv_ns`` is when the gateway received it (MCAP ``log_time``); it defaults to
    ``t_ns``. ``t_ns`` is None only for offline decodes of captures that carry no time.
    """

    topic: str
    t_ns: int | None
    data: Mapping[str, Any]
    recv_ns: int | None = None

    def __init__(self, topic: str, t_ns: int | None, data: Mapping[str, Any],
                 recv_ns: int | None = None) -> None:
        # The slots' own setters: half the cost of the generated frozen __init__, which
        # goes through object.__setattr__ per field (drivers make thousands per second).
        _SET_TOPIC(self, topic)
        _SET_T_NS(self, t_ns)
        _SET_DATA(self, data)
        _SET_RECV_NS(self, recv_ns)

    @property
    def log_ns(self) -> int | None:
        """The receive time, falling back to the measurement time."""
        return self.recv_ns if self.recv_ns is not None else self.t_ns

    def to_json_obj(self) -> dict[str, Any]:
        """The contract's wire form: ``{"topic", "t_ns", "data"}``."""
        return {"topic": self.topic, "t_ns": self.t_ns, "data": dict(self.data)}

    def to_json(self) -> str:
        """One JSON line (no trailing newline); non-finite floats become null."""
        return json.dumps(_finite(self.to_json_obj()), separators=(",", ":"))


_SET_TOPIC = slot_setter(Record, "topic")
_SET_T_NS = slot_setter(Record, "t_ns")
_SET_DATA = slot_setter(Record, "data")
_SET_RECV_NS = slot_setter(Record, "recv_ns")


def _finite(value: Any) -> Any:
    """Replace NaN/inf by None, recursively: JSON has no spelling for them."""
    if isinstance(value, float):
        return value if value == value and value not in (float("inf"), float("-inf")) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


_STRICT = json.JSONEncoder(allow_nan=False, separators=(",", ":"))  # stateless
# The C encoder behind _STRICT.encode, made once: encode() rebuilds it on every call,
# which is half the cost of a small record. No circular check (records are trees); a
# cycle ends in RecursionError and is then reported by _STRICT, which checks.
_C_ENCODE = None if c_make_encoder is None else c_make_encoder(
    None, _STRICT.default, encode_basestring_ascii, None, ":", ",", False, False, False)


# orjson writes NaN and inf as null itself; the pass-throughs make it refuse what json
# refuses (datetimes, dataclasses) instead of spelling them its own way.
_ORJSON = orjson.dumps
_ORJSON_OPTIONS = orjson.OPT_PASSTHROUGH_DATETIME | orjson.OPT_PASSTHROUGH_DATACLASS


def dumps_data(data: Mapping[str, Any]) -> bytes:
    """Serialise a record's data for a JSON channel (compact, finite, UTF-8): the values
    of ``json.dumps(data, separators=(",", ":"))`` with NaN and inf as null.

    orjson first (5-7x faster on the small dicts drivers make: the logger's largest cost
    at CAN rates); what it refuses (ints beyond 64 bits, non-str keys, float subclasses
    such as numpy's) goes the standard library's way, which also raises as json does.
    """
    obj = data if type(data) is dict else dict(data)
    try:
        return _ORJSON(obj, option=_ORJSON_OPTIONS)
    except TypeError:  # orjson.JSONEncodeError is a TypeError
        pass
    try:  # the common case has nothing to replace: skip the recursive walk
        if _C_ENCODE is not None:
            return "".join(_C_ENCODE(obj, 0)).encode()
        return _STRICT.encode(obj).encode()
    except ValueError:  # NaN or inf somewhere
        return json.dumps(_finite(obj), separators=(",", ":")).encode()
    except RecursionError:
        return _STRICT.encode(obj).encode()  # raises ValueError("Circular reference ...")
