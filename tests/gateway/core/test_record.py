"""dumps_data: compact JSON; NaN and inf become null on the fast and the slow path alike.

Also the Record value object itself (its hand-written __init__)."""

from __future__ import annotations

import dataclasses
import json
import math
from types import MappingProxyType

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gateway.core.record import Record, dumps_data


def test_finite_data_is_compact_json():
    assert dumps_data({"a": 1.5, "b": [1, 2], "c": "x"}) == b'{"a":1.5,"b":[1,2],"c":"x"}'
    assert dumps_data(MappingProxyType({"y": 2})) == b'{"y":2}'


def test_non_finite_values_become_null_anywhere():
    data = {"a": float("nan"), "b": [float("inf"), {"c": float("-inf")}], "d": 1.0}
    assert json.loads(dumps_data(data)) == {"a": None, "b": [None, {"c": None}], "d": 1.0}


def test_same_values_as_json_dumps_and_the_same_bytes_for_plain_data():
    plain = [
        {"id": 1027, "extended": False, "dlc": 8, "data_hex": "00b4", "channel": "can0",
         "remote": False, "error": None},
        {"v": -78.93212127685547, "w": 96.30833435058594, "n": [1, 2.5, [True, None]]},
        {"nested": {"list": [1, 2.5, [True, None]], "tuple": (1, 2)}, "empty": {}},
        {},
    ]
    for data in plain:
        assert dumps_data(data) == json.dumps(data, separators=(",", ":")).encode()
    # orjson spells some floats and non-ASCII its own (valid) way; the fallback takes
    # what orjson refuses (2**70, an int key): the values are json's in every case.
    odd = [
        {"big": 2**70, "neg": -1e-300, "tiny": 1.5e-07, "s": "é\u2603\n\"", 3: "k"},
        {"f64": np.float64(2.5), "i": 7},
        {"small": 5.6553108902456645e-05, "huge": 1e300},
    ]
    for data in odd:
        assert json.loads(dumps_data(data)) == json.loads(json.dumps(data))


@settings(max_examples=300, deadline=None)
@given(st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(),
    lambda children: st.lists(children, max_size=4)
    | st.dictionaries(st.text(max_size=5), children, max_size=4),
    max_leaves=20))
def test_any_json_data_round_trips_with_non_finite_as_null(value):
    data = {"v": value}
    expected = json.loads(json.dumps(_nulled(data)))
    assert json.loads(dumps_data(data)) == expected


def _nulled(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _nulled(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_nulled(v) for v in value]
    return value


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
