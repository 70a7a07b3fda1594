"""dumps_data: compact JSON; NaN and inf become null on the fast and the slow path alike.

Also the Record value object itself (its hand-written __init__)."""

from __future__ import annotations

import dataclasses
import json
from types import MappingProxyType

import pytest

from gateway.record import Record, dumps_data


def test_finite_data_is_compact_json():
    assert dumps_data({"a": 1.5, "b": [1, 2], "c": "x"}) == b'{"a":1.5,"b":[1,2],"c":"x"}'
    assert dumps_data(MappingProxyType({"y": 2})) == b'{"y":2}'


def test_non_finite_values_become_null_anywhere():
    data = {"a": float("nan"), "b": [float("inf"), {"c": float("-inf")}], "d": 1.0}
    assert json.loads(dumps_data(data)) == {"a": None, "b": [None, {"c": None}], "d": 1.0}


def test_same_bytes_as_json_dumps():
    cases = [
        {"id": 1027, "extended": False, "dlc": 8, "data_hex": "00b4", "channel": "can0",
         "remote": False, "error": None},
        {"v": -78.93212127685547, "big": 2**70, "neg": -1e-300, "s": "é\u2603\n\"", 3: "k"},
        {"nested": {"list": [1, 2.5, [True, None]], "tuple": (1, 2)}, "empty": {}},
        {},
    ]
    for data in cases:
        assert dumps_data(data) == json.dumps(data, separators=(",", ":")).encode()


def test_unencodable_data_raises_like_json():
    with pytest.raises(TypeError, match="not JSON serializable"):
        dumps_data({"x": object()})
    with pytest.raises(TypeError):
        dumps_data({(1, 2): 1})  # a key JSON cannot spell
    loop: dict[str, object] = {}
    loop["self"] = loop
    with pytest.raises(ValueError, match="Circular"):
        dumps_data(loop)


def test_record_is_frozen_and_keeps_its_dataclass_behaviour():
    rec = Record("/env/wind", 5, {"speed_m_s": 1.0})
    assert (rec.topic, rec.t_ns, rec.data, rec.recv_ns, rec.log_ns) == (
        "/env/wind", 5, {"speed_m_s": 1.0}, None, 5)
    assert rec == Record("/env/wind", 5, {"speed_m_s": 1.0}, None)
    assert dataclasses.replace(rec, recv_ns=7).log_ns == 7
    assert repr(rec) == "Record(topic='/env/wind', t_ns=5, data={'speed_m_s': 1.0}, recv_ns=None)"
    with pytest.raises(dataclasses.FrozenInstanceError):
        rec.topic = "/x"  # type: ignore[misc]
    assert Record(topic="/a", t_ns=None, data={}, recv_ns=3).log_ns == 3
