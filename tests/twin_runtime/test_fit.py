"""Offline fitting from records: ECM + both SVR variants + motor map, model round trip."""

from __future__ import annotations

import pytest

from tests.twin_runtime.streams import config_for, run_twin, scenario_records, synthetic_records
from twin_runtime.fit import fit_model
from twin_runtime.model import TwinModel

pytest.importorskip("sklearn")


@pytest.mark.slow  # a whole simulated run or many cut points
def test_fit_on_plant_log_and_use_it() -> None:
    records, _, scenario = scenario_records("paper-track-40kmh", 900.0)
    cfg = config_for(scenario)
    model, m = fit_model(records, config=cfg, kt_nm_a=1.2, n_max=800)
    print("\nfit on 15 min of paper-track-40kmh: "
          + ", ".join(f"{k} {m[k]:.1f}" for k in ("persistence_rmse_mv", "ecm_rmse_mv",
                                                  "paper_svr_rmse_mv",
                                                  "residual_svr_rmse_mv")))
    assert m["split"] == "time-ordered" and m["persistence_rmse_mv"] > 0
    assert m["motor_map"] == "fitted" and model.motor_map is not None
    assert model.paper_voltage_model is not None
    assert model.road_load_seed_n is not None
    assert model.ecm is not None and model.ecm.r0_ohm > 0
    back = TwinModel.from_bytes(model.to_bytes())
    assert back.model_id == model.model_id and back.model_id.startswith("fit-")
    tw = run_twin(records, cfg, back)
    assert abs(tw.energy_after_warmup()["consumed_error_pct"]) < 3.0  # type: ignore[index]


def test_fit_without_torque_signal_keeps_base_map() -> None:
    model, m = fit_model(list(synthetic_records(300.0)), n_max=200)
    assert model.motor_map is None and "motor_map" in m


def test_fit_needs_bus_records() -> None:
    with pytest.raises(ValueError, match="/power/bus"):
        fit_model([("/env/wind", 0, {"speed_m_s": 1.0})])
