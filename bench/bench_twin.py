"""Digital-twin cost and accuracy: step cost, 30-min replay time, SVR variants.

Prints figures; not a pass/fail test. Streams come from the vehicle plant's own record
generator (firmware_mocks.plant_records); the SVR comparison uses the real Panasonic
18650PF cell data in ../shared/data/battery when present, and the plant's bus otherwise.
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import numpy as np

from firmware_mocks.plant import VehiclePlant
from firmware_mocks.plant_records import plant_records
from firmware_mocks.scenario import load_scenario
from twin_runtime.battery import EcmParams
from twin_runtime.config import TwinConfig
from twin_runtime.fit import battery_series, fit_ecm
from twin_runtime.svr import CellSeries, compare_variants
from twin_runtime.twin import Twin

CELL_DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "battery"
SCENARIOS = ("paper-track-40kmh", "heavy-wide-track", "cloudy-windy")


def _config(scenario: object) -> TwinConfig:
    """What the team knows about its car (``Scenario.team_car``; the tests' rule too)."""
    return TwinConfig(**scenario.team_car())  # type: ignore[attr-defined]


def replay(name: str, duration_s: float) -> dict:
    """Replay a scenario's records through a fresh twin; time it and its steps."""
    scenario = load_scenario(name)
    plant = VehiclePlant(scenario)
    records = list(plant_records(plant, duration_s, seed=1))
    tw = Twin(_config(scenario))
    step_times: list[float] = []
    other = 0.0
    perf = time.perf_counter
    t_all = perf()
    for topic, t_ns, data in records:
        t0 = perf()
        out = tw.on_record(topic, t_ns, data)
        dt = perf() - t0
        if out:
            step_times.append(dt)
        else:
            other += dt
    wall = perf() - t_all
    warm = tw.energy_after_warmup() or {}
    return {"scenario": name, "records": len(records), "replay_s": wall,
            "step_ms_median": float(np.median(step_times)) * 1e3,
            "step_ms_p99": float(np.percentile(step_times, 99)) * 1e3,
            "record_us": other / max(1, len(records) - len(step_times)) * 1e6,
            "steps": len(step_times), "energy": tw.energy(), "after_warmup": warm}


def _cell(path: Path) -> CellSeries:
    a = np.genfromtxt(path, delimiter=",", names=True)
    return CellSeries(a["time_s"], a["current_a"], a["voltage_v"], a["temperature_c"],
                      a["soc_cc"])


def svr_on_cells() -> dict | None:
    """LA92 25 °C → US06 25 °C on the 18650PF cell (None when the data are absent)."""
    if not (CELL_DATA / "pan18650pf_la92_25degC.csv").is_file():
        return None
    c20 = np.genfromtxt(CELL_DATA / "pan18650pf_c20_ocv_25degC.csv", delimiter=",",
                        names=True)
    dis = c20[c20["current_a"] > 0.1]
    grid = np.linspace(0, 1, 21)
    order = np.argsort(dis["soc_cc"])
    ocv = np.maximum.accumulate(np.interp(grid, dis["soc_cc"][order],
                                          dis["voltage_v"][order]) + np.arange(21) * 1e-6)
    base = EcmParams(capacity_ah=2.9973, ocv_soc=tuple(grid), ocv_v=tuple(ocv))
    train = _cell(CELL_DATA / "pan18650pf_la92_25degC.csv")
    ecm, _ = fit_ecm(train, base)
    out = {}
    for label, test in (("US06 25 °C", _cell(CELL_DATA / "pan18650pf_us06_25degC.csv")),
                        ("US06 10 °C", _cell(CELL_DATA / "pan18650pf_us06_10degC.csv"))):
        _, m = compare_variants(train, ecm, n_max=2000, test=test)
        out[label] = m
    _, m = compare_variants(train, ecm, n_max=2000)
    out["LA92 last 30 %"] = m
    return out


def svr_on_plant(duration_s: float) -> dict:
    """The pack of the paper scenario, from its own bus records (time-ordered 70/30)."""
    scenario = load_scenario("paper-track-40kmh")
    records = list(plant_records(VehiclePlant(scenario), duration_s, seed=2))
    base = EcmParams.for_pack(scenario.vehicle.battery_kwh, 108.0)
    series, _ = battery_series(records, base)
    ecm, _ = fit_ecm(series, base)
    _, m = compare_variants(series, ecm, n_max=2000)
    return m


def _print_svr(label: str, m: dict) -> None:
    print(f"  {label:16s} persistence {m['persistence_rmse_mv']:7.1f} mV | ECM "
          f"{m['ecm_rmse_mv']:6.1f} | paper SVR {m['paper_svr_rmse_mv']:7.1f} "
          f"({m['paper_svr_n_sv']} SV, fit {m['paper_svr_fit_s']:.2f} s, "
          f"{m.get('paper_svr_predict_us', float('nan')):.0f} µs) | residual SVR "
          f"{m['residual_svr_rmse_mv']:6.1f} ({m['residual_svr_n_sv']} SV, fit "
          f"{m['residual_svr_fit_s']:.2f} s, {m.get('residual_svr_predict_us', float('nan')):.0f}"
          f" µs) | Nystroem(300) {m['residual_nystroem_rmse_mv']:6.1f} (fit "
          f"{m['residual_nystroem_fit_s']:.2f} s, "
          f"{m.get('residual_nystroem_predict_us', float('nan')):.0f} µs) | chosen "
          f"{m['residual_chosen']}")


def main(argv: list[str] | None = None) -> int:
    """Print the twin's cost and accuracy figures."""
    ap = argparse.ArgumentParser(prog="bench_twin", description=__doc__)
    ap.add_argument("--duration", type=float, default=1800.0, help="simulated seconds")
    ap.add_argument("--no-svr", action="store_true", help="skip the SVR comparison")
    args = ap.parse_args(argv)
    print(f"machine: {platform.machine()} {platform.processor() or ''} "
          f"python {platform.python_version()}")
    print(f"shadow replay, {args.duration:.0f} s of plant_records per scenario:")
    for name in SCENARIOS:
        r = replay(name, args.duration)
        e, w = r["energy"], r["after_warmup"]
        print(f"  {name:18s} {r['records']:6d} records in {r['replay_s']:.2f} s | step "
              f"median {r['step_ms_median']:.3f} ms p99 {r['step_ms_p99']:.3f} ms | other "
              f"records {r['record_us']:.1f} µs | consumed {e['consumed_error_pct']:+.2f} % "
              f"(after 5 min {w.get('consumed_error_pct', float('nan')):+.2f} %) | solar "
              f"{e['solar_error_pct']:+.2f} % (after 5 min "
              f"{w.get('solar_error_pct', float('nan')):+.2f} %)")
    if args.no_svr:
        return 0
    print("battery voltage models (test RMSE, time-ordered; fit time; one-sample predict):")
    cells = svr_on_cells()
    if cells is None:
        print(f"  (real cell data absent: {CELL_DATA})")
    else:
        for label, m in cells.items():
            _print_svr(f"18650PF {label}", m)
    _print_svr("plant pack", svr_on_plant(args.duration))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
