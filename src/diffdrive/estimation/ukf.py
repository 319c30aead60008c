r"""Unscented Kalman filters, batched over N independent members (robots).

Equations: E. A. Wan and R. van der Merwe, "The Unscented Kalman Filter for Nonlinear
Estimation", Proc. IEEE AS-SPCC (2000), and R. van der Merwe's PhD thesis (2004). Names and
semantics follow FilterPy's ``UnscentedKalmanFilter`` (R. Labbe), including FilterPy ≥ 2.0's
choice of *redrawing* the sigma points from the prior (x⁻, P⁻) before the measurement update in
the additive-noise filter (so that Q is reflected in the measurement sigma points).

Shapes
------
N members, state n, measurement m, S = 2n+1 sigma points (2L+1 for the augmented filter).
Unbatched input (x: (n,), P: (n, n)) gives unbatched output; internally everything is
batched.

Vectorised process and measurement models
-----------------------------------------
By default (``vectorized=True``) the models are called **once per step for all members and
all sigma points**::

    fx(sigmas, dt, **fx_args) -> (N, S, n)       sigmas: (N, S, n)
    hx(sigmas, **hx_args)     -> (N, S, m)       sigmas: (N, S, n)

A per-member control ``u`` is passed to ``fx`` as the keyword ``u`` with shape (N, k) (N = 1
for an unbatched filter; a shared (k,) is broadcast), so a model broadcasts it over the sigma
axis itself, e.g.::

    def fx(s, dt, u):                      # s: (N, S, 3), u: (N, 2) = (v, ω)
        v, w = u[:, None, 0], u[:, None, 1]
        th = s[..., 2]
        return np.stack([s[..., 0] + dt * v * np.cos(th),
                         s[..., 1] + dt * v * np.sin(th),
                         th + dt * w], axis=-1)

``sigmas`` is a read-only-by-convention *view* onto the filter's component-major storage (it
may be non-contiguous): models must not modify it in place, and should write their result
with ``np.stack(..., axis=-1)`` or into a new array. ``dt`` and other keyword arguments are
passed through unchanged. With ``vectorized=False`` the models are
called FilterPy-style, once per member and sigma point, with (n,)-shaped points; ``u`` is then
(k,) and, for a batched filter, every ndarray keyword argument whose leading axis has length N
is indexed per member. This is convenient and slow.

Hooks
-----
All hooks work on the trailing axis and broadcast over leading axes, and must not modify
their inputs (the factories :func:`angle_residual`, :func:`circular_mean`, :func:`angle_add` in
:mod:`diffdrive.estimation.angles` do this, and also work in FilterPy):

- ``residual_x(a, b)``, ``residual_z(a, b)``: (..., n) − (..., n) → (..., n); used for the
  covariances, the cross covariance and the innovation.
- ``x_mean_fn(sigmas, Wm)``, ``z_mean_fn``: sigmas (N, S, n), Wm (S,) → (N, n).
- ``state_add(x, dx)``: (..., n) ⊞ (..., n) → (..., n); used to form sigma points and to apply
  the gain. Without it, the points' ``subtract`` hook (if any) forms the points, FilterPy-style.

Performance
-----------
Internally sigma points are stored component-major, (n, S, N), so that each pass of the
transform runs over contiguous rows of length N; the Cholesky factor of P computed by the
positive-definiteness check after each step is reused for the next sigma points. With plain
arithmetic (no residual_x / state_add hooks) the cross covariance uses the known offsets of
the points, χ − x = ±oₖ, instead of a sum over all of them.

Repairs and errors
------------------
After every predict/update the covariance is symmetrised and checked (Cholesky); a member
that is not positive definite is repaired by eigenvalue clipping and counted in
``repairs`` (one count per call and member; ``last_repaired`` tells which members the last
call repaired; the pure functions return the mask as ``repaired``). The innovation covariance
S is treated the same way (positive leading minors), and so is a P assigned by the user
before it is factorised for the sigma points. A non-finite covariance or
state raises :class:`~diffdrive.estimation.linalg.CovarianceError` naming the step and member,
and the filter keeps its previous state.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from diffdrive.estimation import _tcore as tc
from diffdrive.estimation._base import (
    FilterBase,
    as_batch_vec,
    as_batch_z,
    as_cov,
    as_mask,
    split_kwargs,
)
from diffdrive.estimation._tcore import CovarianceError
from diffdrive.estimation.angles import angle_add, angle_residual, circular_mean, wrap_angle
from diffdrive.estimation.sigma_points import BinaryFn, SigmaPoints, SqrtFn

__all__ = [
    "AugmentedUKFPrediction",
    "AugmentedUnscentedKalmanFilter",
    "UKFPrediction",
    "UKFUpdate",
    "UnscentedKalmanFilter",
    "angle_add",
    "angle_residual",
    "aukf_predict",
    "circular_mean",
    "ukf_predict",
    "ukf_update",
    "unscented_transform",
    "wrap_angle",
]

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
MeanFn = Callable[[Array, Array], Array]
Model = Callable[..., Any]

# Internally everything is component-major (see ``_tcore``): sigma points (k, S, N), means
# (k, N), covariances (k, k, N). Models and hooks see (N, S, k) / (N, k) views of these.


# ----------------------------------------------------------------------------- transform


def centered_weighted_sum(Wm: Array, T: Array) -> Array:
    """Σₛ Wₛ Tₛ written as T₀ + Σ_{s≥1} Wₛ (Tₛ − T₀), which is the same since Σ W = 1.

    With α = 1e-3 the centre weight is W₀ ≈ −10⁶: the plain sum cancels terms of 10⁶ |T| and
    loses six digits (its result then depends on the summation order, e.g. on the batch
    layout). The centred form sums small deviations and keeps them.

    T: (k, S, N) → (k, N).
    """
    T0 = T[:, 0, :]
    return T0 + np.matmul(Wm[1:], T[:, 1:, :] - T0[:, None, :])


def _mean_T(T: Array, Wm: Array, mean_fn: MeanFn | None) -> Array:
    """Weighted mean (k, N) of sigma points T: (k, S, N)."""
    if mean_fn is None:
        return centered_weighted_sum(Wm, T)
    return tc.vec_T(mean_fn(tc.pts_N(T), Wm))


def _resid_T(T: Array, mT: Array, residual_fn: BinaryFn | None) -> Array:
    """Residuals (k, S, N) of sigma points T: (k, S, N) from means mT: (k, N)."""
    if residual_fn is None:
        return T - mT[:, None, :]
    return tc.pts_T(residual_fn(tc.pts_N(T), mT.T[:, None, :]))


def _ut_T(
    T: Array,
    Wm: Array,
    Wc: Array,
    noise: Array | None,
    mean_fn: MeanFn | None,
    residual_fn: BinaryFn | None,
) -> tuple[Array, Array, Array]:
    """Unscented transform, component-major: → mean (k, N), cov (k, k, N), residuals."""
    mT = _mean_T(T, Wm, mean_fn)
    dT = _resid_T(T, mT, residual_fn)
    cov = tc.wouter_sym(dT, Wc)
    if noise is not None:
        cov += tc.bcast(noise)
    return mT, cov, dT


def unscented_transform(
    sigmas: ArrayLike,
    Wm: ArrayLike,
    Wc: ArrayLike,
    noise_cov: ArrayLike | None = None,
    mean_fn: MeanFn | None = None,
    residual_fn: BinaryFn | None = None,
) -> tuple[Array, Array]:
    """Mean and covariance of weighted sigma points (Wan & van der Merwe 2000, eqs. 7-8).

    Parameters
    ----------
    sigmas : (S, n) or (N, S, n)
    Wm, Wc : (S,)
        Mean and covariance weights.
    noise_cov : (n, n) or (N, n, n), optional
        Added to the covariance (additive noise).
    mean_fn : callable, optional
        ``mean_fn(sigmas: (N, S, n), Wm: (S,)) -> (N, n)``, e.g. :func:`circular_mean`.
    residual_fn : callable, optional
        ``residual_fn(a: (..., n), b: (..., n)) -> (..., n)``, e.g. :func:`angle_residual`.

    Returns
    -------
    mean : (n,) or (N, n)
    cov : (n, n) or (N, n, n)
    """
    s = np.asarray(sigmas, dtype=np.float64)
    batched = s.ndim == 3
    if not batched:
        s = s[None]
    Q = None if noise_cov is None else tc.mat_T(np.asarray(noise_cov, dtype=np.float64))
    mT, cov, _ = _ut_T(
        tc.pts_T(s), np.asarray(Wm, dtype=np.float64), np.asarray(Wc, dtype=np.float64), Q,
        mean_fn, residual_fn,
    )
    mean, P = np.ascontiguousarray(mT.T), np.ascontiguousarray(tc.mat_N(cov))
    return (mean, P) if batched else (mean[0], P[0])


def _eval(
    fn: Model,
    args: Sequence[tuple[Any, bool]],
    kwargs: Mapping[str, Any],
    vectorized: bool,
    split: bool,
    out_dim: int,
    name: str,
) -> Array:
    """Call a model on sigma points; returns its output component-major, (out_dim, S, N).

    ``args`` holds ``(value, per_point)`` pairs; per-point values are component-major
    (k, S, N) and are handed to the model as (N, S, k) views. Vectorised: one call.
    Otherwise one call per member and point with (k,) values, and (if ``split``) keyword
    arrays with leading axis N indexed per member.
    """
    _, S, N = args[0][0].shape
    vals = [(tc.pts_N(a) if per_point else a, per_point) for a, per_point in args]
    if vectorized:
        out = np.asarray(fn(*(v for v, _ in vals), **kwargs), dtype=np.float64)
        if out.shape != (N, S, out_dim):
            raise ValueError(f"{name} must return shape {(N, S, out_dim)}, got {out.shape}")
        return tc.pts_T(out)
    outT = np.empty((out_dim, S, N))
    for i in range(N):
        kw = split_kwargs(kwargs, i, N) if split else dict(kwargs)
        for j in range(S):
            a = [v[i, j] if per_point else v for v, per_point in vals]
            r = np.asarray(fn(*a, **kw), dtype=np.float64)
            if r.size != out_dim:
                raise ValueError(f"{name} must return {out_dim} values, got shape {r.shape}")
            outT[:, j, i] = r.reshape(out_dim)
    return outT


# ----------------------------------------------------------------------------- results


class UKFPrediction(NamedTuple):
    """Result of :func:`ukf_predict` (unbatched shapes drop N)."""

    x: Array  #: (N, n) prior mean
    P: Array  #: (N, n, n) prior covariance
    sigmas: Array  #: (N, S, n) sigma points of the input (x, P)
    sigmas_f: Array  #: (N, S, n) the same points through fx
    repaired: BoolArray  #: (N,) members whose covariance needed a repair


class AugmentedUKFPrediction(NamedTuple):
    """Result of :func:`aukf_predict` (unbatched shapes drop N)."""

    x: Array  #: (N, n) prior mean
    P: Array  #: (N, n, n) prior covariance
    sigmas_f: Array  #: (N, S, n) state part of the augmented points, through fx
    sigmas_v: Array | None  #: (N, S, dim_v) measurement-noise part, if augmented
    repaired: BoolArray  #: (N,) members whose covariance needed a repair


class UKFUpdate(NamedTuple):
    """Result of :func:`ukf_update` (unbatched shapes drop N)."""

    x: Array  #: (N, n) posterior mean
    P: Array  #: (N, n, n) posterior covariance
    y: Array  #: (N, m) innovation residual_z(z, ẑ); 0 where not measured
    S: Array  #: (N, m, m) innovation covariance
    SI: Array  #: (N, m, m) its inverse
    K: Array  #: (N, n, m) gain; 0 where not measured
    nis: Array  #: (N,) yᵀ S⁻¹ y; 0 where not measured
    z_pred: Array  #: (N, m) predicted measurement ẑ
    sigmas_h: Array  #: (N, S, m) sigma points through hx
    measured: BoolArray  #: (N,) members that used a measurement
    repaired: BoolArray  #: (N,) members whose P or S needed a repair


class _Update(NamedTuple):
    """Component-major update result (internal)."""

    x: Array
    P: Array
    L: Array
    y: Array
    S: Array
    SI: Array
    K: Array
    nis: Array
    z_pred: Array
    sigmas_h: Array
    measured: BoolArray
    repaired: BoolArray

    def public(self) -> UKFUpdate:
        return UKFUpdate(
            self.x.T, tc.mat_N(self.P), self.y.T, tc.mat_N(self.S), tc.mat_N(self.SI),
            tc.mat_N(self.K), self.nis, self.z_pred.T, tc.pts_N(self.sigmas_h), self.measured,
            self.repaired,
        )


def _unbatch(t: Any, batched: bool) -> Any:
    if batched:
        return t
    return type(t)(*(None if v is None else v[0] for v in t))


# ----------------------------------------------------------------------------- cores


def _sigmas_T(
    xT: Array,
    PT: Array,
    points: SigmaPoints,
    state_add: BinaryFn | None,
    step: int | None,
    sqrt: SqrtFn | None,
    L: Array | None,
) -> tuple[Array, BoolArray, Array]:
    """Sigma points (n, S, N) of (x, P), the repair mask and the offsets OT: (n, n, N).

    ``L``: a known Cholesky factor of P (n, n, N), reused instead of refactorising.
    """
    if L is not None and sqrt is None and points.sqrt is None:
        OT, rep = np.sqrt(points.scale) * L, np.zeros(xT.shape[1], dtype=bool)
    else:
        OT, rep = points.offsets_T(PT, step, sqrt)
    add = state_add if state_add is not None else points._add_hook
    return points.assemble_T(xT, OT, add), rep, OT


def predict_core(
    xT: Array,
    PT: Array,
    QT: Array | None,
    fx: Model,
    points: SigmaPoints,
    dt: Any,
    fx_args: Mapping[str, Any],
    x_mean_fn: MeanFn | None,
    residual_x: BinaryFn | None,
    state_add: BinaryFn | None,
    vectorized: bool,
    split: bool,
    step: int | None,
    sqrt: SqrtFn | None = None,
    L: Array | None = None,
) -> tuple[Array, Array, Array, Array, Array, BoolArray]:
    """Additive-noise time update → (x⁻, P⁻, chol(P⁻), sigmas, sigmas through fx, repaired)."""
    n = xT.shape[0]
    sT, rep, _ = _sigmas_T(xT, PT, points, state_add, step, sqrt, L)
    fT = _eval(fx, [(sT, True), (dt, False)], fx_args, vectorized, split, n, "fx")
    mT, Pp, _ = _ut_T(fT, points.Wm, points.Wc, QT, x_mean_fn, residual_x)
    tc.check_finite(mT, "predicted state", step)
    Pp, Lp, rep2 = tc.chol_repair(Pp, step, symmetric=True)  # Q is symmetrised on input
    return mT, Pp, Lp, sT, fT, rep | rep2


def _update_core(
    xT: Array,
    PT: Array,
    zT: Array,
    RT: Array | None,
    hx: Model,
    points: SigmaPoints,
    hx_args: Mapping[str, Any],
    z_mean_fn: MeanFn | None,
    residual_x: BinaryFn | None,
    residual_z: BinaryFn | None,
    state_add: BinaryFn | None,
    mask: BoolArray | None,
    sT: Array | None,
    vT: Array | None,
    vectorized: bool,
    split: bool,
    step: int | None,
    sqrt: SqrtFn | None = None,
    L: Array | None = None,
) -> _Update:
    """Measurement update (Wan & van der Merwe 2000, eqs. 15-17), component-major.

    ``sT`` (n, S, N): sigma points representing (x, P), drawn here if None. ``vT``
    (dim_v, S, N): measurement-noise part of augmented points (then R is not added).
    """
    N = xT.shape[1]
    m = zT.shape[0]
    rep = np.zeros(N, dtype=bool)
    OT = None
    if sT is None:
        sT, rep, OT = _sigmas_T(xT, PT, points, state_add, step, sqrt, L)
    args: list[tuple[Any, bool]] = [(sT, True)]
    if vT is not None:
        args.append((vT, True))
    hT = _eval(hx, args, hx_args, vectorized, split, m, "hx")
    Wc = points.Wc
    zpT, ST, dzT = _ut_T(hT, points.Wm, Wc, RT if vT is None else None, z_mean_fn, residual_z)
    tc.check_finite(zpT, "predicted measurement", step)
    ST, SIT, repS = tc.inv_repair(ST, step, symmetric=True)  # R is symmetrised on input
    # Cross covariance P_xz = Σ Wc (χ − x)(Z − ẑ)ᵀ, (n, m, N). For points we drew ourselves
    # as x ± oₖ with plain arithmetic and equal weights Wc₁.. (Merwe, Julier), χ − x = ±oₖ
    # exactly, so P_xz = Wc₁ Σₖ oₖ (dZₖ − dZₙ₊ₖ)ᵀ: one small product instead of S of them.
    if (
        OT is not None
        and residual_x is None
        and state_add is None
        and points.subtract is None
        and points.symmetric
        and np.all(Wc[1:] == Wc[1])
    ):
        K_ = OT.shape[1]
        PxzT = Wc[1] * tc.mm_t(OT, dzT[:, 1 : K_ + 1] - dzT[:, K_ + 1 :])
    else:
        PxzT = tc.wouter(_resid_T(sT, xT, residual_x), Wc, dzT)
    KT = tc.mm(PxzT, SIT)
    if mask is not None:
        zT = np.where(mask, zT, zpT)  # absent measurements may be NaN: never read them
    if residual_z is None:
        yT = zT - zpT
    else:
        yT = tc.vec_T(residual_z(zT.T, zpT.T))
    measured = np.ones(N, dtype=bool) if mask is None else mask
    if mask is not None:
        yT = np.where(mask, yT, 0.0)
        KT = np.where(mask, KT, 0.0)
        PxzT = np.where(mask, PxzT, 0.0)
    dx = tc.mv(KT, yT)
    if state_add is None:
        x_new = xT + dx
    else:
        x_new = tc.vec_T(state_add(xT.T, dx.T))
        if mask is not None:
            x_new = np.where(mask, x_new, xT)
    # P − K S Kᵀ, written P − K P_xzᵀ (K S = P_xz): one product fewer; symmetrised below.
    P_new = PT - tc.mm_t(KT, PxzT)
    tc.check_finite(x_new, "updated state", step)
    P_new, L_new, rep2 = tc.chol_repair(P_new, step)
    nis = tc.quad(yT, SIT)
    repaired = rep | rep2 | (repS & measured)
    return _Update(x_new, P_new, L_new, yT, ST, SIT, KT, nis, zpT, hT, measured, repaired)


# ----------------------------------------------------------------------------- pure API


def _inputs(x: ArrayLike, P: ArrayLike, n: int | None) -> tuple[Array, Array, bool, int, int]:
    xa = np.asarray(x, dtype=np.float64)
    dim = n if n is not None else (xa.shape[-1] if xa.ndim else 1)
    xb, batched = as_batch_vec(xa, dim, "x")
    N = xb.shape[0]
    Pb = np.broadcast_to(as_cov(np.asarray(P, dtype=np.float64), dim, N, "P"), (N, dim, dim))
    return tc.vec_T(xb), tc.mat_T(Pb), batched, N, dim


def _cov_arg(C: ArrayLike | None, N: int, name: str) -> Array | None:
    """A noise covariance → symmetrised, shared (d, d) or component-major (d, d, N)."""
    if C is None:
        return None
    a = np.asarray(C, dtype=np.float64)
    return tc.sym(tc.mat_T(as_cov(a, a.shape[-1] if a.ndim else 1, N, name)))


def ukf_predict(
    x: ArrayLike,
    P: ArrayLike,
    fx: Model,
    points: SigmaPoints,
    dt: Any,
    Q: ArrayLike | None = None,
    *,
    fx_args: Mapping[str, Any] | None = None,
    x_mean_fn: MeanFn | None = None,
    residual_x: BinaryFn | None = None,
    state_add: BinaryFn | None = None,
    vectorized: bool = True,
    step: int | None = None,
) -> UKFPrediction:
    """UKF time update with additive process noise (Wan & van der Merwe 2000, Alg. 3.1).

    Parameters
    ----------
    x : (n,) or (N, n)
        Posterior mean.
    P : (n, n) or (N, n, n)
        Posterior covariance.
    fx : callable
        ``fx(sigmas: (N, S, n), dt, **fx_args) -> (N, S, n)`` (see the module docstring; with
        ``vectorized=False``: ``fx(x: (n,), dt, **fx_args) -> (n,)``). ``sigmas`` is (N, S, n)
        even for unbatched input (N = 1).
    points : SigmaPoints
        Sigma-point generator of dimension n.
    dt : float or array
        Passed to fx unchanged.
    Q : (n, n) or (N, n, n), optional
        Additive process noise covariance.
    fx_args : mapping, optional
        Keyword arguments for fx (e.g. ``{"u": u}`` with u: (N, k)).
    x_mean_fn, residual_x, state_add :
        Hooks, see the module docstring.
    step : int, optional
        Reported in errors.

    Returns
    -------
    UKFPrediction
        ``x`` (N, n), ``P`` (N, n, n), ``sigmas`` and ``sigmas_f`` (N, S, n), ``repaired`` (N,);
        unbatched input drops N.
    """
    xT, PT, batched, N, _ = _inputs(x, P, points.n)
    mT, Pp, _, sT, fT, rep = predict_core(
        xT, PT, _cov_arg(Q, N, "Q"), fx, points, dt, fx_args or {}, x_mean_fn, residual_x,
        state_add, vectorized, batched, step,
    )
    r = UKFPrediction(mT.T, tc.mat_N(Pp), tc.pts_N(sT), tc.pts_N(fT), rep)
    return _unbatch(r, batched)  # type: ignore[no-any-return]


def ukf_update(
    x: ArrayLike,
    P: ArrayLike,
    z: ArrayLike,
    hx: Model,
    points: SigmaPoints,
    R: ArrayLike | None = None,
    *,
    hx_args: Mapping[str, Any] | None = None,
    z_mean_fn: MeanFn | None = None,
    residual_x: BinaryFn | None = None,
    residual_z: BinaryFn | None = None,
    state_add: BinaryFn | None = None,
    mask: ArrayLike | None = None,
    sigmas: ArrayLike | None = None,
    noise_sigmas: ArrayLike | None = None,
    vectorized: bool = True,
    step: int | None = None,
) -> UKFUpdate:
    """UKF measurement update (Wan & van der Merwe 2000, Alg. 3.1).

    Parameters
    ----------
    x : (n,) or (N, n)
        Prior mean.
    P : (n, n) or (N, n, n)
        Prior covariance.
    z : (m,) or (N, m)
        Measurement. Members with ``mask`` False are not read (may be NaN).
    hx : callable
        ``hx(sigmas: (N, S, n), **hx_args) -> (N, S, m)``; with ``noise_sigmas`` given,
        ``hx(sigmas, noise_sigmas, **hx_args)`` (non-additive measurement noise).
    points : SigmaPoints
        Supplies the weights (and the points, unless ``sigmas`` is given).
    R : (m, m) or (N, m, m), optional
        Additive measurement noise; ignored when ``noise_sigmas`` is given.
    hx_args : mapping, optional
        Keyword arguments for hx.
    z_mean_fn, residual_x, residual_z, state_add :
        Hooks, see the module docstring.
    mask : (N,) bool, optional
        Which members have a measurement; the others keep (x, P) and get y = 0, K = 0,
        nis = 0.
    sigmas : (S, n) or (N, S, n), optional
        Sigma points representing (x, P), e.g. ``sigmas_f`` of :func:`aukf_predict`. By
        default they are drawn from (x, P) (FilterPy ≥ 2.0 behaviour).
    noise_sigmas : (S, dim_v) or (N, S, dim_v), optional
        Measurement-noise part of augmented sigma points (``sigmas_v`` of
        :func:`aukf_predict`).
    step : int, optional
        Reported in errors.

    Returns
    -------
    UKFUpdate
        Posterior and innovation quantities, see :class:`UKFUpdate`.
    """
    n = points.n if sigmas is None else np.shape(sigmas)[-1]
    xT, PT, batched, N, _ = _inputs(x, P, n)
    za = np.asarray(z, dtype=np.float64)
    m = za.shape[-1] if za.ndim else 1
    zT = tc.vec_T(as_batch_z(za, m, N))
    RT = _cov_arg(R, N, "R")

    def _pts(a: ArrayLike | None) -> Array | None:
        if a is None:
            return None
        arr = np.asarray(a, dtype=np.float64)
        return tc.pts_T(arr.reshape(N, -1, arr.shape[-1]))

    sT, vT = _pts(sigmas), _pts(noise_sigmas)
    if RT is None and vT is None:
        raise ValueError("give R (additive measurement noise) or noise_sigmas")
    r = _update_core(
        xT, PT, zT, RT, hx, points, hx_args or {}, z_mean_fn, residual_x, residual_z,
        state_add, as_mask(mask, N), sT, vT, vectorized, batched, step,
    )
    return _unbatch(r.public(), batched)  # type: ignore[no-any-return]


# ----------------------------------------------------------------------------- augmented


def _psd_factor_T(C: Array, N: int) -> Array:
    """Factor A (A Aᵀ = C) of a PSD noise covariance C: (q, q) or (q, q, N) → (q, q, N).

    Cholesky where it succeeds, eigen-based otherwise, so that singular (e.g. zero) noise
    blocks are exact: their points collapse onto the mean instead of being "repaired".
    """
    Cb = tc.sym(C if C.ndim == 3 else C[:, :, None])
    tc.check_finite(Cb, "noise covariance")
    A, ok = tc.chol(Cb)
    bad = ~ok
    if bad.any():
        w, V = np.linalg.eigh(np.ascontiguousarray(Cb[..., bad].transpose(2, 0, 1)))
        tol = 1e-9 * np.maximum(np.abs(w).max(axis=-1, keepdims=True), 1e-300)
        if np.any(w < -tol):
            raise ValueError("noise covariance is not positive semi-definite")
        A[..., bad] = (V * np.sqrt(np.maximum(w, 0.0))[:, None, :]).transpose(1, 2, 0)
    return np.broadcast_to(A, (*A.shape[:2], N))


def _augmented_sigmas_T(
    xT: Array,
    PT: Array,
    noise_covs: Sequence[Array],
    points: SigmaPoints,
    state_add: BinaryFn | None,
    step: int | None,
    sqrt: SqrtFn | None,
    L: Array | None = None,
) -> tuple[Array, BoolArray]:
    """Sigma points (L, S, N) of [x; 0; ...] with covariance blockdiag(P, noise blocks...).

    The factor of a block-diagonal matrix is block diagonal, so each block is factorised
    separately: the state block with the repaired Cholesky (counted), noise blocks exactly.
    """
    n, N = xT.shape
    dim = n + sum(C.shape[0] for C in noise_covs)
    if points.n != dim:
        raise ValueError(f"points must have dimension {dim} (state + noise), got {points.n}")
    c = points.scale
    OT = np.zeros((dim, dim, N))  # OT[i, k]: component i of offset k
    if L is not None and sqrt is None and points.sqrt is None:
        OT[:n, :n] = np.sqrt(c) * L
        rep = np.zeros(N, dtype=bool)
    else:
        sq = sqrt if sqrt is not None else points.sqrt
        if sq is None:
            OT[:n, :n], rep = tc.factor(c * PT, step)
        else:
            U = np.asarray(sq(np.ascontiguousarray((c * PT).transpose(2, 0, 1))), dtype=np.float64)
            OT[:n, :n] = U.transpose(2, 1, 0)
            rep = np.zeros(N, dtype=bool)
    o = n
    for C in noise_covs:
        q = C.shape[0]
        OT[o : o + q, o : o + q] = np.sqrt(c) * _psd_factor_T(C, N)
        o += q
    xa = np.zeros((dim, N))
    xa[:n] = xT
    T = points.assemble_T(xa, OT, None)
    add = state_add if state_add is not None else points._add_hook
    if add is not None and points.symmetric:
        T[:n] = points.assemble_T(xT, OT[:n], add)
    elif add is not None:  # simplex offsets mix all components: add the state part to x
        T[:n] = tc.pts_T(add(xT.T[:, None, :], tc.pts_N(T[:n] - xT[:, None, :])))
    return T, rep


def _aug_predict_core(
    xT: Array,
    PT: Array,
    QT: Array,
    RvT: Array | None,
    fx: Model,
    points: SigmaPoints,
    dt: Any,
    fx_args: Mapping[str, Any],
    x_mean_fn: MeanFn | None,
    residual_x: BinaryFn | None,
    state_add: BinaryFn | None,
    vectorized: bool,
    split: bool,
    step: int | None,
    sqrt: SqrtFn | None = None,
    L: Array | None = None,
) -> tuple[Array, Array, Array, Array, Array | None, BoolArray]:
    """Augmented time update → (x⁻, P⁻, chol(P⁻), state points through fx, v points, rep)."""
    n = xT.shape[0]
    covs = [QT] if RvT is None else [QT, RvT]
    aT, rep = _augmented_sigmas_T(xT, PT, covs, points, state_add, step, sqrt, L)
    q = QT.shape[0]
    sT, wT = aT[:n], aT[n : n + q]
    vT = aT[n + q :] if RvT is not None else None
    fT = _eval(fx, [(sT, True), (dt, False), (wT, True)], fx_args, vectorized, split, n, "fx")
    mT, Pp, _ = _ut_T(fT, points.Wm, points.Wc, None, x_mean_fn, residual_x)
    tc.check_finite(mT, "predicted state", step)
    Pp, Lp, rep2 = tc.chol_repair(Pp, step, symmetric=True)
    return mT, Pp, Lp, fT, vT, rep | rep2


def aukf_predict(
    x: ArrayLike,
    P: ArrayLike,
    Qw: ArrayLike,
    fx: Model,
    points: SigmaPoints,
    dt: Any,
    Rv: ArrayLike | None = None,
    *,
    fx_args: Mapping[str, Any] | None = None,
    x_mean_fn: MeanFn | None = None,
    residual_x: BinaryFn | None = None,
    state_add: BinaryFn | None = None,
    vectorized: bool = True,
    step: int | None = None,
) -> AugmentedUKFPrediction:
    """Augmented-state UKF time update (Wan & van der Merwe 2000, Alg. 3.1, xᵃ = [x; w; v]).

    Sigma points are drawn on the augmented state [x; w] (or [x; w; v]) with covariance
    blockdiag(P, Qw[, Rv]), and noise enters through the model::

        fx(sigmas_x: (N, S, n), dt, sigmas_w: (N, S, q), **fx_args) -> (N, S, n)

    Parameters
    ----------
    x : (n,) or (N, n)
        Posterior mean.
    P : (n, n) or (N, n, n)
        Posterior covariance.
    Qw : (q, q) or (N, q, q)
        Covariance of the process noise w (may be singular).
    fx : callable
        As above (``vectorized=False``: ``fx(x: (n,), dt, w: (q,), **fx_args) -> (n,)``).
    points : SigmaPoints
        Of dimension L = n + q (+ r).
    dt : float or array
        Passed to fx unchanged.
    Rv : (r, r) or (N, r, r), optional
        Covariance of a non-additive measurement noise v; its sigma points are returned for
        :func:`ukf_update` (``noise_sigmas``).
    fx_args, x_mean_fn, residual_x, state_add, vectorized, step :
        As for :func:`ukf_predict`.

    Returns
    -------
    AugmentedUKFPrediction
        ``x`` (N, n), ``P`` (N, n, n), ``sigmas_f`` (N, 2L+1, n) to pass as ``sigmas`` to
        :func:`ukf_update`, ``sigmas_v`` (N, 2L+1, r) or None, ``repaired`` (N,).
    """
    xT, PT, batched, N, _ = _inputs(x, P, None)
    QT = _cov_arg(Qw, N, "Qw")
    assert QT is not None
    mT, Pp, _, fT, vT, rep = _aug_predict_core(
        xT, PT, QT, _cov_arg(Rv, N, "Rv"), fx, points, dt, fx_args or {}, x_mean_fn,
        residual_x, state_add, vectorized, batched, step,
    )
    r = AugmentedUKFPrediction(
        mT.T, tc.mat_N(Pp), tc.pts_N(fT), None if vT is None else tc.pts_N(vT), rep
    )
    return _unbatch(r, batched)  # type: ignore[no-any-return]


# ----------------------------------------------------------------------------- classes


class UnscentedKalmanFilter(FilterBase):
    """Batched UKF with additive noise, FilterPy-compatible names.

    Parameters
    ----------
    dim_x, dim_z : int
        State and measurement dimensions n, m.
    dt : float
        Default time step, passed to fx.
    hx, fx : callable
        Measurement and process models, vectorised by default (module docstring).
    points : SigmaPoints
        :class:`~diffdrive.estimation.sigma_points.MerweScaledSigmaPoints` or
        :class:`~diffdrive.estimation.sigma_points.JulierSigmaPoints` of dimension n.
    sqrt_fn : callable, optional
        Batched square root overriding ``points.sqrt_method`` (rows are offsets).
    x_mean_fn, z_mean_fn, residual_x, residual_z, state_add : callable, optional
        Hooks (see :func:`angle_residual`, :func:`circular_mean`, :func:`angle_add`).
    batch : int, optional
        Number N of independent members; ``None`` for a single unbatched filter.
    vectorized : bool
        Call fx/hx once for all points (default) or once per point, FilterPy-style.

    Attributes
    ----------
    x (N, n), P (N, n, n), Q (n, n) | (N, n, n), R (m, m) | (N, m, m), x_prior, P_prior,
    x_post, P_post, K (N, n, m), y (N, m), S, SI (N, m, m), nis (N,), log_likelihood (N,),
    mahalanobis (N,), measured (N,), repairs (N,), last_repaired (N,), step,
    sigmas_f (N, S, n), sigmas_h (N, S, m), Wm, Wc (S,). Without ``batch`` the leading N is
    dropped. ``sigmas_f`` are the points of the last predict through fx; the additive
    filter's update redraws its points from the prior (FilterPy ≥ 2.0).
    """

    def __init__(
        self,
        dim_x: int,
        dim_z: int,
        dt: Any,
        hx: Model,
        fx: Model,
        points: SigmaPoints,
        sqrt_fn: SqrtFn | None = None,
        x_mean_fn: MeanFn | None = None,
        z_mean_fn: MeanFn | None = None,
        residual_x: BinaryFn | None = None,
        residual_z: BinaryFn | None = None,
        state_add: BinaryFn | None = None,
        batch: int | None = None,
        vectorized: bool = True,
    ) -> None:
        super().__init__(dim_x, dim_z, batch)
        self._check_points(points)
        self.points_fn = points
        self._dt = dt
        self.hx = hx
        self.fx = fx
        self.msqrt = sqrt_fn
        self.x_mean = x_mean_fn
        self.z_mean = z_mean_fn
        self.residual_x = residual_x
        self.residual_z = residual_z
        self.state_add = state_add
        self.vectorized = bool(vectorized)
        self.Wm, self.Wc = points.Wm, points.Wc
        S = points.num_sigmas()
        self._fT = np.zeros((dim_x, S, self.batch))
        self._hT = np.zeros((dim_z, S, self.batch))

    @property
    def dt(self) -> Any:
        """Default time step."""
        return self._dt

    @dt.setter
    def dt(self, value: Any) -> None:
        self._dt = value

    @property
    def sigmas_f(self) -> Any:
        """(N, S, n): sigma points of the last predict through fx."""
        return self._out(tc.pts_N(self._fT))

    @property
    def sigmas_h(self) -> Any:
        """(N, S, m): sigma points of the last update through hx."""
        return self._out(tc.pts_N(self._hT))

    def _check_points(self, points: SigmaPoints) -> None:
        if points.n != self.dim_x:
            raise ValueError(f"points have dimension {points.n}, expected dim_x={self.dim_x}")

    def _fx_args(self, u: ArrayLike | None, fx_args: dict[str, Any]) -> dict[str, Any]:
        if u is None:
            return fx_args
        if self.vectorized or self._batched:
            return {**fx_args, "u": self._u_T(u)}
        return {**fx_args, "u": np.asarray(u, dtype=np.float64)}

    def predict(
        self,
        u: ArrayLike | None = None,
        dt: Any = None,
        fx: Model | None = None,
        Q: ArrayLike | None = None,
        **fx_args: Any,
    ) -> None:
        """Time update: x, P ← prior (also stored in x_prior, P_prior); ``step`` += 1.

        Parameters
        ----------
        u : (k,) or (N, k), optional
            Control input, passed to fx as keyword ``u`` with shape (N, k) (vectorised) or
            (k,) (per point).
        dt : float, optional
            Overrides the default time step.
        fx : callable, optional
            Overrides the process model for this call.
        Q : (n, n) or (N, n, n), optional
            Overrides ``self.Q`` for this call.
        **fx_args :
            Passed to fx.

        Raises
        ------
        CovarianceError
            Non-finite prior; the filter keeps its previous state.
        """
        step = self.step + 1
        QT = self._cov_T(self.Q if Q is None else Q, self._dim_q(), "Q")
        args = self._fx_args(u, fx_args)
        try:
            mT, Pp, Lp, fT, rep = self._predict_impl(
                QT, fx or self.fx, self._dt if dt is None else dt, args, step
            )
        except CovarianceError as exc:
            raise self._wrap_error(exc, step) from None
        self._fT = fT
        self._commit_prior(mT, Pp, Lp)
        self._record(rep)
        self.step = step
        self._after_predict()

    def _after_predict(self) -> None:
        """Hook for subclasses, called after a successful predict."""

    def _predict_impl(
        self, QT: Array, fx: Model, dt: Any, fx_args: dict[str, Any], step: int
    ) -> tuple[Array, Array, Array, Array, BoolArray]:
        mT, Pp, Lp, _, fT, rep = predict_core(
            self.__dict__["_x"], self.__dict__["_P"], QT, fx, self.points_fn, dt, fx_args,
            self.x_mean, self.residual_x, self.state_add, self.vectorized, self._batched,
            step, self.msqrt, self._cached_factor(),
        )
        return mT, Pp, Lp, fT, rep

    def _update_sigmas(self) -> tuple[Array | None, Array | None]:
        """Sigma points (component-major) for the update; None: redraw from the prior."""
        return None, None

    def update(
        self,
        z: ArrayLike | None,
        R: ArrayLike | None = None,
        hx: Model | None = None,
        mask: ArrayLike | None = None,
        **hx_args: Any,
    ) -> None:
        """Measurement update: x, P ← posterior (also stored in x_post, P_post).

        Parameters
        ----------
        z : (m,) or (N, m), or None
            Measurement. ``None``: no measurement this step — the prior becomes the
            posterior, y, K and nis are zeroed (as in FilterPy).
        R : (m, m) or (N, m, m), optional
            Overrides ``self.R`` for this call.
        hx : callable, optional
            Overrides the measurement model for this call.
        mask : (N,) bool, optional
            Members with a measurement; the others keep the prior, get y = 0, K = 0,
            nis = 0 and ``measured`` False (their rows of z are not read and may be NaN).
        **hx_args :
            Passed to hx.

        Raises
        ------
        CovarianceError
            Non-finite posterior / innovation covariance; the filter keeps its prior.
        """
        if z is None:
            self._no_measurement()
            return
        step = self.step
        RT = self._cov_T(self.R if R is None else R, self._dim_r(), "R")
        zb = as_batch_z(z, self.dim_z, self.batch)
        sT, vT = self._update_sigmas()
        try:
            r = _update_core(
                self.__dict__["_x"], self.__dict__["_P"], tc.vec_T(zb),
                None if vT is not None else RT, hx or self.hx, self.points_fn, hx_args,
                self.z_mean, self.residual_x, self.residual_z, self.state_add,
                as_mask(mask, self.batch), sT, vT, self.vectorized, self._batched, step,
                self.msqrt, self._cached_factor(),
            )
        except CovarianceError as exc:
            raise self._wrap_error(exc, step) from None
        self._hT = r.sigmas_h
        self._store_innovation(zb, r.y, r.S, r.SI, r.K, r.nis, r.measured)
        self._commit_post(r.x, r.P, r.L)
        self._record(r.repaired)


class AugmentedUnscentedKalmanFilter(UnscentedKalmanFilter):
    """Augmented-state UKF for non-additive noise (Wan & van der Merwe 2000, Alg. 3.1).

    Sigma points are drawn on xᵃ = [x; w] (or [x; w; v] with ``dim_v > 0``) with covariance
    blockdiag(P, Q[, R]), where w ~ N(0, Q) is process noise of dimension ``dim_w`` entering
    through ``fx(x, dt, w, **fx_args)``. The measurement update re-uses the *propagated*
    points (no redraw), as in the paper. Measurement noise is additive with covariance R
    (dim_z × dim_z) unless ``dim_v > 0``: then ``hx(x, v, **hx_args)`` and R is the
    (dim_v × dim_v) covariance of v.

    Parameters
    ----------
    dim_x, dim_z, dim_w : int
        State, measurement and process-noise dimensions.
    dt, hx, fx :
        As for :class:`UnscentedKalmanFilter`, with the signatures above (vectorised:
        x (N, S, n), w (N, S, dim_w), v (N, S, dim_v)).
    points : SigmaPoints
        Of dimension L = dim_x + dim_w + dim_v (weights for 2L+1 points).
    dim_v : int
        Dimension of a non-additive measurement noise (0: additive R).

    Other parameters and attributes as for :class:`UnscentedKalmanFilter`; ``Q`` is the
    (dim_w × dim_w) covariance of w and may be singular. If ``update`` is called without a
    preceding ``predict`` (or after x or P were assigned), fresh augmented points are drawn
    from (x, P).
    """

    def __init__(
        self,
        dim_x: int,
        dim_z: int,
        dim_w: int,
        dt: Any,
        hx: Model,
        fx: Model,
        points: SigmaPoints,
        dim_v: int = 0,
        sqrt_fn: SqrtFn | None = None,
        x_mean_fn: MeanFn | None = None,
        z_mean_fn: MeanFn | None = None,
        residual_x: BinaryFn | None = None,
        residual_z: BinaryFn | None = None,
        state_add: BinaryFn | None = None,
        batch: int | None = None,
        vectorized: bool = True,
    ) -> None:
        if dim_w < 1 or dim_v < 0:
            raise ValueError("dim_w must be >= 1 and dim_v >= 0")
        self.dim_w = int(dim_w)
        self.dim_v = int(dim_v)
        self._fresh: tuple[Array, Array | None] | None = None
        self._pending: tuple[Array, Array | None] | None = None
        super().__init__(
            dim_x, dim_z, dt, hx, fx, points, sqrt_fn, x_mean_fn, z_mean_fn, residual_x,
            residual_z, state_add, batch, vectorized,
        )
        self.Q = np.eye(self.dim_w)
        self.R = np.eye(self._dim_r())

    def _check_points(self, points: SigmaPoints) -> None:
        L = self.dim_x + self.dim_w + self.dim_v
        if points.n != L:
            raise ValueError(f"points have dimension {points.n}, expected dim_x+dim_w+dim_v={L}")

    def _dim_q(self) -> int:
        return self.dim_w

    def _dim_r(self) -> int:
        return self.dim_v if self.dim_v else self.dim_z

    def _on_set(self, name: str) -> None:
        if name in ("x", "P"):
            self._fresh = None  # the propagated points no longer represent (x, P)

    def _predict_impl(
        self, QT: Array, fx: Model, dt: Any, fx_args: dict[str, Any], step: int
    ) -> tuple[Array, Array, Array, Array, BoolArray]:
        RvT = self._cov_T(self.R, self.dim_v, "R") if self.dim_v else None
        mT, Pp, Lp, fT, vT, rep = _aug_predict_core(
            self.__dict__["_x"], self.__dict__["_P"], QT, RvT, fx, self.points_fn, dt,
            fx_args, self.x_mean, self.residual_x, self.state_add, self.vectorized,
            self._batched, step, self.msqrt, self._cached_factor(),
        )
        self._pending = (fT, vT)
        return mT, Pp, Lp, fT, rep

    def _after_predict(self) -> None:
        # Keep the propagated points (and the v part) for the update: no redraw.
        self._fresh = self._pending

    def _update_sigmas(self) -> tuple[Array | None, Array | None]:
        if self._fresh is not None:
            return self._fresh
        n, q = self.dim_x, self.dim_w
        covs = [self._cov_T(self.Q, q, "Q")]
        if self.dim_v:
            covs.append(self._cov_T(self.R, self.dim_v, "R"))
        aT, _ = _augmented_sigmas_T(
            self.__dict__["_x"], self.__dict__["_P"], covs, self.points_fn, self.state_add,
            self.step, self.msqrt, self._cached_factor(),
        )
        return aT[:n], (aT[n + q :] if self.dim_v else None)

    def update(
        self,
        z: ArrayLike | None,
        R: ArrayLike | None = None,
        hx: Model | None = None,
        mask: ArrayLike | None = None,
        **hx_args: Any,
    ) -> None:
        """Measurement update with the propagated augmented points.

        See :meth:`UnscentedKalmanFilter.update`. With ``dim_v > 0`` the covariance of v
        enters when the points are drawn (in predict), so ``R`` must be None here.
        """
        if z is not None and R is not None and self.dim_v:
            raise ValueError(
                "with dim_v > 0, R enters through the sigma points: set it before predict"
            )
        fresh = self._fresh
        super().update(z, R=R, hx=hx, mask=mask, **hx_args)
        # After a real update the posterior is no longer represented by those points.
        self._fresh = fresh if z is None else None
