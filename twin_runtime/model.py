"""The twin's model file: the fitted, data-driven parts, versioned and self-describing.

JSON (UTF-8): the motor efficiency map, the ECM/OCV parameters, the battery-voltage
regressors as arrays, the road-load and lux seeds, and what the fit was made on. The only
I/O in twin_runtime is :func:`load_model` / :func:`save_model`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path

from twin_runtime.battery import EcmParams
from twin_runtime.motor import EfficiencyMap
from twin_runtime.svr import VoltageModel

FORMAT_NAME = "sungate-twin-model"
FORMAT_VERSION = 1


@dataclass(frozen=True, slots=True, eq=False)
class TwinModel:
    """Everything the twin learned offline; ``None`` parts fall back to physics defaults."""

    model_id: str = "default"
    created_utc: str = ""
    fitted_on: dict = field(default_factory=dict)
    motor_map: EfficiencyMap | None = None
    ecm: EcmParams | None = None
    voltage_model: VoltageModel | None = None
    paper_voltage_model: VoltageModel | None = None
    road_load_seed_n: float | None = None
    torque_loss_seed_w_nm2: float | None = None
    cornering_factor_seed: float | None = None
    lux_per_w_m2_seed: float | None = None
    metrics: dict = field(default_factory=dict)
    format_version: int = FORMAT_VERSION

    def with_id(self, model_id: str) -> TwinModel:
        """A copy under a new id, stamped now."""
        return replace(self, model_id=model_id,
                       created_utc=datetime.now(UTC).isoformat(timespec="seconds"))

    def to_bytes(self) -> bytes:
        """Serialise to UTF-8 JSON."""
        doc = {
            "format": FORMAT_NAME,
            "format_version": self.format_version,
            "model_id": self.model_id,
            "created_utc": self.created_utc,
            "fitted_on": self.fitted_on,
            "motor_map": None if self.motor_map is None else {
                "torque_nm": list(self.motor_map.torque_nm),
                "omega_rad_s": list(self.motor_map.omega_rad_s),
                "eta": [list(r) for r in self.motor_map.eta]},
            "ecm": None if self.ecm is None else _ecm_to_dict(self.ecm),
            "voltage_model": None if self.voltage_model is None else self.voltage_model.to_dict(),
            "paper_voltage_model": (None if self.paper_voltage_model is None
                                    else self.paper_voltage_model.to_dict()),
            "road_load_seed_n": self.road_load_seed_n,
            "torque_loss_seed_w_nm2": self.torque_loss_seed_w_nm2,
            "cornering_factor_seed": self.cornering_factor_seed,
            "lux_per_w_m2_seed": self.lux_per_w_m2_seed,
            "metrics": self.metrics,
        }
        return json.dumps(doc, separators=(",", ":"), allow_nan=False,
                          default=_json_default).encode()

    @classmethod
    def from_bytes(cls, data: bytes) -> TwinModel:
        """Parse a model file; ValueError naming what is wrong (corrupt, version, key)."""
        try:
            doc = json.loads(data.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ValueError(f"twin model: not valid JSON ({e})") from None
        if not isinstance(doc, dict) or doc.get("format") != FORMAT_NAME:
            raise ValueError(f"twin model: 'format' must be {FORMAT_NAME!r}")
        version = doc.get("format_version")
        if version != FORMAT_VERSION:
            raise ValueError(f"twin model: format_version {version!r} is not supported "
                             f"(this build reads {FORMAT_VERSION})")
        try:
            mm = doc["motor_map"]
            motor_map = None if mm is None else EfficiencyMap.from_arrays(
                mm["torque_nm"], mm["omega_rad_s"], mm["eta"])
            ecm = None if doc["ecm"] is None else _ecm_from_dict(doc["ecm"])
            vm = doc["voltage_model"]
            pvm = doc.get("paper_voltage_model")
            return cls(
                model_id=str(doc["model_id"]), created_utc=str(doc.get("created_utc", "")),
                fitted_on=dict(doc.get("fitted_on") or {}), motor_map=motor_map, ecm=ecm,
                voltage_model=None if vm is None else VoltageModel.from_dict(vm),
                paper_voltage_model=None if pvm is None else VoltageModel.from_dict(pvm),
                road_load_seed_n=_opt_float(doc.get("road_load_seed_n"), "road_load_seed_n"),
                torque_loss_seed_w_nm2=_opt_float(doc.get("torque_loss_seed_w_nm2"),
                                                  "torque_loss_seed_w_nm2"),
                cornering_factor_seed=_opt_float(doc.get("cornering_factor_seed"),
                                                 "cornering_factor_seed"),
                lux_per_w_m2_seed=_opt_float(doc.get("lux_per_w_m2_seed"), "lux_per_w_m2_seed"),
                metrics=dict(doc.get("metrics") or {}), format_version=FORMAT_VERSION)
        except KeyError as e:
            raise ValueError(f"twin model: missing key {e.args[0]!r}") from None
        except (TypeError, AttributeError) as e:
            raise ValueError(f"twin model: malformed content ({e})") from None


def default_model() -> TwinModel:
    """The model that works without fitting: physics defaults everywhere."""
    return TwinModel(model_id="default", created_utc="", fitted_on={"source": "defaults"})


def load_model(path: str | Path) -> TwinModel:
    """Read a model file; ValueError naming the file on bad content."""
    p = Path(path)
    try:
        return TwinModel.from_bytes(p.read_bytes())
    except ValueError as e:
        raise ValueError(f"{p}: {e}") from None


def save_model(model: TwinModel, path: str | Path) -> None:
    """Write a model file atomically (temporary file + rename)."""
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_bytes(model.to_bytes())
    tmp.replace(p)


def _ecm_to_dict(e: EcmParams) -> dict:
    return {"capacity_ah": e.capacity_ah, "ocv_soc": list(e.ocv_soc), "ocv_v": list(e.ocv_v),
            "r0_ohm": e.r0_ohm, "r1_ohm": e.r1_ohm, "tau1_s": e.tau1_s,
            "coulombic_efficiency": e.coulombic_efficiency,
            "r0_temp_coeff_per_k": e.r0_temp_coeff_per_k}


def _ecm_from_dict(d: dict) -> EcmParams:
    return EcmParams(capacity_ah=float(d["capacity_ah"]),
                     ocv_soc=tuple(float(x) for x in d["ocv_soc"]),
                     ocv_v=tuple(float(x) for x in d["ocv_v"]), r0_ohm=float(d["r0_ohm"]),
                     r1_ohm=float(d["r1_ohm"]), tau1_s=float(d["tau1_s"]),
                     coulombic_efficiency=float(d.get("coulombic_efficiency", 1.0)),
                     r0_temp_coeff_per_k=float(d.get("r0_temp_coeff_per_k", -0.01)))


def _opt_float(x: object, name: str) -> float | None:
    if x is None:
        return None
    if not isinstance(x, int | float) or not math.isfinite(x):
        raise ValueError(f"twin model: {name} must be a finite number")
    return float(x)


def _json_default(o: object) -> object:
    """numpy scalars/arrays in metrics."""
    if hasattr(o, "tolist"):
        return o.tolist()
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")
