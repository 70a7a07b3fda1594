"""Model file: round trip, corrupt and wrong-version files, load/save."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from twin_runtime.battery import EcmParams
from twin_runtime.model import (
    FORMAT_VERSION,
    TwinModel,
    default_model,
    load_model,
    save_model,
)
from twin_runtime.motor import default_map
from twin_runtime.svr import RESIDUAL_FEATURES, KernelRegressor, VoltageModel


def _fitted_like() -> TwinModel:
    rng = np.random.default_rng(0)
    reg = KernelRegressor("svr", rng.normal(size=6), rng.uniform(1, 2, 6),
                          rng.normal(size=(40, 6)), rng.normal(size=40), 0.3, 0.2, 100.0, 2.0)
    return TwinModel(model_id="fit-abc", created_utc="2026-12-13T22:00:00+00:00",
                     fitted_on={"n_records": 5}, motor_map=default_map(),
                     ecm=EcmParams(r0_ohm=0.02), road_load_seed_n=111.0,
                     voltage_model=VoltageModel("residual", reg, RESIDUAL_FEATURES),
                     metrics={"persistence_rmse_mv": 12.5})


def test_round_trip_keeps_everything() -> None:
    m = _fitted_like()
    back = TwinModel.from_bytes(m.to_bytes())
    assert back.model_id == "fit-abc" and back.format_version == FORMAT_VERSION
    assert back.ecm == m.ecm
    assert back.motor_map is not None and back.motor_map.eta == m.motor_map.eta  # type: ignore[union-attr]
    assert back.road_load_seed_n == 111.0
    x = np.linspace(-1, 1, 6)
    assert back.voltage_model is not None
    assert back.voltage_model.regressor.predict_one(x) == pytest.approx(
        m.voltage_model.regressor.predict_one(x))  # type: ignore[union-attr]
    assert TwinModel.from_bytes(default_model().to_bytes()).motor_map is None


def test_corrupt_and_wrong_version_rejected() -> None:
    good = json.loads(_fitted_like().to_bytes())
    with pytest.raises(ValueError, match="not valid JSON"):
        TwinModel.from_bytes(b"\x00\x01garbage")
    with pytest.raises(ValueError, match="format"):
        TwinModel.from_bytes(b'{"hello": 1}')
    with pytest.raises(ValueError, match="format_version 99"):
        TwinModel.from_bytes(json.dumps({**good, "format_version": 99}).encode())
    bad = dict(good)
    del bad["ecm"]
    with pytest.raises(ValueError, match="missing key 'ecm'"):
        TwinModel.from_bytes(json.dumps(bad).encode())
    bad = json.loads(json.dumps(good))
    bad["motor_map"]["eta"][0][0] = 7.0
    with pytest.raises(ValueError, match=r"\(0, 1\]"):
        TwinModel.from_bytes(json.dumps(bad).encode())
    bad = json.loads(json.dumps(good))
    bad["voltage_model"]["regressor"]["weights"] = [1.0]
    with pytest.raises(ValueError, match="dual coefficients"):
        TwinModel.from_bytes(json.dumps(bad).encode())


def test_load_save_file(tmp_path: Path) -> None:
    p = tmp_path / "twin-model.json"
    save_model(_fitted_like(), p)
    assert load_model(p).model_id == "fit-abc"
    p.write_bytes(p.read_bytes()[:100])  # truncated
    with pytest.raises(ValueError, match=str(p.name)):
        load_model(p)
