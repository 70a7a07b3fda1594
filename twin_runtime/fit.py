"""Offline fitting from logged drives' records: battery (ECM + SVR) and motor efficiency map.

Pure functions over ``(topic, t_ns, data)`` records; the CLI reads the MCAP files and
calls :func:`fit_model`. Battery current is the bus load minus the array's feed
(/power/bus − /power/pv), the terminal voltage is the bus voltage.
"""

from __future__ import annotations

import hashlib
import itertools
import math
from collections.abc import Iterable
from dataclasses import replace
from datetime import UTC, datetime

import numpy as np

from twin_runtime.battery import CELL_NOMINAL_V, CELL_OCV_V, EcmParams, coulomb_count, lowpass
from twin_runtime.config import TwinConfig
from twin_runtime.model import TwinModel, default_model
from twin_runtime.motor import fit_efficiency_map, rpm_to_rad_s
from twin_runtime.svr import CellSeries, compare_variants

RC_TAUS_S = (10.0, 30.0, 60.0, 120.0, 300.0)


def _binned(t: list[float], x: list[float], edges: np.ndarray) -> np.ndarray:
    """Mean of ``x`` per 1-s bin (NaN where empty)."""
    ta, xa = np.asarray(t), np.asarray(x, float)
    idx = np.searchsorted(edges, ta, side="right") - 1
    ok = (idx >= 0) & (idx < len(edges) - 1)
    s = np.bincount(idx[ok], xa[ok], minlength=len(edges) - 1)
    n = np.bincount(idx[ok], minlength=len(edges) - 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, s / np.maximum(n, 1), np.nan)


def _fill(x: np.ndarray) -> np.ndarray:
    """Hold the last value across empty bins (and back-fill the start)."""
    x = x.copy()
    good = np.isfinite(x)
    if not good.any():
        return x
    idx = np.where(good, np.arange(len(x)), 0)
    np.maximum.accumulate(idx, out=idx)
    x = x[idx]
    first = int(np.argmax(good))
    x[:first] = x[first]
    return x


def battery_series(records: Iterable[tuple[str, int, dict]], ecm: EcmParams,
                   step_s: float = 1.0) -> tuple[CellSeries, dict]:
    """1-s series of battery current, bus voltage, temperature and Coulomb-counted SOC.

    Also returns the motor columns (t, speed m/s, rpm, bus power, torque if logged, phase
    current) in a dict for :func:`fit_motor_map`.
    """
    cols: dict[str, tuple[list[float], list[float]]] = {
        k: ([], []) for k in ("bus_v", "bus_i", "pv_i", "temp")}
    motor: dict[str, list[float]] = {k: [] for k in ("t", "omega", "p_in", "torque", "iph")}
    t0: int | None = None
    n_rec = 0
    topics: dict[str, int] = {}
    for topic, t_ns, d in records:
        n_rec += 1
        topics[topic] = topics.get(topic, 0) + 1
        if t0 is None:
            t0 = t_ns
        t = (t_ns - t0) * 1e-9
        try:
            if topic == "/power/bus":
                if d.get("voltage_v") is not None and d.get("current_a") is not None:
                    cols["bus_v"][0].append(t)
                    cols["bus_v"][1].append(float(d["voltage_v"]))
                    cols["bus_i"][0].append(t)
                    cols["bus_i"][1].append(float(d["current_a"]))
            elif topic == "/power/pv":
                if d.get("current_a") is not None:
                    cols["pv_i"][0].append(t)
                    cols["pv_i"][1].append(float(d["current_a"]))
            elif topic == "/env/temperature":
                cols["temp"][0].append(t)
                cols["temp"][1].append(float(d["celsius"]))
            elif topic == "/motor/state":
                rpm, u, i = d.get("speed_rpm"), d.get("bus_voltage_v"), d.get("bus_current_a")
                if rpm is None or u is None or i is None:
                    continue
                motor["t"].append(t)
                motor["omega"].append(rpm_to_rad_s(float(rpm)))
                motor["p_in"].append(float(u) * float(i))
                tq = d.get("torque_nm")
                motor["torque"].append(float(tq) if tq is not None else math.nan)
                ip = d.get("phase_current_a")
                motor["iph"].append(float(ip) if ip is not None else math.nan)
        except (TypeError, ValueError, KeyError):
            continue
    info = {"n_records": n_rec, "topics": topics}
    if not cols["bus_v"][0]:
        raise ValueError("no /power/bus records with voltage_v and current_a to fit on")
    span = cols["bus_v"][0][-1]
    info["span_s"] = span
    edges = np.arange(0.0, span + step_s, step_s)
    if len(edges) < 3:
        raise ValueError(f"the log spans only {span:.1f} s; too short to fit")
    v = _fill(_binned(*cols["bus_v"], edges))
    i_bus = _fill(_binned(*cols["bus_i"], edges))
    i_pv = _fill(_binned(*cols["pv_i"], edges)) if cols["pv_i"][0] else np.zeros_like(v)
    temp = _fill(_binned(*cols["temp"], edges)) if cols["temp"][0] else np.full_like(v, 25.0)
    t_mid = edges[:-1] + 0.5 * step_s
    i_batt = i_bus - i_pv
    soc0 = float(np.interp(v[0] + i_batt[0] * ecm.r0_ohm, ecm.ocv_v, ecm.ocv_soc))
    soc = coulomb_count(t_mid, i_batt, soc0, ecm.capacity_ah, ecm.coulombic_efficiency)
    info["motor"] = {k: np.asarray(x, float) for k, x in motor.items()}
    return CellSeries(t_mid, i_batt, v, temp, soc), info


def fit_ecm(s: CellSeries, base: EcmParams) -> tuple[EcmParams, dict]:
    """Least squares V = a·OCV_shape(SOC) + b − R0·I − R1·LP_τ(I), best τ of a few.

    The OCV shape is the base table's; a and b rescale it to this pack. Linear in
    (a, b, R0, R1) for each τ, so it is solved exactly; R0, R1 are kept ≥ 0.
    """
    shape = np.interp(s.soc, base.ocv_soc, base.ocv_v)
    best: tuple[float, float, np.ndarray] | None = None
    for tau in RC_TAUS_S:
        lp = lowpass(s.t_s, s.current_a, tau)
        a_mat = np.column_stack([shape, np.ones_like(shape), -s.current_a, -lp])
        coef, *_ = np.linalg.lstsq(a_mat, s.voltage_v, rcond=None)
        coef[2:] = np.maximum(coef[2:], 0.0)
        err = float(np.sqrt(np.mean((a_mat @ coef - s.voltage_v) ** 2)))
        if best is None or err < best[0]:
            best = (err, tau, coef)
    assert best is not None
    err, tau, (a, b, r0, r1) = best
    if not (0.2 < a < 5.0):  # the SOC swing is too small to scale the shape: offset only
        a = 1.0
        b = float(np.mean(s.voltage_v - shape + s.current_a * r0))
    ocv = tuple(float(a * x + b) for x in base.ocv_v)
    if any(q <= p for p, q in itertools.pairwise(ocv)):
        ocv = base.ocv_v
    ecm = replace(base, ocv_v=ocv, r0_ohm=float(max(r0, 1e-4)), r1_ohm=float(r1),
                  tau1_s=float(tau))
    return ecm, {"ecm_fit_rmse_mv": err * 1e3, "ecm_tau1_s": tau, "ecm_r0_ohm": float(r0),
                 "ecm_r1_ohm": float(r1), "ecm_ocv_scale": float(a), "ecm_ocv_offset_v": float(b)}


def fit_motor_map(motor: dict, base: TwinModel, kt_nm_a: float | None,
                  min_power_w: float = 50.0) -> tuple[object | None, dict]:
    """The efficiency map from /motor/state (torque logged, or phase current × K_t)."""
    torque = motor.get("torque", np.array([]))
    if len(torque) == 0:
        return None, {"motor_map": "no /motor/state records with speed and bus power"}
    if np.isfinite(torque).mean() < 0.5:
        if kt_nm_a is None:
            return None, {"motor_map": "no torque signal (give kt_nm_a to use phase current)"}
        torque = motor["iph"] * kt_nm_a
    ok = np.isfinite(torque) & (motor["p_in"] > min_power_w)
    if ok.sum() < 20:
        return None, {"motor_map": f"only {int(ok.sum())} usable motoring samples"}
    prior = base.motor_map
    m = fit_efficiency_map(torque[ok], motor["omega"][ok], motor["p_in"][ok], prior=prior)
    p_out = np.abs(torque[ok] * motor["omega"][ok])
    pred = np.array([p / m(t, w) for p, t, w in zip(p_out, torque[ok], motor["omega"][ok],
                                                     strict=True)])
    err = float(np.sqrt(np.mean((pred - motor["p_in"][ok]) ** 2)))
    return m, {"motor_map": "fitted", "motor_samples": int(ok.sum()),
               "motor_p_in_rmse_w": err}


def fit_model(records: Iterable[tuple[str, int, dict]], base: TwinModel | None = None, *,
              config: TwinConfig | None = None, kt_nm_a: float | None = None,
              train_frac: float = 0.7, n_max: int = 2000) -> tuple[TwinModel, dict]:
    """Fit the battery model (ECM + both SVR variants) and the motor map from records.

    ``config`` gives the pack (kWh, nominal V) when ``base`` has no ECM, and, when given,
    the road-load seed is taken from a shadow replay of the same records. Returns the new
    model and a metrics dict (test RMSE in mV incl. the persistence baseline).
    """
    records = list(records)
    base = base or default_model()
    cfg = config or TwinConfig()
    base_ecm = base.ecm or cfg.pack_ecm()
    series, info = battery_series(records, base_ecm)
    # rescale the generic table when the log's voltage says the pack is elsewhere
    v_med = float(np.median(series.voltage_v))
    if not (base_ecm.ocv_v[0] * 0.9 < v_med < base_ecm.ocv_v[-1] * 1.1):
        cells = max(1, round(v_med / CELL_NOMINAL_V))
        base_ecm = replace(base_ecm, ocv_v=tuple(c * cells for c in CELL_OCV_V))
        series, info = battery_series(records, base_ecm)
    ecm, ecm_metrics = fit_ecm(series, base_ecm)
    series = CellSeries(series.t_s, series.current_a, series.voltage_v, series.temperature_c,
                        coulomb_count(series.t_s, series.current_a,
                                      float(series.soc[0]), ecm.capacity_ah,
                                      ecm.coulombic_efficiency))
    models, metrics = compare_variants(series, ecm, train_frac=train_frac, n_max=n_max)
    metrics.update(ecm_metrics)
    motor_map, motor_metrics = fit_motor_map(info["motor"], base, kt_nm_a)
    metrics.update(motor_metrics)
    road_seed = base.road_load_seed_n
    k_seed, c_seed = base.torque_loss_seed_w_nm2, base.cornering_factor_seed
    if config is not None:
        # the road-load seeds come from a shadow replay with the map just fitted, so the
        # lumped force and the loss correction are consistent with it
        from twin_runtime.twin import Twin

        tw = Twin(config, replace(base, ecm=ecm, motor_map=motor_map or base.motor_map))
        for topic, t_ns, d in records:
            tw.on_record(topic, t_ns, d)
        p = tw.params()
        if p["road_load_updates"] > 30:
            road_seed = float(p["road_load_n"])
            k_seed = float(p["torque_loss_w_nm2"])
            c_seed = float(p["cornering_factor"])
            metrics.update(road_load_seed_n=road_seed, torque_loss_seed_w_nm2=k_seed,
                           cornering_factor_seed=c_seed)
    digest = hashlib.sha256(repr((info["n_records"], info["span_s"],
                                  sorted(info["topics"].items()))).encode()).hexdigest()[:12]
    metrics = {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
               for k, v in metrics.items()}
    model = TwinModel(
        model_id=f"fit-{digest}",
        created_utc=datetime.now(UTC).isoformat(timespec="seconds"),
        fitted_on={"n_records": info["n_records"], "span_s": info["span_s"],
                   "topics": info["topics"], "train_frac": train_frac, "base": base.model_id},
        motor_map=motor_map if motor_map is not None else base.motor_map,  # type: ignore[arg-type]
        ecm=ecm, voltage_model=models.get("residual"), paper_voltage_model=models["paper"],
        road_load_seed_n=road_seed, torque_loss_seed_w_nm2=k_seed, cornering_factor_seed=c_seed,
        lux_per_w_m2_seed=base.lux_per_w_m2_seed, metrics=metrics)
    return model, metrics
