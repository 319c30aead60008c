"""`diffdrive fit`: noise parameters by maximum likelihood of the filter's innovations.

The parameters are fitted in log space (θ = log σ, so they stay positive and a 10× error is a
step of 2.3). Candidates run as the members of one offline filter. The default optimiser is a
saddle-free Newton ascent: each iteration is one batch of θ's Hessian stencil (1 + 2p +
p(p−1) members), which gives the log-likelihood, its gradient and its Hessian together; a
pass over the log costs little more for 31 members than for 11, so its few iterations beat
L-BFGS-B's many gradient batches (θ and its 2p central-difference neighbours, step h) on long
logs. Where Newton stops away from a maximum, scipy's L-BFGS-B goes on from there
(``method="lbfgs"`` runs it alone). The approximate covariance of θ̂ is (−∇²ℓ)⁻¹ at the optimum (the
observed information, Pawitan 2001 §9.3). The 95 % intervals are likelihood-ratio ones by
default (:func:`profile_intervals`: the likelihood itself along each parameter, so a side the
logs do not bound stays open), or exp(θ̂ ± 1.96 sd) from the curvature; both are reported on σ.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize

from diffdrive.analysis.stats import effective_samples
from diffdrive.logs.format import Log, LogError
from diffdrive.logs.offline import FILTER_KEYS, NOISE_PARAMS, run_filter, scenario_noise
from diffdrive.scenario.schema import Scenario

Array = NDArray[np.float64]
Z95 = 1.959963984540054  # the standard normal's 97.5 % point
CHI2_1_95 = Z95 ** 2  # χ²₁'s 95 % point
#: Newton stops when its last step gained and its next one promises less than this (in ℓ;
#: the intervals' cut is χ²₁(0.95)/2 = 1.92 below ℓ̂)
GAIN_TOL = 1e-3
#: … and when its last STALL_STEPS steps gained less than STALL_GAIN in ℓ together: a flat
#: direction crept along with geometrically shrinking gains (a σ running off to 0, where its
#: part of the likelihood decays as σ²) costs no more batches
STALL_GAIN, STALL_STEPS = 0.05, 3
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
    """The points of a p-parameter function's gradient and Hessian by central differences
    (Abramowitz & Stegun 25.3.23–27): θ, θ ± h eᵢ, and θ ± h(eᵢ + eⱼ) for i < j, whose mixed
    difference (25.3.27) reuses the axes' points: (M, p), M = 1 + 2p + p(p−1), 31 for five
    parameters where the four-point mixed differences (25.3.26) take 51; both err by O(h²)."""
    p = theta.size
    E = np.eye(p) * h
    pts = [theta] + [theta + s * E[i] for i in range(p) for s in (1, -1)]
    pts += [theta + s * (E[i] + E[j]) for i in range(p) for j in range(i + 1, p)
            for s in (1, -1)]
    return np.array(pts)


def hessian_from(f: Array, p: int, h: float) -> Array:
    """The Hessian from f at :func:`hessian_stencil`'s points: ∂²f/∂θᵢ∂θⱼ = [f(θ + heᵢ + heⱼ)
    + f(θ − heᵢ − heⱼ) − f(θ ± heᵢ) − f(θ ± heⱼ) + 2f(θ)] / 2h² (A & S 25.3.27)."""
    H = np.zeros((p, p))
    f0 = f[0]
    ax = [f[1 + 2 * i] + f[2 + 2 * i] for i in range(p)]  # f(θ + heᵢ) + f(θ − heᵢ)
    for i in range(p):
        H[i, i] = (ax[i] - 2 * f0) / h ** 2
    c = 1 + 2 * p
    for i in range(p):
        for j in range(i + 1, p):
            H[i, j] = H[j, i] = (f[c] + f[c + 1] - ax[i] - ax[j] + 2 * f0) / (2 * h ** 2)
            c += 2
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
    gains: list[float] = []  # of the steps taken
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
        gain = float(Lt[0] - best_L[0]) if best_L.size else math.inf
        best_th, best_L, best_H, halvings = th.copy(), Lt, hessian_from(Lt, p, h), 0
        gains.append(gain)
        if len(gains) >= STALL_STEPS and sum(gains[-STALL_STEPS:]) < STALL_GAIN:
            return (best_th, best_L, best_H, True,
                    f"converged in {it + 1} iterations (stalled: {STALL_STEPS} steps gained "
                    f"less than {STALL_GAIN:g})")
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
        # or the last step gained, and the next one promises, less than GAIN_TOL: what is
        # left is a flat direction crept along at the stencil's noise (docs/logs.md)
        if gain < GAIN_TOL and 0.5 * float(g @ step) < GAIN_TOL:
            return (best_th, best_L, best_H, True,
                    f"converged in {it + 1} iterations (gain below {GAIN_TOL:g})")
        th = th + step
    return best_th, best_L, best_H, False, f"stopped after {maxiter} iterations"


def _lbfgs(loglik: LogLik, th0: Array, h: float, bounds: tuple[float, float], maxiter: int,
           count: list[int]) -> tuple[Array, Array, Array, bool, str]:
    """scipy's L-BFGS-B, each gradient one batch of θ and its 2p central-difference
    neighbours, then one batch of the Hessian's stencil at the optimum. Returns as
    :func:`_newton`."""
    p = th0.size
    E = np.eye(p) * h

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
    return th, L, hessian_from(L, p, h), bool(res.success), str(res.message)


def _cmaes(loglik: LogLik, th0: Array, h: float, bounds: tuple[float, float], tol: float,
           maxiter: int, count: list[int]) -> tuple[Array, Array, Array, bool, str]:
    """CMA-ES (Hansen 2016, the ``cmaes`` package) over θ, each generation's population one
    batch, from θ0 with a step of 1 in log σ (a factor e); then Newton from its best point
    for the optimum's precision and Hessian. Returns as :func:`_newton`."""
    from diffdrive._extras import require

    CMA = require("cmaes", "fit").CMA
    p = th0.size
    opt = CMA(mean=np.clip(th0, bounds[0] + 1e-9, bounds[1] - 1e-9), sigma=1.0,
              bounds=np.array([bounds] * p, dtype=np.float64), seed=0)
    best_th, best_L, stall = th0.copy(), -np.inf, 0
    for _ in range(20 * maxiter):
        X = np.array([opt.ask() for _ in range(opt.population_size)])
        L = loglik(X)
        count[0] += len(X)
        j = int(np.argmax(np.where(np.isfinite(L), L, -np.inf)))
        if np.isfinite(L[j]) and L[j] > best_L + 1e-6:
            best_th, best_L, stall = X[j].copy(), float(L[j]), 0
        else:
            stall += 1
        opt.tell([(x, -float(v) if np.isfinite(v) else 1e300)
                  for x, v in zip(X, L, strict=True)])
        if opt.should_stop() or stall >= 15:
            break
    th, Lt, H, ok, msg = _newton(loglik, best_th, h, bounds, tol, maxiter, count)
    return th, Lt, H, ok, (f"CMA-ES: {opt.generation} generations of {opt.population_size}; "
                           f"then {msg}")


def fit_core(loglik: LogLik, names: Sequence[str], start: Array, *, h: float = 1e-3,
             tol: float = 1e-7, maxiter: int = 60, method: str = "newton",
             bounds: tuple[float, float] = (-25.0, 5.0),
             intervals: str = "profile") -> FitResult:
    """Maximise ``loglik`` over θ = log σ from ``start`` (σ values, (p,)).

    ``method="newton"`` (default): one batch of 1 + 2p + p(p−1) candidates per iteration
    (:func:`_newton`), few passes over the log; where it stops away from a maximum (not
    negative definite there, or a Newton decrement above 1e-3), L-BFGS-B goes on from its
    best point. ``"lbfgs"``: scipy's L-BFGS-B alone, a 2p + 1 batch per gradient (many more
    passes), then one Hessian batch. ``"cmaes"``: CMA-ES (:func:`_cmaes`, the ``fit`` extra), a
    population per batch, global over a rugged or multimodal likelihood, then Newton.
    ``intervals``: "profile" (default: :func:`profile_intervals`, one more batch, its hull
    with the curvature's) or "curvature" (θ̂ ± 1.96 sd from the observed information)."""
    th0 = np.log(np.asarray(start, dtype=np.float64))
    p = th0.size
    count = [0]
    if method == "newton":
        th, L, H, ok, msg = _newton(loglik, th0, h, bounds, tol, maxiter, count)
        g = np.array([(L[1 + 2 * i] - L[2 + 2 * i]) / (2 * h) for i in range(p)])
        w, V = np.linalg.eigh(-0.5 * (H + H.T))
        inside = (th > bounds[0] + 1e-6) & (th < bounds[1] - 1e-6)  # not pinned at a bound
        decrement = float(np.sum((V.T @ np.where(inside, g, 0.0)) ** 2
                                 / np.maximum(np.abs(w), 1e-12)))
        flat = msg.endswith(("(gain below " + f"{GAIN_TOL:g})", f"less than {STALL_GAIN:g})"))
        if not (ok and (flat or (np.all(w > 0) and decrement < 1e-3))):
            # Newton stopped away from a maximum (a non-concave region where its step
            # halving found no gain): L-BFGS-B goes on from its best point
            th, L, H, ok, msg2 = _lbfgs(loglik, th, h, bounds, maxiter, count)
            msg = f"{msg}; then L-BFGS-B: {msg2}"
    elif method == "lbfgs":
        th, L, H, ok, msg = _lbfgs(loglik, th0, h, bounds, maxiter, count)
    elif method == "cmaes":
        th, L, H, ok, msg = _cmaes(loglik, th0, h, bounds, tol, maxiter, count)
    else:
        raise ValueError(f"method={method!r}: expected 'newton', 'lbfgs' or 'cmaes'")
    # (−H)⁻¹ with its eigenvalues floored: a direction the logs do not determine (a flat or
    # numerically convex one) gets a huge variance instead of making every interval infinite
    w, V = np.linalg.eigh(-0.5 * (H + H.T))
    definite = bool(np.all(w > 0))
    wf = np.maximum(w, 1e-10 * max(float(np.max(np.abs(w))), 1e-300))
    cov = (V / wf) @ V.T
    sd = np.minimum(np.sqrt(np.clip(np.diag(cov), 0.0, None)), 50.0)
    extra: dict[str, Any] = {"hessian_negative_definite": definite, "intervals": intervals}
    if intervals == "profile":
        lo, hi, open_ends, n = profile_intervals(loglik, th, float(L[0]), cov, bounds)
        count[0] += n
        extra["interval_open"] = open_ends
        if p > 1 and definite:
            # the ridge's ends are inside the LR interval (a lower bound on the profile above
            # the cut is a profile above it); where the ridge falls faster than the
            # quadratic, which the profile itself need not, the curvature's end is kept (not
            # on an open side, where the ridge already reached the bound)
            low_open = np.array([o in ("low", "both") for o in open_ends])
            high_open = np.array([o in ("high", "both") for o in open_ends])
            lo = np.where(low_open, lo, np.minimum(lo, th - Z95 * sd))
            hi = np.where(high_open, hi, np.maximum(hi, th + Z95 * sd))
    elif intervals == "curvature":
        lo, hi = th - Z95 * sd, th + Z95 * sd
    else:
        raise ValueError(f"intervals={intervals!r}: expected 'profile' or 'curvature'")
    return FitResult(list(names), np.exp(th), np.exp(lo), np.exp(hi),
                     th, np.asarray(cov, dtype=np.float64), float(L[0]),
                     np.asarray(start, float), count[0], ok, msg, extra)


#: the profile grid along each half-ray, in units of the curvature's sd (denser near 1.96,
#: where a quadratic likelihood crosses; the signed root interpolates between), capped at
#: the parameter's bound
PROFILE_GRID = np.array([0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 6.0, 10.0, 25.0])
#: and steps in log σ whatever the curvature says (a floored, huge sd, or a tiny one)
PROFILE_STEPS = np.array([1.0, 3.0, 9.0, 27.0])


def profile_intervals(loglik: LogLik, th: Array, L0: float, cov: Array,
                      bounds: tuple[float, float], slices: bool = True,
                      ) -> tuple[Array, Array, list[str], int]:
    """95 % likelihood-ratio intervals, {θ_j : ℓ_p(θ_j) ≥ ℓ̂ − χ²₁(0.95)/2} (Pawitan 2001
    §3.4, §9.6), the profile ℓ_p taken along the path on which the other parameters follow
    their conditional optimum under the quadratic approximation at θ̂: θ̂ + t Σ_{·j}/Σ_jj. On a
    quadratic likelihood this is the exact profile and gives θ̂_j ± 1.96 sd; elsewhere it
    is a lower bound on the profile, so every point of its interval is inside the LR one. It
    follows the likelihood's own shape along θ_j: a side on which the logs do not bound the
    parameter stays open, where the curvature would give a symmetric, too narrow interval.
    (With p > 1, :func:`fit_core` reports the hull of this interval and the curvature's:
    where the ridge falls faster than the quadratic, the true profile need not.)
    ``slices`` (default): also the slice through θ̂ with the others held, another lower bound
    on the profile, better where the quadratic approximation is poor (the ridge can then
    move the others where the likelihood falls although the profile stays flat), taking the
    larger of the two at each point. All 2p half-rays are one batch. Returns the lower and
    upper ends (log space), for each parameter "" / "low" / "high" / "both" (the ends where
    ℓ did not fall far enough before the bounds), and the candidates evaluated.

    th (p,), cov (p, p)."""
    p = th.size
    drop = 0.5 * CHI2_1_95  # ℓ̂ − ℓ at the ends: √(2 drop) = 1.96
    lo, hi = th.copy(), th.copy()
    rays, ts = [], []
    for j in range(p):
        d = cov[:, j] / cov[j, j]
        sd = math.sqrt(cov[j, j])
        for s in (-1.0, 1.0):
            # out to θ_j's own bound; another parameter reaching its bound stays there
            room = bounds[1] - th[j] if s > 0 else th[j] - bounds[0]
            t = np.unique(np.minimum(np.r_[PROFILE_GRID * sd, PROFILE_STEPS], room))
            t = t[t > 0]
            rays.append((j, s, t))
            for path in (d, np.eye(p)[j])[:1 + slices]:
                ts.append(np.clip(th[None] + s * t[:, None] * path[None], *bounds))
    Lr = loglik(np.vstack(ts)) if ts else np.zeros(0)
    Lr = np.where(np.isfinite(Lr), Lr, -np.inf)
    at = 0
    open_ends: list[str] = [""] * p
    for j, s, t in rays:
        f = Lr[at:at + t.size]
        at += t.size
        if slices:  # both are lower bounds on the profile: the larger is the tighter
            f = np.maximum(f, Lr[at:at + t.size])
            at += t.size
        below = np.flatnonzero(f < L0 - drop)
        if below.size:
            # the first grid point below the cut: interpolate the signed root of the
            # deviance, √(2(ℓ̂ − ℓ)), linearly from the point before (exact on a quadratic)
            g = int(below[0])
            t0, f0 = (0.0, L0) if g == 0 else (float(t[g - 1]), float(f[g - 1]))
            t1, f1 = float(t[g]), float(f[g])
            r0, r1 = math.sqrt(2 * max(L0 - f0, 0.0)), math.sqrt(2 * (L0 - f1))
            frac = 1.0 if not np.isfinite(f1) else (Z95 - r0) / (r1 - r0)
            end = t0 + frac * (t1 - t0)
        else:
            end = float(t[-1]) if t.size else 0.0
            side = "low" if s < 0 else "high"
            open_ends[j] = side if open_ends[j] in ("", side) else "both"
        if s < 0:
            lo[j] = th[j] - end
        else:
            hi[j] = th[j] + end
    return lo, hi, open_ends, int(Lr.size)


def models_of(logs: Sequence[Log], model: Scenario | Sequence[Scenario]) -> list[Scenario]:
    """One model per log: ``model`` (or a sequence of one) for all, or a sequence of them in
    the logs' order (each log with its own map, start and sensors; the fitted parameters are
    shared)."""
    models = [model] if isinstance(model, Scenario) else list(model)
    if len(models) == 1:
        return models * len(logs)
    if len(models) != len(logs):
        raise ValueError(f"{len(models)} models for {len(logs)} logs: expected one model for "
                         "all the logs, or one per log in their order")
    return models


def log_likelihood(logs: Sequence[Log], model: Scenario | Sequence[Scenario],
                   names: Sequence[str], sigmas: Array) -> Array:
    """Σ over ``logs`` of the offline filter's innovation log-likelihood, for M candidate
    settings ``sigmas`` (M, p) of the parameters ``names``: (M,). ``model``: one for all the
    logs or one per log (:func:`models_of`)."""
    sig = np.atleast_2d(np.asarray(sigmas, dtype=np.float64))
    noise = {n: sig[:, j] for j, n in enumerate(names)}
    return np.sum([run_filter(log, m, noise, sig.shape[0], keep=False).loglik
                   for log, m in zip(logs, models_of(logs, model), strict=True)], axis=0)


def likelihood_surface(logs: Sequence[Log], model: Scenario | Sequence[Scenario], fit: FitResult,
                       pair: tuple[str, str], grid: int = 15,
                       span: float = 1.5) -> tuple[Array, Array, Array]:
    """The log-likelihood over a grid of two fitted parameters ``pair``, the others at their
    fitted values, e^±span about the fit (one batch): (a (g,), b (g,), L (g, g), rows b)."""
    names = list(fit.names)
    i, j = names.index(pair[0]), names.index(pair[1])
    a = fit.value[i] * np.exp(np.linspace(-span, span, grid))
    b = fit.value[j] * np.exp(np.linspace(-span, span, grid))
    A, B = np.meshgrid(a, b)
    sig = np.tile(fit.value, (A.size, 1))
    sig[:, i], sig[:, j] = A.ravel(), B.ravel()
    return a, b, log_likelihood(logs, model, names, sig).reshape(A.shape)


def fit_noise(logs: Log | Sequence[Log], model: Scenario | Sequence[Scenario],
              params: Sequence[str], start: dict[str, float] | None = None,
              **options: Any) -> FitResult:
    """Fit the noise parameters ``params`` (names of
    :data:`~diffdrive.logs.offline.NOISE_PARAMS`) of ``model`` to one or several logs
    jointly: one model for all, or one per log (each log's own map, start and sensors, the
    parameters shared). ``start``: initial σ's (default the first model's)."""
    logs = [logs] if isinstance(logs, Log) else list(logs)
    models = models_of(logs, model)
    for n in params:
        if n not in NOISE_PARAMS:
            raise KeyError(f"--params {n!r}: expected one of {', '.join(NOISE_PARAMS)}")
    base = scenario_noise(models[0])
    x0 = np.array([max((start or {}).get(n, base[n]), 1e-6) for n in params])
    for log, m in zip(logs, models, strict=True):  # a likelihood not finite at the start
        L0 = float(log_likelihood([log], m, params, x0[None])[0])  # has nothing to climb
        if not math.isfinite(L0):
            raise LogError(f"{log.source}: the log-likelihood at the start σ's is {L0!r}, "
                           "expected a finite number: an input or reading the model cannot "
                           "explain; nothing fitted")
    return fit_core(lambda th: log_likelihood(logs, models, params, np.exp(th)), params, x0,
                    **options)


#: the reading σ's a fit can correct for readings whose errors are correlated, and the
#: innovation components that show it: (sensor kind, the components of a reading, stride)
CORRELATED_SIGMAS: dict[str, tuple[str, tuple[int, ...], int]] = {
    "sensors.pose.sigma_xy": ("pose", (0, 1), 3),
    "sensors.pose.sigma_theta": ("pose", (2,), 3),
    "sensors.heading.sigma": ("heading", (0,), 1),
    "sensors.ranges.sigma_abs": ("ranges", (0,), 1),
    "sensors.ranges.sigma_rel": ("ranges", (0,), 1),
    "sensors.landmarks.sigma_range": ("landmarks", (0,), 2),
    "sensors.landmarks.sigma_range_rel": ("landmarks", (0,), 2),
    "sensors.landmarks.sigma_bearing": ("landmarks", (1,), 2),
}


def correlation_factors(logs: Sequence[Log], model: Scenario | Sequence[Scenario],
                        names: Sequence[str], values: Array) -> dict[str, float]:
    """For each reading σ of ``names`` (CORRELATED_SIGMAS) at ``values`` (p,): the integrated
    autocorrelation time τ of its readings' normalised innovations ν/√S, in the order the
    filter used them, over ``logs`` (n / :func:`~diffdrive.analysis.stats.effective_samples`,
    Geyer's initial positive sequence; pooled over the logs by their numbers of readings;
    at least 1). White readings give τ ≈ 1. A filter that takes correlated readings as
    independent averages τ of them as if they were τ times as many, and is overconfident by
    about that factor (docs/logs.md, "Correlated readings")."""
    models = models_of(logs, model)
    want = {n: CORRELATED_SIGMAS[n] for n in names if n in CORRELATED_SIGMAS}
    if not want:
        return {}
    noise = {n: float(v) for n, v in zip(names, values, strict=True)}
    sums = {n: [0.0, 0] for n in want}
    for log, m in zip(logs, models, strict=True):
        run = run_filter(log, m, noise, 1)
        for n, (kind, comps, stride) in want.items():
            if kind not in run.y:
                continue
            z = run.y[kind][0] / run.sd[kind][0]  # (T+1, m): row by row, in the filter's order
            cols = [c for c in range(z.shape[1]) if c % stride in comps]
            v = z[:, cols].ravel()
            v = v[np.isfinite(v)]
            if v.size >= 4:
                sums[n][0] += v.size * v.size / effective_samples(v)
                sums[n][1] += v.size
    return {n: max(1.0, a / k) if k else 1.0 for n, (a, k) in sums.items()}


#: the fixed point of :func:`decorrelated`: stop when no factor √τ moves by more than this
#: share, or after this many passes
TAU_RTOL, TAU_PASSES = 0.01, 12


def _scaled(fit: FitResult, k: Array, extra: dict[str, Any]) -> FitResult:
    """``fit`` with its σ's, intervals and θ scaled by k (p,)."""
    return FitResult(list(fit.names), fit.value * k, fit.lower * k, fit.upper * k,
                     fit.theta + np.log(k), fit.cov, fit.loglik, fit.start, fit.evaluations,
                     fit.success, fit.message, extra)


def decorrelated(fit: FitResult, logs: Sequence[Log],
                 model: Scenario | Sequence[Scenario]) -> FitResult:
    """``fit`` with each reading σ scaled by √τ: the σ a filter assuming white readings should
    take so that its covariance matches its errors, where the maximum-likelihood σ is that of
    one reading. τ is its readings' integrated autocorrelation time (:func:`correlation_factors`)
    in the filter that then runs: the one with the scaled σ's, as the fitted scenario writes
    them (:func:`written_values`, the first model's σ where the logs leave a side open; the ML
    value there is wherever the optimiser stopped). A filter that weights its readings less
    leaves more of a persistent error in its innovations, so τ grows with the σ it is taken at,
    and σ = σ̂ √τ(σ) is solved by fixed-point iteration from τ(σ̂), one pass of the filter
    each, until no factor moves by more than TAU_RTOL (at most TAU_PASSES passes;
    docs/logs.md, "Correlated readings"). The estimates, intervals and θ are scaled alike;
    extra["ml_value"] keeps the fitted σ's, extra["correlation_factor"] the τ's and
    extra["correlation_passes"] the passes run."""
    prior = scenario_noise(models_of(logs, model)[0])
    k = np.ones(len(fit.names))
    f: dict[str, float] = {}
    passes = 0
    while passes < TAU_PASSES:
        passes += 1
        at = written_values(_scaled(fit, k, fit.extra), prior)
        f = correlation_factors(logs, model, fit.names, at)
        k_new = np.array([math.sqrt(f.get(n, 1.0)) for n in fit.names])
        moved = float(np.max(np.abs(k_new / k - 1.0)))
        k = k_new
        if moved <= TAU_RTOL:
            break
    extra = {**fit.extra, "ml_value": fit.value.tolist(),
             "correlation_factor": {n: f[n] for n in fit.names if n in f},
             "correlation_passes": passes}
    return _scaled(fit, k, extra)


def written_values(fit: FitResult, prior: dict[str, float] | None = None) -> Array:
    """The σ's a fitted scenario takes: the estimates, except where the logs do not bound a
    parameter on a side (its ML value is then wherever the optimiser stopped, often near 0,
    and a filter assuming it would be overconfident). There the logs leave the model's own
    value standing (``prior``: name → σ, the model's), clipped to the 95 % interval, the
    values the logs allow; without a prior, the interval's upper end, the largest σ they
    allow (a filter that errs on the cautious side)."""
    opened = fit.extra.get("interval_open", [""] * len(fit.names))
    out = []
    for n, v, lo, hi, o in zip(fit.names, fit.value, fit.lower, fit.upper, opened,
                               strict=True):
        if not o:
            out.append(float(v))
        elif prior is not None and n in prior:
            out.append(float(min(max(prior[n], lo), hi)))
        else:
            out.append(float(hi))
    return np.array(out)


def fitted_overrides(fit: FitResult, model: Scenario | None = None) -> dict[str, Any]:
    """The scenario keys of a fit (:func:`written_values`, with ``model``'s values as the
    prior): robot noise and the estimation's
    assumed copy of it, the sensors' σ's; process_pose_std as three equal values; the initial
    σ's into robot.initial_pose_std (the components not fitted from ``model``, else 0)."""
    out: dict[str, Any] = {}
    init = list(model.robot.initial_pose_std) if model is not None else [0.0, 0.0, 0.0]
    prior = scenario_noise(model) if model is not None else None
    for n, v in zip(fit.names, written_values(fit, prior).tolist(), strict=True):
        if n == "robot.initial_pose_std.xy":
            init[0] = init[1] = v
            out["robot.initial_pose_std"] = init
        elif n == "robot.initial_pose_std.theta":
            init[2] = v
            out["robot.initial_pose_std"] = init
        elif n in FILTER_KEYS:  # the plant's σ and the filter's own alike
            out[n] = v
            out[FILTER_KEYS[n]] = v
        elif n == "estimation.process_pose_std":
            out[n] = [v, v, v]
        else:
            out[n] = v
    if "robot.initial_pose_std" in out and model is not None:  # P0 as fitted, not floored
        low = min(float(np.min(np.square(out["robot.initial_pose_std"]))),
                  float(model.estimation.initial_variance_floor))
        out["estimation.initial_variance_floor"] = max(low, 1e-12)
    return out


def fitted_params_toml(overrides: dict[str, Any], names: Sequence[str] = ()) -> str:
    """fitted_params.toml: only the keys a fit sets (:func:`fitted_overrides`: dotted scenario
    key → value) as nested TOML tables, to lay over another scenario with ``--overlay`` (the
    keys as ``--set`` would give them, so the fitted scenario is the model with this file over
    it). ``names``: the fitted parameters, for the file's comment."""
    from diffdrive.logs.toml_out import to_toml

    nested: dict[str, Any] = {}
    for key, value in overrides.items():
        *parents, leaf = key.split(".")
        node = nested
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    head = "# diffdrive fit: the fitted keys" + (f" ({', '.join(names)})" if names else "")
    return f"{head}; lay over a scenario with --overlay\n" + to_toml(nested)
