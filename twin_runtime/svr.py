"""Data-driven battery voltage (paper §3.3.2, eq. 10–14): RBF-kernel SVR, two input sets.

- ``paper``: X = [SOC(i−1), τ, V(i−1), I, R] → V(i) (the causal reading of the paper, A.6).
- ``residual`` (ours): X = [SOC, τ, I, LP₁₀(I), LP₆₀(I), LP₆₀₀(I)] → V − V_ECM, the residual
  over the 1RC backbone, so the kernel never has to extrapolate the whole voltage (C.9).

Fitting uses scikit-learn; inference is plain numpy on arrays extracted from the fit
(exp(−γ‖sv − x‖²)·dual_coef + b, or Nystroem features · ridge weights), because one
scikit-learn ``predict`` call costs 0.3–2.4 ms of overhead (C.9).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from twin_runtime.battery import EcmParams, lowpass, simulate_ecm

PAPER_FEATURES: tuple[str, ...] = ("soc_prev", "temperature_c", "voltage_prev_v", "current_a",
                                   "resistance_ohm")
LOWPASS_TAUS_S: tuple[float, ...] = (10.0, 60.0, 600.0)
RESIDUAL_FEATURES: tuple[str, ...] = ("soc", "temperature_c", "current_a",
                                      *(f"current_lp{int(t)}_a" for t in LOWPASS_TAUS_S))


@dataclass(frozen=True, slots=True, eq=False)
class KernelRegressor:
    """A fitted RBF regressor as arrays: SVR (support vectors) or Nystroem + ridge.

    ``kind`` is ``"svr"`` (basis = support vectors, weights = dual coefficients) or
    ``"nystroem"`` (basis = landmark points; weights already include the normalisation).
    Inputs are standardised by ``x_mean``/``x_scale``; the output is ``y_mean + y_scale·f``.
    """

    kind: str
    x_mean: np.ndarray
    x_scale: np.ndarray
    basis: np.ndarray
    weights: np.ndarray
    intercept: float
    gamma: float
    y_mean: float = 0.0
    y_scale: float = 1.0

    def __post_init__(self) -> None:
        if self.kind not in ("svr", "nystroem"):
            raise ValueError(f"regressor kind must be 'svr' or 'nystroem', not {self.kind!r}")
        d = self.x_mean.shape[0]
        if self.x_scale.shape != (d,) or self.basis.ndim != 2 or self.basis.shape[1] != d:
            raise ValueError("regressor arrays have inconsistent feature dimensions")
        if self.kind == "svr" and self.weights.shape != (self.basis.shape[0],):
            raise ValueError("svr dual coefficients must match the support vectors")
        if self.kind == "nystroem" and self.weights.shape[0] != self.basis.shape[0]:
            raise ValueError("nystroem weights must match the landmark points")

    @property
    def n_basis(self) -> int:
        """Support vectors or landmark points."""
        return int(self.basis.shape[0])

    def predict(self, x: np.ndarray) -> np.ndarray:
        """f(x) for rows of ``x`` (2-D) or one sample (1-D, returns a 0-d array)."""
        z = (np.asarray(x, float) - self.x_mean) / self.x_scale
        single = z.ndim == 1
        z2 = np.atleast_2d(z)
        d2 = (np.sum(z2 * z2, axis=1)[:, None] + self._basis_sq()[None, :]
              - 2.0 * z2 @ self.basis.T)
        k = np.exp(-self.gamma * np.maximum(d2, 0.0))
        f = k @ self.weights + self.intercept
        y = self.y_mean + self.y_scale * f
        return y[0] if single else y

    def predict_one(self, x: Sequence[float]) -> float:
        """Scalar fast path for the twin step."""
        z = (np.asarray(x, float) - self.x_mean) / self.x_scale
        diff = self.basis - z
        k = np.exp(-self.gamma * np.einsum("ij,ij->i", diff, diff))
        return float(self.y_mean + self.y_scale * (k @ self.weights + self.intercept))

    def _basis_sq(self) -> np.ndarray:
        return np.sum(self.basis * self.basis, axis=1)

    def to_dict(self) -> dict:
        """JSON-able form (arrays as nested lists)."""
        return {"kind": self.kind, "x_mean": self.x_mean.tolist(),
                "x_scale": self.x_scale.tolist(), "basis": self.basis.tolist(),
                "weights": self.weights.tolist(), "intercept": self.intercept,
                "gamma": self.gamma, "y_mean": self.y_mean, "y_scale": self.y_scale}

    @classmethod
    def from_dict(cls, d: dict) -> KernelRegressor:
        """Inverse of :meth:`to_dict`; ValueError naming a missing or bad key."""
        try:
            return cls(kind=str(d["kind"]), x_mean=np.asarray(d["x_mean"], float),
                       x_scale=np.asarray(d["x_scale"], float),
                       basis=np.asarray(d["basis"], float).reshape(-1, len(d["x_mean"])),
                       weights=np.asarray(d["weights"], float),
                       intercept=float(d["intercept"]), gamma=float(d["gamma"]),
                       y_mean=float(d.get("y_mean", 0.0)), y_scale=float(d.get("y_scale", 1.0)))
        except KeyError as e:
            raise ValueError(f"regressor: missing key {e.args[0]!r}") from None
        except (TypeError, ValueError) as e:
            raise ValueError(f"regressor: bad array ({e})") from None


@dataclass(frozen=True, slots=True, eq=False)
class VoltageModel:
    """A fitted battery-voltage model: which variant, its features and its regressor."""

    variant: str  # "paper" or "residual"
    regressor: KernelRegressor
    features: tuple[str, ...]
    lowpass_taus_s: tuple[float, ...] = LOWPASS_TAUS_S
    metrics: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.variant not in ("paper", "residual"):
            raise ValueError(f"voltage model variant must be 'paper' or 'residual', "
                             f"not {self.variant!r}")
        if len(self.features) != self.regressor.x_mean.shape[0]:
            raise ValueError("voltage model features do not match the regressor")

    def to_dict(self) -> dict:
        """JSON-able form."""
        return {"variant": self.variant, "features": list(self.features),
                "lowpass_taus_s": list(self.lowpass_taus_s), "metrics": self.metrics,
                "regressor": self.regressor.to_dict()}

    @classmethod
    def from_dict(cls, d: dict) -> VoltageModel:
        """Inverse of :meth:`to_dict`."""
        try:
            return cls(variant=str(d["variant"]),
                       regressor=KernelRegressor.from_dict(d["regressor"]),
                       features=tuple(d["features"]),
                       lowpass_taus_s=tuple(float(x) for x in d.get("lowpass_taus_s",
                                                                    LOWPASS_TAUS_S)),
                       metrics=dict(d.get("metrics", {})))
        except KeyError as e:
            raise ValueError(f"voltage model: missing key {e.args[0]!r}") from None


# -- features ------------------------------------------------------------------------------

@dataclass(frozen=True, slots=True, eq=False)
class CellSeries:
    """A time series of battery data: time, current (discharge +), voltage, temperature."""

    t_s: np.ndarray
    current_a: np.ndarray
    voltage_v: np.ndarray
    temperature_c: np.ndarray
    soc: np.ndarray


def paper_features(s: CellSeries, ecm: EcmParams) -> tuple[np.ndarray, np.ndarray]:
    """(X, y) for the paper's variant; sample i uses SOC(i−1) and V(i−1); y = V(i)."""
    r = np.array([ecm.r0(float(t)) for t in s.temperature_c[1:]])
    x = np.column_stack([s.soc[:-1], s.temperature_c[1:], s.voltage_v[:-1], s.current_a[1:], r])
    return x, s.voltage_v[1:]


def residual_features(s: CellSeries, ecm: EcmParams,
                      taus_s: Sequence[float] = LOWPASS_TAUS_S
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(X, residual target, V_ECM) for our variant; the ECM is run open-loop from SOC(0)."""
    lps = [lowpass(s.t_s, s.current_a, tau) for tau in taus_s]
    x = np.column_stack([s.soc, s.temperature_c, s.current_a, *lps])
    v_ecm, _ = simulate_ecm(ecm, s.t_s, s.current_a, float(s.soc[0]), s.temperature_c)
    return x, s.voltage_v - v_ecm, v_ecm


# -- fitting -------------------------------------------------------------------------------

def _standardise(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mean = x.mean(axis=0)
    scale = x.std(axis=0)
    scale[scale < 1e-9] = 1.0
    return mean, scale


def _subsample(n: int, n_max: int) -> np.ndarray:
    """Evenly spaced indices (keeps time coverage; no shuffling across time)."""
    if n <= n_max:
        return np.arange(n)
    return np.linspace(0, n - 1, n_max).round().astype(int)


def fit_svr(x: np.ndarray, y: np.ndarray, *, c: float = 10.0, epsilon: float = 0.05,
            gamma: float | None = None, n_max: int = 3000) -> KernelRegressor:
    """RBF-SVR (scikit-learn) on standardised inputs and target; ε in target-σ units."""
    from sklearn.svm import SVR

    idx = _subsample(len(x), n_max)
    xs, ys = x[idx], y[idx]
    x_mean, x_scale = _standardise(xs)
    y_mean, y_scale = float(ys.mean()), float(ys.std() or 1.0)
    z = (xs - x_mean) / x_scale
    g = gamma if gamma is not None else 1.0 / (z.shape[1] * max(float(z.var()), 1e-12))
    m = SVR(kernel="rbf", C=c, epsilon=epsilon, gamma=g)
    m.fit(z, (ys - y_mean) / y_scale)
    return KernelRegressor("svr", x_mean, x_scale, np.asarray(m.support_vectors_, float),
                           np.asarray(m.dual_coef_, float).ravel(), float(m.intercept_[0]), g,
                           y_mean, y_scale)


def fit_nystroem(x: np.ndarray, y: np.ndarray, *, n_components: int = 300,
                 alpha: float = 1e-3, gamma: float | None = None, n_max: int = 20000,
                 seed: int = 0) -> KernelRegressor:
    """Nystroem(n) RBF features + ridge, folded into (landmarks, weights) for numpy."""
    from sklearn.kernel_approximation import Nystroem
    from sklearn.linear_model import Ridge

    idx = _subsample(len(x), n_max)
    xs, ys = x[idx], y[idx]
    x_mean, x_scale = _standardise(xs)
    y_mean, y_scale = float(ys.mean()), float(ys.std() or 1.0)
    z = (xs - x_mean) / x_scale
    g = gamma if gamma is not None else 1.0 / (z.shape[1] * max(float(z.var()), 1e-12))
    ny = Nystroem(kernel="rbf", gamma=g, n_components=min(n_components, len(z)),
                  random_state=seed)
    feats = ny.fit_transform(z)
    r = Ridge(alpha=alpha).fit(feats, (ys - y_mean) / y_scale)
    # features = K(x, landmarks) @ normalization_.T, so f = K(x, L) @ (N.T @ coef) + b
    w = np.asarray(ny.normalization_, float).T @ np.asarray(r.coef_, float)
    return KernelRegressor("nystroem", x_mean, x_scale, np.asarray(ny.components_, float), w,
                           float(r.intercept_), g, y_mean, y_scale)


def rmse(a: np.ndarray, b: np.ndarray) -> float:
    """Root-mean-square difference."""
    return float(np.sqrt(np.mean((np.asarray(a, float) - np.asarray(b, float)) ** 2)))


def _predict_cost_us(reg: KernelRegressor, x_row: np.ndarray, repeat: int = 200) -> float:
    """Measured cost of one scalar prediction (µs), best of a few batches."""
    best = math.inf
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(repeat):
            reg.predict_one(x_row)
        best = min(best, (time.perf_counter() - t0) / repeat)
    return best * 1e6


def compare_variants(s: CellSeries, ecm: EcmParams, *, train_frac: float = 0.7,
                     n_max: int = 2000, c: float = 10.0, epsilon: float = 0.05,
                     measure_cost: bool = True, test: CellSeries | None = None
                     ) -> tuple[dict[str, VoltageModel], dict]:
    """Fit both variants on the first ``train_frac`` of ``s``, test on the rest of it —
    or, with ``test``, fit on all of ``s`` and test on that later/other series.

    Returns the fitted models (``paper``, and ``residual`` unless it does not beat the ECM
    alone on validation — the last 20 % of the training span; the residual one picks SVR or
    Nystroem by measured cost and validation accuracy) and a metrics dict with test RMSE in
    mV for persistence V(i) = V(i−1), the ECM alone, the paper SVR and our residual
    SVR/Nystroem. The split is always by time, never shuffled.
    """
    n = len(s.t_s)
    if n < 50:
        raise ValueError(f"need at least 50 samples to fit the battery model, got {n}")
    xp, yp = paper_features(s, ecm)
    xr, res, v_ecm = residual_features(s, ecm)
    v_meas = s.voltage_v
    if test is None:
        cut = int(n * train_frac)
        tr_p, te_p = slice(0, cut - 1), slice(cut - 1, None)
        te_r = slice(cut, None)
        xp_te, yp_te, xr_te, v_ecm_te, v_te = xp[te_p], yp[te_p], xr[te_r], v_ecm[te_r], \
            v_meas[te_r]
        n_test = n - cut
    else:
        cut = n
        tr_p = slice(0, None)
        xp_te, yp_te = paper_features(test, ecm)
        xr_te, _, v_ecm_te = residual_features(test, ecm)
        v_te = test.voltage_v
        n_test = len(test.t_s)
    metrics: dict = {"n_samples": n, "n_train": cut, "n_test": n_test,
                     "split": "time-ordered" if test is None else "separate test series",
                     "train_frac": train_frac if test is None else 1.0}
    metrics["persistence_rmse_mv"] = rmse(yp_te, xp_te[:, 2]) * 1e3
    t0 = time.perf_counter()
    paper = fit_svr(xp[tr_p], yp[tr_p], c=c, epsilon=epsilon, n_max=n_max)
    metrics["paper_svr_fit_s"] = time.perf_counter() - t0
    metrics["paper_svr_rmse_mv"] = rmse(paper.predict(xp_te), yp_te) * 1e3
    metrics["paper_svr_n_sv"] = paper.n_basis
    metrics["ecm_rmse_mv"] = rmse(v_ecm_te, v_te) * 1e3
    # residual models: fit on the first 80 % of the training span, choose on the rest
    vcut = int(cut * 0.8)
    fit_r, val = slice(0, vcut), slice(vcut, cut)
    t0 = time.perf_counter()
    r_svr = fit_svr(xr[fit_r], res[fit_r], c=c, epsilon=epsilon, n_max=n_max)
    metrics["residual_svr_fit_s"] = time.perf_counter() - t0
    metrics["residual_svr_rmse_mv"] = rmse(v_ecm_te + r_svr.predict(xr_te), v_te) * 1e3
    metrics["residual_svr_n_sv"] = r_svr.n_basis
    t0 = time.perf_counter()
    r_ny = fit_nystroem(xr[fit_r], res[fit_r])
    metrics["residual_nystroem_fit_s"] = time.perf_counter() - t0
    metrics["residual_nystroem_rmse_mv"] = rmse(v_ecm_te + r_ny.predict(xr_te), v_te) * 1e3
    if measure_cost:
        metrics["paper_svr_predict_us"] = _predict_cost_us(paper, xp[0])
        metrics["residual_svr_predict_us"] = _predict_cost_us(r_svr, xr[0])
        metrics["residual_nystroem_predict_us"] = _predict_cost_us(r_ny, xr[0])
    e_val = {"ecm": rmse(v_ecm[val], v_meas[val]),
             "svr": rmse(v_ecm[val] + r_svr.predict(xr[val]), v_meas[val]),
             "nystroem": rmse(v_ecm[val] + r_ny.predict(xr[val]), v_meas[val])}
    metrics["validation_rmse_mv"] = {k: v * 1e3 for k, v in e_val.items()}
    c_svr = metrics.get("residual_svr_predict_us", r_svr.n_basis)
    c_ny = metrics.get("residual_nystroem_predict_us", r_ny.n_basis)
    cheap_enough = e_val["nystroem"] <= 1.05 * e_val["svr"] and c_ny * 2 < c_svr
    chosen = r_ny if e_val["nystroem"] <= e_val["svr"] or cheap_enough else r_svr
    use_residual = min(e_val["svr"], e_val["nystroem"]) < e_val["ecm"]
    metrics["residual_chosen"] = chosen.kind if use_residual else "none (ECM alone)"
    models = {"paper": VoltageModel("paper", paper, PAPER_FEATURES,
                                    metrics={"test_rmse_mv": metrics["paper_svr_rmse_mv"]})}
    if use_residual:
        e_test = metrics[f"residual_{chosen.kind}_rmse_mv"]
        models["residual"] = VoltageModel("residual", chosen, RESIDUAL_FEATURES,
                                          metrics={"test_rmse_mv": e_test})
    return models, metrics
