"""`diffdrive fit`: noise parameters by maximum likelihood of the filter's innovations.

The parameters are fitted in log space (θ = log σ, so they stay positive and a 10× error is a
step of 2.3). Candidates run as the members of one offline filter. The default optimiser is
scipy's L-BFGS-B, each gradient one batch of θ and its 2p central-difference neighbours (step
h). ``method="newton"``: each iteration is one batch of θ's Hessian stencil (1 + 2p + 2p(p−1)
members), which gives the log-likelihood, its gradient and its Hessian together; a pass over
the log costs little more for 33 members than for 9, so its few iterations beat L-BFGS-B's many
gradient batches on long logs. The approximate covariance of θ̂ is (−∇²ℓ)⁻¹ at the optimum (the
observed information, Pawitan 2001 §9.3), and the 95 % interval exp(θ̂ ± 1.96 sd) is reported
on σ.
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


def _newton(loglik: LogLik, th0: Array, h: float, bounds: tuple[float, float], tol: float,
            maxiter: int, count: list[int]) -> tuple[Array, Array, Array, bool, str]:
    """Saddle-free Newton ascent (Dauphin et al. 2014: |eigenvalues| of the Hessian) with
    step halving; every iteration is ONE batch, the Hessian's stencil, which also gives the
    gradient. Returns θ, the stencil's values at θ, the Hessian there, success, message."""
    p = th0.size
    th = th0.copy()
    best_th, best_L, best_H, g = th0.copy(), np.zeros(0), np.zeros((p, p)), np.zeros(p)
    step, halvings = np.zeros(p), 0
    for it in range(maxiter):
        Lt = loglik(hessian_stencil(th, h))
        count[0] += len(Lt)
        if best_L.size and not (np.isfinite(Lt[0]) and Lt[0] >= best_L[0]):
            # worse than the best point: halve the step from there (at most 8 times)
            halvings += 1
            step /= 2
            if halvings > 8 or 0.5 * float(g @ step) < 1e-5:
                return best_th, best_L, best_H, True, f"converged in {it + 1} iterations"
            th = best_th + step
            continue
        if not np.isfinite(Lt[0]):
            return th, Lt, hessian_from(Lt, p, h), False, "non-finite at the start"
        best_th, best_L, best_H, halvings = th.copy(), Lt, hessian_from(Lt, p, h), 0
        g = np.array([(Lt[1 + 2 * i] - Lt[2 + 2 * i]) / (2 * h) for i in range(p)])
        w, V = np.linalg.eigh(-best_H)
        w = np.maximum(np.abs(w), 1e-8 * max(float(np.max(np.abs(w))), 1e-300))
        step = V @ ((V.T @ g) / w)
        n = float(np.max(np.abs(step)))
        if n > 1.0:  # at most e× per parameter per iteration, far from the optimum
            step *= 1.0 / n
        step = np.clip(th + step, *bounds) - th
        # converged: a tiny step, or a tiny predicted gain (a flat, unidentified direction)
        if np.max(np.abs(step)) < tol or 0.5 * float(g @ step) < 1e-5:
            return best_th, best_L, best_H, True, f"converged in {it + 1} iterations"
        th = th + step
    return best_th, best_L, best_H, False, f"stopped after {maxiter} iterations"


def fit_core(loglik: LogLik, names: Sequence[str], start: Array, *, h: float = 1e-3,
             tol: float = 1e-7, maxiter: int = 60, method: str = "lbfgs",
             bounds: tuple[float, float] = (-25.0, 5.0)) -> FitResult:
    """Maximise ``loglik`` over θ = log σ from ``start`` (σ values, (p,)).

    ``method="lbfgs"`` (default): scipy's L-BFGS-B with a 2p + 1 batch per gradient, then one
    Hessian batch; ``"newton"``: one batch of 1 + 2p + 2p(p−1) candidates per iteration
    (:func:`_newton`), fewer passes over the log (faster on long logs), but where a direction
    is not identified it stops earlier, at a flatter point, and its intervals are wider."""
    th0 = np.log(np.asarray(start, dtype=np.float64))
    p = th0.size
    E = np.eye(p) * h
    count = [0]
    if method == "newton":
        th, L, H, ok, msg = _newton(loglik, th0, h, bounds, tol, maxiter, count)
    else:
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
                       options={"ftol": 1e-13, "gtol": 1e-8, "maxiter": maxiter * 4})
        th = np.asarray(res.x)
        L = loglik(hessian_stencil(th, h))
        count[0] += len(L)
        H, ok, msg = hessian_from(L, p, h), bool(res.success), str(res.message)
    # (−H)⁻¹ with its eigenvalues floored: a direction the logs do not determine (a flat or
    # numerically convex one) gets a huge variance instead of making every interval infinite
    w, V = np.linalg.eigh(-0.5 * (H + H.T))
    definite = bool(np.all(w > 0))
    wf = np.maximum(w, 1e-10 * max(float(np.max(np.abs(w))), 1e-300))
    cov = (V / wf) @ V.T
    sd = np.minimum(np.sqrt(np.clip(np.diag(cov), 0.0, None)), 50.0)
    return FitResult(list(names), np.exp(th), np.exp(th - 1.96 * sd), np.exp(th + 1.96 * sd),
                     th, np.asarray(cov, dtype=np.float64), float(L[0]),
                     np.asarray(start, float), count[0], ok, msg,
                     {"hessian_negative_definite": definite})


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
