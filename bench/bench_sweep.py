"""The twin's randomized validation sweep (issue #18): seeded random scenarios, each a full
``sungate demo`` run (plant → emulators → drivers → gateway → twin), judged on the
``/twin/*`` records of its log; prints the error distribution (docs/TWIN.md).

The twin gets only the team's figures (``Scenario.team_car``); the plant is re-simulated
here only to *report* truth (its SOC at the end). ``--fast`` steps the twin in-process on
``plant_records`` instead (no ptys, drivers or logger: for iterating on the learners).

    python bench/bench_sweep.py --count 40 --duration 1800 --speedup 30 --json sweep.json

A demo run whose gateway did not measure what the plant consumed (a starved host: late
start, DAQ restarts) is flagged ``STARVED``, run again (``--retries``) and left out of the
distribution.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from firmware_mocks.plant import VehiclePlant
from firmware_mocks.scenario import Scenario, load_scenario
from firmware_mocks.scenario_sweep import GENERATOR_VERSION, write_sweep

SEED = 18
TARGET_CONSUMED_PCT = 3.0
TARGET_SOLAR_PCT = 2.0
TARGET_SOC_POINTS = 2.0
#: A demo run whose gateway measured this much less or more than the plant consumed (the
#: same window), or left this share of the run unmeasured, was starved by its host (late
#: start, DAQ restarts): the measurement is off, not the twin; it is run again.
STARVED_SHARE = 0.05
SUNGATE = Path(sys.executable).with_name("sungate")


def _scenario_facts(sc: Scenario) -> dict[str, Any]:
    ve, we, tr, dr = sc.vehicle, sc.weather, sc.track, sc.driver
    return {"mass_kg": ve.mass_kg, "crr": ve.crr, "speed_kmh": dr.target_speed_kmh,
            "accel_s": dr.accel_time_s, "wind_m_s": we.wind_m_s,
            "temperature_c": we.temperature_c, "irradiance_w_m2": we.irradiance_w_m2,
            "lap_m": tr.length_m, "radius_m": tr.curve_radius_m, "aux_w": ve.aux_power_w,
            "max_torque_nm": ve.motor_max_torque_nm, "battery_kwh": ve.battery_kwh,
            "initial_soc": ve.initial_soc}


def _result(sc: Scenario, duration_s: float, energy: dict, params: dict, state: dict,
            truth_soc: float, wall_s: float) -> dict[str, Any]:
    soc = state.get("soc")
    return {"scenario": sc.name, **_scenario_facts(sc), "wall_s": round(wall_s, 1),
            "consumed_pct": energy.get("consumed_error_pct"),
            "consumed_warm_pct": params.get("consumed_error_after_warmup_pct"),
            "solar_pct": energy.get("solar_error_pct"),
            "solar_warm_pct": params.get("solar_error_after_warmup_pct"),
            "measured_consumed_kwh": energy.get("measured_consumed_kwh"),
            "twin_consumed_kwh": energy.get("twin_consumed_kwh"),
            "soc_twin": soc, "soc_truth": truth_soc,
            "soc_err_points": None if soc is None else (soc - truth_soc) * 100.0,
            "duration_s": duration_s, "params": params}


def _truth_soc(sc: Scenario, duration_s: float) -> float:
    """The plant's SOC at the end (re-simulated: the plant is deterministic per seed)."""
    return float(VehiclePlant(sc).totals(duration_s).soc)


def run_fast(path: Path, duration_s: float) -> dict[str, Any]:
    """The twin stepped in-process on the plant's own records (no devices)."""
    from firmware_mocks.plant_records import plant_records
    from twin_runtime.config import TwinConfig
    from twin_runtime.twin import Twin

    t0 = time.monotonic()
    sc = load_scenario(str(path))
    plant = VehiclePlant(sc)
    tw = Twin(TwinConfig.from_mapping(sc.team_car()))
    for rec in plant_records(plant, duration_s, seed=1):
        tw.on_record(*rec)
    return _result(sc, duration_s, tw.energy(), tw.params(), tw.state(),
                   float(plant.totals(duration_s).soc), time.monotonic() - t0)


def run_demo(path: Path, duration_s: float, speedup: float, workdir: Path,
             keep_logs: bool = False) -> dict[str, Any]:
    """One ``sungate demo --scenario FILE`` run; the figures from its log's /twin/* records."""
    from gateway.mcaplog.reader import iter_messages

    sc = load_scenario(str(path))
    data = workdir / sc.name
    summary = workdir / f"{sc.name}.summary.json"
    t0 = time.monotonic()
    cmd = [str(SUNGATE), "demo", "--scenario", str(path), "--duration", repr(duration_s),
           "--speedup", repr(speedup), "--data", str(data), "--summary", str(summary)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=duration_s / speedup
                         + 300, check=False)
    wall = time.monotonic() - t0
    # exit status 1 with a summary: the run finished but the uplink did not ship it all
    # (a starved host); the twin's records are in the car's log all the same
    if not summary.exists():
        return {"scenario": sc.name, **_scenario_facts(sc), "failed": True,
                "stderr": res.stderr[-2000:], "stdout": res.stdout[-1000:]}
    last: dict[str, dict] = {}
    wanted = {"/twin/params", "/twin/state", "/twin/energy"}
    for seg in sorted((data / "car").rglob("seg-*.mcap")):
        for m in iter_messages(seg, select=lambda t, _a, _b: t in wanted):
            last[m.topic] = m.data
    if not keep_logs:  # ~20 MB per simulated 15 minutes
        shutil.rmtree(data, ignore_errors=True)
    out = _result(sc, duration_s, last.get("/twin/energy", {}), last.get("/twin/params", {}),
                  last.get("/twin/state", {}), _truth_soc(sc, duration_s), wall)
    s = json.loads(summary.read_text())
    out["summary_energy"] = s.get("energy")
    out["plant"] = s.get("plant")
    out["coverage"] = s.get("coverage")
    out["health"] = s.get("health")
    out["starved"] = starved(s, duration_s)
    out["exit_status"] = res.returncode
    return out


def starved(summary: dict[str, Any], duration_s: float) -> str | None:
    """Why a demo run's measurement cannot judge the twin (None: it can): the gateway's
    own consumption against the plant's over the run, and the unmeasured time."""
    measured = (summary.get("energy") or {}).get("measured_consumed_kwh")
    truth = (summary.get("plant") or {}).get("consumed_kwh")
    if not measured or not truth:
        return "no measured or no plant consumption"
    if abs(measured / truth - 1.0) > STARVED_SHARE:
        return f"measured {measured:.3f} kWh against the plant's {truth:.3f}"
    gaps = (summary.get("coverage") or {}).get("bus_unmeasured_s") or 0.0
    if gaps > STARVED_SHARE * duration_s:
        return f"{gaps:.0f} s unmeasured"
    return None


def _dist(values: list[Any]) -> dict[str, float]:
    a = np.abs(np.array([v for v in values if v is not None and math.isfinite(v)]))
    if not len(a):
        return {"n": 0}
    return {"n": len(a), "median": float(np.median(a)),
            "p95": float(np.percentile(a, 95)), "worst": float(a.max())}


def distribution(results: list[dict[str, Any]], starved_too: bool = False
                 ) -> dict[str, dict[str, float]]:
    """Median, p95 and worst of |error| per figure over the runs that finished (and,
    unless ``starved_too``, whose host did not starve them)."""
    ok = [r for r in results if not r.get("failed") and (starved_too or not r.get("starved"))]
    return {key: _dist([r.get(key) for r in ok])
            for key in ("consumed_warm_pct", "consumed_pct", "solar_warm_pct", "solar_pct",
                        "soc_err_points")}


def failures(results: list[dict[str, Any]]) -> list[str]:
    """The scenarios outside the targets, with the figure that misses."""
    out = []
    for r in results:
        if r.get("failed"):
            out.append(f"{r['scenario']}: the demo run failed")
            continue
        if r.get("starved"):
            out.append(f"{r['scenario']}: host-starved run, not judged ({r['starved']})")
            continue
        why = []
        if r["consumed_warm_pct"] is None or abs(r["consumed_warm_pct"]) > TARGET_CONSUMED_PCT:
            why.append(f"consumed after 5 min {r['consumed_warm_pct']}")
        for key in ("solar_warm_pct", "solar_pct"):
            if r[key] is not None and abs(r[key]) > TARGET_SOLAR_PCT:
                why.append(f"{key} {r[key]:+.2f}")
        if r["soc_err_points"] is None or abs(r["soc_err_points"]) > TARGET_SOC_POINTS:
            why.append(f"SOC {r['soc_err_points']}")
        if why:
            out.append(f"{r['scenario']}: " + ", ".join(why))
    return out


def _fmt(x: Any, spec: str = "+6.2f") -> str:
    return format(x, spec) if isinstance(x, (int, float)) else "  --  "


def print_results(results: list[dict[str, Any]]) -> None:
    """One line per scenario, then the distribution and the misses."""
    print(f"{'scenario':10s} {'kg':>4s} {'crr':>6s} {'km/h':>4s} {'Tmax':>4s} {'lap':>5s} "
          f"{'R':>4s} | {'cons':>6s} {'>5min':>6s} | {'solar':>6s} {'>5min':>6s} | "
          f"{'SOC pt':>6s} | rl_upd k_T2   F0")
    for r in results:
        if r.get("failed"):
            print(f"{r['scenario']:10s} FAILED {r.get('stderr', '')[-200:]}")
            continue
        p = r["params"]
        print(f"{r['scenario']:10s} {r['mass_kg']:4.0f} {r['crr']:6.4f} {r['speed_kmh']:4.0f} "
              f"{r['max_torque_nm']:4.0f} {r['lap_m']:5.0f} {r['radius_m']:4.0f} | "
              f"{_fmt(r['consumed_pct'])} {_fmt(r['consumed_warm_pct'])} | "
              f"{_fmt(r['solar_pct'])} {_fmt(r['solar_warm_pct'])} | "
              f"{_fmt(r['soc_err_points'], '+6.2f')} | {p.get('road_load_updates', 0):6d} "
              f"{_fmt(p.get('torque_loss_w_nm2'), '.3f')} {_fmt(p.get('road_load_n'), '.0f')}"
              + (f"  STARVED: {r['starved']}" if r.get("starved") else ""))
    for starved_too, what in ((False, "runs the host did not starve"),
                              (True, "every run, starved ones too")):
        print(f"\n|error| over the sweep, {what} (median / p95 / worst):")
        for key, d in distribution(results, starved_too).items():
            if d.get("n"):
                print(f"  {key:18s} {d['median']:6.2f} / {d['p95']:6.2f} / "
                      f"{d['worst']:6.2f}   (n = {d['n']})")
    miss = failures(results)
    print(f"outside target (consumed ≤ {TARGET_CONSUMED_PCT} % after 5 min, solar ≤ "
          f"{TARGET_SOLAR_PCT} %, SOC ≤ {TARGET_SOC_POINTS} points): {len(miss)}")
    for line in miss:
        print("  " + line)


def _scenarios(directory: Path, seed: int, count: int, duration_s: float) -> list[Path]:
    """The sweep's files: reused when ``directory`` holds this very sweep (drawing checks
    every candidate on the plant, about a second each), else written."""
    stamp = directory / "sweep.json"
    want = {"seed": seed, "count": count, "duration_s": duration_s,
            "generator": GENERATOR_VERSION}
    paths = [directory / f"sweep-{k:03d}.toml" for k in range(count)]
    if stamp.exists() and json.loads(stamp.read_text()) == want and all(
            p.exists() for p in paths):
        return paths
    paths = write_sweep(directory, seed, count, duration_s)
    stamp.write_text(json.dumps(want) + "\n")
    return paths


def main(argv: list[str] | None = None) -> int:
    """Generate the sweep, run it (demo runs, at most ``--jobs`` at once), print figures."""
    ap = argparse.ArgumentParser(prog="bench_sweep", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--count", type=int, default=40, help="scenarios (default 40)")
    ap.add_argument("--seed", type=int, default=SEED, help=f"generator seed ({SEED})")
    ap.add_argument("--duration", type=float, default=1800.0, help="simulated s per run")
    ap.add_argument("--speedup", type=float, default=30.0, help="demo clock speed-up (30)")
    ap.add_argument("--jobs", type=int, default=1,
                    help="demo runs at once (default 1: two at 30x starve a 2-core host)")
    ap.add_argument("--retries", type=int, default=2,
                    help="runs again a demo its host starved, up to this many times (2)")
    ap.add_argument("--only", help="comma-separated scenario indices to run")
    ap.add_argument("--builtin", help="comma-separated built-in scenarios to run too, at "
                    "their own duration (e.g. paper-track-40kmh)")
    ap.add_argument("--fast", action="store_true",
                    help="twin on plant_records in-process, not demo runs")
    ap.add_argument("--dir", help="where scenario files and logs go (default: a temp dir)")
    ap.add_argument("--json", help="write every result here")
    ap.add_argument("--keep-logs", action="store_true", help="keep each demo run's logs")
    args = ap.parse_args(argv)
    root = Path(args.dir) if args.dir else Path(tempfile.mkdtemp(prefix="sungate-sweep-"))
    paths = _scenarios(root / "scenarios", args.seed, args.count, args.duration)
    if args.only is not None:
        keep = {int(x) for x in args.only.split(",") if x}
        paths = [p for k, p in enumerate(paths) if k in keep]
    builtins = [Path(n) for n in (args.builtin or "").split(",") if n]
    print(f"sweep: {len(paths)} scenarios (seed {args.seed}) + {len(builtins)} built-in, "
          f"{args.duration:.0f} s each, "
          f"{'in-process' if args.fast else f'demo at {args.speedup:g}x, {args.jobs} at once'}"
          f"; files in {root}", flush=True)

    def one(p: Path) -> dict[str, Any]:
        d = load_scenario(str(p)).run.duration_s if p in builtins else args.duration
        if args.fast:
            r = run_fast(p, d)
        else:
            for attempt in range(args.retries + 1):
                r = run_demo(p, d, args.speedup, root / "runs" / f"try{attempt}",
                             args.keep_logs)
                if not r.get("starved"):
                    break
                print(f"  {r['scenario']}: host-starved ({r['starved']})", flush=True)
            r["attempts"] = attempt + 1
        print(f"  {r['scenario']}: consumed {_fmt(r.get('consumed_warm_pct'))} % after 5 min"
              f", solar {_fmt(r.get('solar_pct'))} %, SOC {_fmt(r.get('soc_err_points'))} "
              f"points ({r.get('wall_s', 0):.0f} s)", flush=True)
        return r

    jobs = 1 if args.fast else max(1, min(args.jobs, os.cpu_count() or 1))
    with ThreadPoolExecutor(jobs) as pool:
        results = list(pool.map(one, builtins + paths))
    print()
    print_results(results)
    if args.json:
        Path(args.json).write_text(json.dumps({"seed": args.seed, "duration_s": args.duration,
                                               "results": results,
                                               "distribution": distribution(results),
                                               "distribution_starved_too":
                                                   distribution(results, True)},
                                              indent=1, default=str) + "\n")
    return 0 if not failures(results) else 1


if __name__ == "__main__":
    raise SystemExit(main())
