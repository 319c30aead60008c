"""`diffdrive fit`: noise parameters by maximum likelihood of the filter's innovations.

The parameters are fitted in log space (θ = log σ, so they stay positive and a 10× error is a
step of 2.3). Every evaluation of the objective is one batch: the candidate θ and its 2p
central-difference neighbours (step h) run as the members of one offline filter, which gives
the log-likelihood and its gradient together for scipy's L-BFGS-B. At the optimum the
Hessian's stencil (1 + 2p + 2p(p−1) members) is one more batch; the approximate covariance of
θ̂ is (−∇²ℓ)⁻¹ (the observed information, Pawitan 2001 §9.3), and the 95 % interval
exp(θ̂ ± 1.96 sd) is reported on σ.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize

from diffdrive.logs.format import Log
from diffdrive.logs.offline import NOISE_PARAMS, run_filter, scenario_noise
from diffdrive.scenario.schema import Scenario

Array = NDArray[np.float64]
LogLik = Callable[[Array], Array]  # Θ (M, p) log-parameters → (M,) log-likelihood


@dataclass
class FitResult:
    """names (p,); value, lower, upper (p,) the estimates and 95 % intervals; theta (p,) and
    cov (p, p) in log space; loglik at the optimum; evaluations (filter members run)."""

    names: list[str]
    value: Array
    lower: Array
    upper: Array
    theta: Array
    cov: Array
    loglik: float
    start: Array
    evaluations: int = 0
    success: bool = True
    message: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    def table(self) -> dict[str, dict[str, float]]:
        return {n: {"start": float(s), "value": float(v), "ci95_low": float(lo),
                    "ci95_high": float(hi)}
                for n, s, v, lo, hi in zip(self.names, self.start, self.value, self.lower,
                                           self.upper, strict=True)}


def hessian_stencil(theta: Array, h: float) -> Array:
    """The points of the central second differences of a p-parameter function: (M, p) with
    M = 1 + 2p + 2p(p−1) (Abramowitz & Stegun 25.3.23–27)."""
    p = theta.size
    E = np.eye(p) * h
    pts = [theta] + [theta + s * E[i] for i in range(p) for s in (1, -1)]
    for i in range(p):
        for j in range(i + 1, p):
            pts += [theta + a * E[i] + b * E[j] for a in (1, -1) for b in (1, -1)]
    return np.array(pts)


def hessian_from(f: Array, p: int, h: float) -> Array:
    """The Hessian from f at :func:`hessian_stencil`'s points."""
    H = np.zeros((p, p))
    f0 = f[0]
    for i in range(p):
        H[i, i] = (f[1 + 2 * i] - 2 * f0 + f[2 + 2 * i]) / h ** 2
    c = 1 + 2 * p
    for i in range(p):
        for j in range(i + 1, p):
            fpp, fpm, fmp, fmm = f[c:c + 4]
            H[i, j] = H[j, i] = (fpp - fpm - fmp + fmm) / (4 * h ** 2)
            c += 4
    return H


def fit_core(loglik: LogLik, names: Sequence[str], start: Array, *, h: float = 1e-3,
             tol: float = 1e-10, maxiter: int = 200,
             bounds: tuple[float, float] = (-25.0, 5.0)) -> FitResult:
    """Maximise ``loglik`` over θ = log σ from ``start`` (σ values, (p,))."""
    th0 = np.log(np.asarray(start, dtype=np.float64))
    p = th0.size
    E = np.eye(p) * h
    count = [0]

    def fg(th: Array) -> tuple[float, Array]:
        pts = np.vstack([th[None], th + E, th - E])
        L = loglik(pts)
        count[0] += len(pts)
        g = (L[1:1 + p] - L[1 + p:]) / (2 * h)
        if not np.isfinite(L[0]):  # a broken-down filter: far worse than any finite point
            return 1e300, np.zeros(p)
        g = np.where(np.isfinite(g), g, 0.0)
        return -float(L[0]), -g

    res = minimize(fg, th0, jac=True, method="L-BFGS-B", bounds=[bounds] * p,
                   options={"ftol": tol, "gtol": 1e-8, "maxiter": maxiter})
    th = np.asarray(res.x)
    pts = hessian_stencil(th, h)
    L = loglik(pts)
    count[0] += len(pts)
    H = hessian_from(L, p, h)
    try:
        cov = np.linalg.inv(-H)
        sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
        if not np.all(np.linalg.eigvalsh(-H) > 0):
            sd = np.full(p, np.inf)
    except np.linalg.LinAlgError:
        cov, sd = np.full((p, p), np.inf), np.full(p, np.inf)
    return FitResult(list(names), np.exp(th), np.exp(th - 1.96 * sd), np.exp(th + 1.96 * sd),
                     th, np.asarray(cov, dtype=np.float64), float(L[0]),
                     np.asarray(start, float), count[0], bool(res.success), str(res.message))


def log_likelihood(logs: Sequence[Log], model: Scenario, names: Sequence[str],
                   sigmas: Array) -> Array:
    """Σ over ``logs`` of the offline filter's innovation log-likelihood, for M candidate
    settings ``sigmas`` (M, p) of the parameters ``names``: (M,)."""
    sig = np.atleast_2d(np.asarray(sigmas, dtype=np.float64))
    noise = {n: sig[:, j] for j, n in enumerate(names)}
    return np.sum([run_filter(log, model, noise, sig.shape[0], keep=False).loglik
                   for log in logs], axis=0)


def fit_noise(logs: Log | Sequence[Log], model: Scenario, params: Sequence[str],
              start: dict[str, float] | None = None, **options: Any) -> FitResult:
    """Fit the noise parameters ``params`` (names of
    :data:`~diffdrive.logs.offline.NOISE_PARAMS`) of ``model`` to one or several logs
    jointly. ``start``: initial σ's (default the model's)."""
    logs = [logs] if isinstance(logs, Log) else list(logs)
    for n in params:
        if n not in NOISE_PARAMS:
            raise KeyError(f"--params {n!r}: expected one of {', '.join(NOISE_PARAMS)}")
    base = scenario_noise(model)
    x0 = np.array([max((start or {}).get(n, base[n]), 1e-6) for n in params])
    return fit_core(lambda th: log_likelihood(logs, model, params, np.exp(th)), params, x0,
                    **options)


#: how a fitted parameter is written back into a scenario (TOML keys)
def fitted_overrides(fit: FitResult) -> dict[str, Any]:
    """The scenario keys of a fit: robot noise and the estimation's assumed copy of it, the
    sensors' σ's; process_pose_std as three equal values."""
    out: dict[str, Any] = {}
    for n, v in zip(fit.names, fit.value.tolist(), strict=True):
        if n.startswith("robot."):
            out[n] = v
            out["estimation." + n.split(".", 1)[1]] = v
        elif n == "estimation.process_pose_std":
            out[n] = [v, v, v]
        else:
            out[n] = v
    return out
