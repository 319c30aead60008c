r"""Smoothers over a filter's output, batched over N members: RTS, unscented RTS, fixed lag.

Shapes: N members, T steps, state n. Inputs are the *filtered* (posterior) means and
covariances of a run, ``xs: (N, T, n)``, ``Ps: (N, T, n, n)`` (``(T, n)``, ``(T, n, n)`` for a
single run, which gives unbatched output).

**Step convention** (that of FilterPy's ``KalmanFilter.batch_filter`` /
``KalmanFilter.rts_smoother``): entry k of a per-step model (``Fs[k]``, ``Qs[k]``, ``us[k]``,
``dts[k]``) is the one of the predict that *led to* step k, i.e. it maps step k−1 to step k.
Entry 0 is never used. A per-step model is given as one value for every step (``(n, n)``), one
per step shared by the members (``(T, n, n)``) or one per member and step (``(N, T, n, n)``).

RTS (Rauch, Tung & Striebel 1965; Särkkä, *Bayesian Filtering and Smoothing*, 2013, Thm 8.2),
for k = T−2 … 0:

    x⁻ₖ₊₁ = Fₖ₊₁ xₖ + Bₖ₊₁ uₖ₊₁,   P⁻ₖ₊₁ = Fₖ₊₁ Pₖ Fₖ₊₁ᵀ + Qₖ₊₁,
    Gₖ = Pₖ Fₖ₊₁ᵀ (P⁻ₖ₊₁)⁻¹,
    xˢₖ = xₖ + Gₖ (xˢₖ₊₁ − x⁻ₖ₊₁),   Pˢₖ = Pₖ + Gₖ (Pˢₖ₊₁ − P⁻ₖ₊₁) Gₖᵀ.

The prediction is the KF's own (:func:`~diffdrive.estimation.kf.predict_core`). The unscented
RTS smoother (Särkkä, "Unscented Rauch–Tung–Striebel smoother", IEEE TAC 53(3), 2008) replaces
the prediction by the UKF's unscented prediction
(:func:`~diffdrive.estimation.ukf.ukf_predict`'s core) and Pₖ Fᵀ by the cross covariance
Cₖ₊₁ = Σ Wcᵢ (χᵢ − xₖ)(fᵢ − x⁻ₖ₊₁)ᵀ of the same sigma points.

The extended RTS smoother (Särkkä 2013, §9.1) keeps the RTS recursion with the EKF's
prediction: x⁻ₖ₊₁ = f(xₖ, u) and Fₖ = ∂f/∂x at xₖ.

The fixed-lag smoother runs a KF and, after each step k, the RTS recursion over its last
``lag + 1`` steps: the RTS estimate of step j from data up to k uses only the filtered
estimates of steps j … k, so this is the exact fixed-lag estimate E[xₖ₋ₗ | z₀…zₖ].

Covariances that lose positive definiteness (P⁻ before its inverse, Pˢ) are repaired by
eigenvalue clipping and counted per member in ``repairs``; non-finite ones raise
:class:`~diffdrive.estimation.linalg.CovarianceError` naming the step and member.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from diffdrive.estimation import _tcore as tc
from diffdrive.estimation.kf import KalmanFilter, predict_core
from diffdrive.estimation.sigma_points import BinaryFn, SigmaPoints, SqrtFn
from diffdrive.estimation.ukf import MeanFn, _resid_T
from diffdrive.estimation.ukf import predict_core as ukf_predict_core

__all__ = ["FixedLagSmoother", "SmootherResult", "erts_smoother", "rts_smoother",
           "urts_smoother"]

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]
Model = Callable[..., Any]
#: Component-major per-step value: k → shared (p, q), per member (p, q, N), or None.
StepFn = Callable[[int], Array | None]


class SmootherResult(NamedTuple):
    """Result of :func:`rts_smoother` / :func:`urts_smoother` (unbatched input drops N)."""

    x: Array  #: (N, T, n) smoothed means
    P: Array  #: (N, T, n, n) smoothed covariances
    K: Array  #: (N, T, n, n) smoother gains Gₖ (0 at the last step)
    P_pred: Array  #: (N, T, n, n) P⁻ₖ₊₁ predicted from step k (the filtered P at the last)
    repairs: IntArray  #: (N,) covariances repaired per member


# ----------------------------------------------------------------------------- inputs


def _runs(xs: ArrayLike, Ps: ArrayLike) -> tuple[Array, Array, bool]:
    """(N, T, n), (N, T, n, n) or unbatched → component-major (T, n, N), (T, n, n, N)."""
    xa = np.asarray(xs, dtype=np.float64)
    Pa = np.asarray(Ps, dtype=np.float64)
    batched = xa.ndim == 3
    if xa.ndim == 2:
        xa, Pa = xa[None], Pa[None]
    if xa.ndim != 3:
        raise ValueError(f"xs must be (T, n) or (N, T, n), got {np.shape(xs)}")
    N, T, n = xa.shape
    if Pa.shape != (N, T, n, n):
        raise ValueError(f"Ps must be {(N, T, n, n)[0 if batched else 1:]}, got {np.shape(Ps)}")
    return (
        np.ascontiguousarray(xa.transpose(1, 2, 0)),
        np.ascontiguousarray(Pa.transpose(1, 2, 3, 0)),
        batched,
    )


def _per_step(M: ArrayLike | None, N: int, T: int, rows: int, cols: int, name: str) -> StepFn:
    """A per-step model matrix given as (r, c), (T, r, c) or (N, T, r, c) → k ↦ its value."""
    if M is None:
        return lambda k: None
    a = np.asarray(M, dtype=np.float64)
    if a.shape == (rows, cols):
        return lambda k: a
    if a.shape == (T, rows, cols):
        return lambda k: a[k]
    if a.shape == (N, T, rows, cols):
        aT = np.ascontiguousarray(a.transpose(1, 2, 3, 0))
        return lambda k: aT[k]
    raise ValueError(
        f"{name} must be ({rows}, {cols}), ({T}, {rows}, {cols}) or ({N}, {T}, {rows}, {cols});"
        f" got {a.shape}"
    )


def _per_step_cov(Q: ArrayLike, N: int, T: int, n: int, name: str) -> StepFn:
    """As :func:`_per_step` for a covariance (a scalar means Q·I), symmetrised."""
    a = np.asarray(Q, dtype=np.float64)
    if a.ndim == 0:
        a = a * np.eye(n)
    get = _per_step(a, N, T, n, n, name)
    return lambda k: tc.sym(get(k))  # type: ignore[arg-type]


def _per_step_vec(us: ArrayLike | None, N: int, T: int) -> Callable[[int], Array | None]:
    """Controls (T, k) or (N, T, k) → k ↦ (N, k)."""
    if us is None:
        return lambda k: None
    a = np.asarray(us, dtype=np.float64)
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim == 2 and a.shape[0] == T:
        return lambda k: np.broadcast_to(a[k], (N, a.shape[1]))
    if a.ndim == 3 and a.shape[:2] == (N, T):
        return lambda k: a[:, k]
    raise ValueError(f"us must be (T, k) or (N, T, k) with T = {T}, N = {N}; got {a.shape}")


def _result(
    xsT: Array, PsT: Array, KT: Array, PpT: Array, repairs: IntArray, batched: bool
) -> SmootherResult:
    r = SmootherResult(
        np.ascontiguousarray(xsT.transpose(2, 0, 1)),
        np.ascontiguousarray(PsT.transpose(3, 0, 1, 2)),
        np.ascontiguousarray(KT.transpose(3, 0, 1, 2)),
        np.ascontiguousarray(PpT.transpose(3, 0, 1, 2)),
        repairs,
    )
    if batched:
        return r
    return SmootherResult(r.x[0], r.P[0], r.K[0], r.P_pred[0], r.repairs[:1])


# ----------------------------------------------------------------------------- RTS


def _backward(
    xT: Array,
    PT: Array,
    predict: Callable[[int, Array, Array], tuple[Array, Array, Array, BoolArray]],
    residual_x: BinaryFn | None = None,
) -> tuple[Array, Array, Array, Array, IntArray]:
    """The RTS backward pass shared by both smoothers, component-major.

    ``predict(k, x_k, P_k) -> (x⁻ₖ₊₁, P⁻ₖ₊₁, Cₖ₊₁, repaired)`` with the cross covariance
    C = Pₖ Fᵀ (linear) or Σ Wc (χ − x)(f − x⁻)ᵀ (unscented); the gain is G = C (P⁻)⁻¹.
    """
    T, n, N = xT.shape
    xsT, PsT, PpT = xT.copy(), PT.copy(), PT.copy()
    KT = np.zeros((T, n, n, N))
    repairs = np.zeros(N, dtype=np.int64)
    for k in range(T - 2, -1, -1):
        xp, Pp, C, rep = predict(k, xT[k], PT[k])
        _, SI, rep_inv = tc.inv_repair(Pp, k, symmetric=True)
        G = tc.mm(C, SI)
        dx = xsT[k + 1] - xp if residual_x is None else tc.vec_T(residual_x(xsT[k + 1].T, xp.T))
        xsT[k] = xT[k] + tc.mv(G, dx)
        Ps = PT[k] + tc.mm_t(tc.mm(G, PsT[k + 1] - Pp), G)
        PsT[k], _, rep_s = tc.chol_repair(Ps, k)
        PpT[k], KT[k] = Pp, G
        repairs += rep | rep_inv | rep_s
    return xsT, PsT, KT, PpT, repairs


def _rts_T(
    xT: Array, PT: Array, F_at: StepFn, Q_at: StepFn, Bu_at: Callable[[int], Array | None]
) -> tuple[Array, Array, Array, Array, IntArray]:
    def predict(k: int, x: Array, P: Array) -> tuple[Array, Array, Array, BoolArray]:
        F = F_at(k + 1)
        assert F is not None
        xp, Pp, rep = predict_core(x, P, F, Q_at(k + 1), Bu_at(k + 1), k + 1)
        return xp, Pp, tc.mm_t(P, F), rep

    return _backward(xT, PT, predict)


def rts_smoother(
    xs: ArrayLike,
    Ps: ArrayLike,
    Fs: ArrayLike,
    Qs: ArrayLike,
    Bs: ArrayLike | None = None,
    us: ArrayLike | None = None,
) -> SmootherResult:
    """Rauch–Tung–Striebel smoother of a linear KF's output, batched over N runs.

    Parameters
    ----------
    xs : (N, T, n) or (T, n)
        Filtered means (e.g. ``x_post`` after each update).
    Ps : (N, T, n, n) or (T, n, n)
        Filtered covariances.
    Fs : (n, n), (T, n, n) or (N, T, n, n)
        Transitions; ``Fs[k]`` maps step k−1 to k (``Fs[0]`` is not used).
    Qs : scalar, (n, n), (T, n, n) or (N, T, n, n)
        Process noise of the same predicts (a scalar means Qs·I).
    Bs : (n, k), (T, n, k) or (N, T, n, k), optional
        Control matrices, with ``us``.
    us : (T, k) or (N, T, k), optional
        Controls of the predicts (``us[k]`` led to step k).

    Returns
    -------
    SmootherResult
        ``x`` (N, T, n), ``P`` (N, T, n, n), ``K`` gains (N, T, n, n), ``P_pred``
        (N, T, n, n), ``repairs`` (N,); unbatched input drops N.

    Raises
    ------
    CovarianceError
        A non-finite mean or covariance.
    """
    xT, PT, batched = _runs(xs, Ps)
    T, n, N = xT.shape
    F_at = _per_step(Fs, N, T, n, n, "Fs")
    Q_at = _per_step_cov(Qs, N, T, n, "Qs")
    Bu_at: Callable[[int], Array | None] = lambda k: None  # noqa: E731
    if Bs is not None and us is not None:
        u_at = _per_step_vec(us, N, T)
        u0 = u_at(0)
        assert u0 is not None
        k_u = u0.shape[1]
        B_at = _per_step(Bs, N, T, n, k_u, "Bs")

        def Bu_at(k: int) -> Array | None:
            B, u = B_at(k), u_at(k)
            assert B is not None and u is not None
            return tc.mv(B, tc.vec_T(u))

    return _result(*_rts_T(xT, PT, F_at, Q_at, Bu_at), batched)


def urts_smoother(
    xs: ArrayLike,
    Ps: ArrayLike,
    fx: Model,
    points: SigmaPoints,
    dts: Any,
    Qs: ArrayLike,
    us: ArrayLike | None = None,
    *,
    fx_args: Mapping[str, Any] | None = None,
    x_mean_fn: MeanFn | None = None,
    residual_x: BinaryFn | None = None,
    state_add: BinaryFn | None = None,
    sqrt_fn: SqrtFn | None = None,
    vectorized: bool = True,
) -> SmootherResult:
    """Unscented RTS smoother (Särkkä 2008) of a UKF's output, batched over N runs.

    The models and hooks are those of the filter
    (:class:`~diffdrive.estimation.ukf.UnscentedKalmanFilter`): ``fx(sigmas: (N, S, n), dt,
    **fx_args) -> (N, S, n)`` vectorised (``vectorized=False``: ``fx(x: (n,), dt, ...)`` per
    point), the same sigma-point object.

    Parameters
    ----------
    xs : (N, T, n) or (T, n)
        Filtered means.
    Ps : (N, T, n, n) or (T, n, n)
        Filtered covariances.
    fx : callable
        Process model.
    points : SigmaPoints
        Sigma points of dimension n (Merwe, Julier, Simplex).
    dts : float or (T,)
        Time steps; ``dts[k]`` is the step from k−1 to k.
    Qs : scalar, (n, n), (T, n, n) or (N, T, n, n)
        Additive process noise of those predicts.
    us : (T, k) or (N, T, k), optional
        Controls, passed to fx as keyword ``u`` of shape (N, k) (``us[k]`` led to step k).
    fx_args : mapping, optional
        Further keyword arguments of fx, the same at every step.
    x_mean_fn, residual_x, state_add : callable, optional
        The filter's hooks (e.g. :func:`~diffdrive.estimation.angles.circular_mean`,
        :func:`~diffdrive.estimation.angles.angle_residual`); ``residual_x`` also forms
        xˢₖ₊₁ − x⁻ₖ₊₁.
    sqrt_fn : callable, optional
        Overrides ``points.sqrt_method``.
    vectorized : bool
        As for the filter.

    Returns
    -------
    SmootherResult
        As :func:`rts_smoother`.
    """
    xT, PT, batched = _runs(xs, Ps)
    T, n, N = xT.shape
    if points.n != n:
        raise ValueError(f"points have dimension {points.n}, the state {n}")
    Q_at = _per_step_cov(Qs, N, T, n, "Qs")
    dt_arr = np.asarray(dts, dtype=np.float64)
    if dt_arr.ndim == 0:
        dt_at: Callable[[int], Any] = lambda k: dts  # noqa: E731
    elif dt_arr.shape == (T,):
        dt_at = lambda k: float(dt_arr[k])  # noqa: E731
    else:
        raise ValueError(f"dts must be a scalar or ({T},), got {dt_arr.shape}")
    u_at = _per_step_vec(us, N, T)
    base = dict(fx_args or {})

    def predict(k: int, x: Array, P: Array) -> tuple[Array, Array, Array, BoolArray]:
        args = base
        u = u_at(k + 1)
        if u is not None:
            args = {**base, "u": u if (vectorized or batched) else u[0]}
        xp, Pp, _, sT, fT, rep = ukf_predict_core(
            x, P, Q_at(k + 1), fx, points, dt_at(k + 1), args, x_mean_fn, residual_x,
            state_add, vectorized, batched, k + 1, sqrt_fn,
        )
        C = tc.wouter(_resid_T(sT, x, residual_x), points.Wc, _resid_T(fT, xp, residual_x))
        return xp, Pp, C, rep

    return _result(*_backward(xT, PT, predict, residual_x), batched)


def erts_smoother(
    xs: ArrayLike,
    Ps: ArrayLike,
    fx: Model,
    F_jac: Model,
    Qs: ArrayLike,
    us: ArrayLike | None = None,
    *,
    residual_x: BinaryFn | None = None,
) -> SmootherResult:
    """Extended RTS smoother of an EKF's output, batched over N runs (Särkkä 2013, Alg. 9.1):
    the RTS recursion with the EKF's own prediction, x⁻ₖ₊₁ = f(xₖ, uₖ₊₁) and
    P⁻ₖ₊₁ = Fₖ Pₖ Fₖᵀ + Qₖ₊₁, Fₖ = ∂f/∂x at the filtered mean xₖ, and the gain
    Gₖ = Pₖ Fₖᵀ (P⁻ₖ₊₁)⁻¹.

    Parameters
    ----------
    xs, Ps : (N, T, n), (N, T, n, n) or (T, n), (T, n, n)
        Filtered means and covariances.
    fx : callable
        ``fx(x: (N, n), u: (N, k)) -> (N, n)``, the EKF's process model (the
        :func:`~diffdrive.estimation.ekf.ekf_predict` form, with the control as keyword ``u``).
    F_jac : callable
        ``F_jac(x: (N, n), u: (N, k)) -> (N, n, n)``, its Jacobian in x.
    Qs : scalar, (n, n), (T, n, n) or (N, T, n, n)
        Process noise of the predicts (``Qs[k]`` led to step k).
    us : (T, k) or (N, T, k), optional
        Controls (``us[k]`` led to step k); without them fx and F_jac get ``u=None``.
    residual_x : callable, optional
        The filter's state residual (e.g. :func:`~diffdrive.estimation.angles.angle_residual`).

    Returns
    -------
    SmootherResult
        As :func:`rts_smoother`.
    """
    xT, PT, batched = _runs(xs, Ps)
    T, n, N = xT.shape
    Q_at = _per_step_cov(Qs, N, T, n, "Qs")
    u_at = _per_step_vec(us, N, T)

    def predict(k: int, x: Array, P: Array) -> tuple[Array, Array, Array, BoolArray]:
        u = u_at(k + 1)
        rows = np.ascontiguousarray(x.T)  # (N, n)
        F = np.ascontiguousarray(np.asarray(F_jac(rows, u=u), dtype=np.float64)
                                 .reshape(N, n, n).transpose(1, 2, 0))
        xp = tc.vec_T(np.asarray(fx(rows, u=u), dtype=np.float64).reshape(N, n))
        tc.check_finite(xp, "predicted state", k + 1)
        _, Pp, rep = predict_core(x, P, F, Q_at(k + 1), None, k + 1)
        return xp, Pp, tc.mm_t(P, F), rep

    return _result(*_backward(xT, PT, predict, residual_x), batched)


# ----------------------------------------------------------------------------- fixed lag


class FixedLagSmoother(KalmanFilter):
    """A batched linear KF that also gives the fixed-lag estimates E[xₖ₋ₗ | z₀…zₖ].

    After each :meth:`smooth` (predict, then update) at step k, the RTS recursion is run over
    the last ``min(k, lag) + 1`` steps (see the module docstring): ``x_smooth[:, j]`` is the
    estimate of step k − W + 1 + j from all data up to k, and ``x_lag`` = ``x_smooth[:, 0]``
    that of step max(k − lag, 0). Cost per step: O(lag) small matrix products per member.

    Parameters
    ----------
    dim_x, dim_z, dim_u, batch :
        As for :class:`~diffdrive.estimation.kf.KalmanFilter` (whose attributes and methods it
        has: x, P are the filtered estimates).
    lag : int
        L >= 0 (0 gives the filter itself).

    Attributes
    ----------
    x_smooth : (N, W, n)
        Smoothed means of the window of the last W = min(k, L) + 1 steps (oldest first).
    P_smooth : (N, W, n, n)
        Their covariances.
    x_lag, P_lag : (N, n), (N, n, n)
        The oldest of the window: the lag-L estimate once k >= L.
    smooth_repairs : (N,) int
        Covariances repaired by the backward passes.
    """

    def __init__(
        self, dim_x: int, dim_z: int, lag: int, dim_u: int = 0, batch: int | None = None
    ) -> None:
        super().__init__(dim_x, dim_z, dim_u, batch)
        if lag < 0:
            raise ValueError("lag must be >= 0")
        self.lag = int(lag)
        self._win: list[tuple[Array, Array, Array, Array, Array | None]] = []
        self._xs: Array = np.zeros((1, dim_x, self.batch))
        self._Ps: Array = np.zeros((1, dim_x, dim_x, self.batch))
        self._smooth_repairs = np.zeros(self.batch, dtype=np.int64)

    def smooth(
        self,
        z: ArrayLike | None,
        u: ArrayLike | None = None,
        mask: ArrayLike | None = None,
        R: ArrayLike | None = None,
        H: ArrayLike | None = None,
        F: ArrayLike | None = None,
        Q: ArrayLike | None = None,
        B: ArrayLike | None = None,
    ) -> None:
        """One step: predict (u, B, F, Q), update (z, R, H, mask), then the window's RTS pass.

        Parameters as for :meth:`~diffdrive.estimation.kf.KalmanFilter.predict` and
        :meth:`~diffdrive.estimation.kf.KalmanFilter.update`; ``z=None`` or ``mask`` False
        for steps without a measurement.
        """
        n = self.dim_x
        FT = np.array(self._mat_T(self.F if F is None else F, n, n, "F"))  # not a view of F
        QT = self._cov_T(self.Q if Q is None else Q, n, "Q")
        Bm = self.B if B is None else B
        BuT = None
        if Bm is not None and u is not None:
            ub = self._u_T(u)
            BuT = tc.mv(self._mat_T(Bm, n, ub.shape[1], "B"), tc.vec_T(ub))
        self.predict(u=u, B=B, F=F, Q=Q)
        self.update(z, R=R, H=H, mask=mask)
        d = self.__dict__
        self._win.append((d["_x"].copy(), d["_P"].copy(), FT, QT, BuT))
        del self._win[: max(0, len(self._win) - (self.lag + 1))]
        xT = np.stack([w[0] for w in self._win])
        PT = np.stack([w[1] for w in self._win])
        win = self._win
        xsT, PsT, _, _, rep = _rts_T(
            xT, PT, lambda k: win[k][2], lambda k: win[k][3], lambda k: win[k][4]
        )
        self._xs, self._Ps = xsT, PsT
        self._smooth_repairs += rep

    def smooth_batch(
        self, zs: ArrayLike, us: ArrayLike | None = None, masks: ArrayLike | None = None
    ) -> tuple[Array, Array]:
        """Run :meth:`smooth` over a sequence; the filter advances by T steps.

        Parameters
        ----------
        zs : (T, m) or (T, N, m)
            Measurements (rows with ``masks`` False are not read).
        us : (T, k) or (T, N, k), optional
        masks : (T,) or (T, N) bool, optional

        Returns
        -------
        x_lagged : (N, T, n)
            Entry j: the estimate of step j from the data up to step min(j + L, T − 1) (the
            last L entries are smoothed by the remaining data only).
        x_filtered : (N, T, n)
            The filter's estimates.
        """
        za = np.asarray(zs, dtype=np.float64)
        T = za.shape[0]
        N, n = self.batch, self.dim_x
        lagged = np.zeros((T, n, N))
        filt = np.zeros((T, n, N))
        for k in range(T):
            self.smooth(
                za[k],
                None if us is None else np.asarray(us)[k],
                None if masks is None else np.asarray(masks)[k],
            )
            filt[k] = self.__dict__["_x"]
            W = self._xs.shape[0]
            lagged[k - W + 1 : k + 1] = self._xs  # the window's newest smoothing of each step
        x_l = np.ascontiguousarray(lagged.transpose(2, 0, 1))
        x_f = np.ascontiguousarray(filt.transpose(2, 0, 1))
        return (x_l, x_f) if self._batched else (x_l[0], x_f[0])

    @property
    def x_smooth(self) -> Any:
        """(N, W, n) smoothed means of the window, oldest first."""
        return self._out(self._xs.transpose(2, 0, 1))

    @property
    def P_smooth(self) -> Any:
        """(N, W, n, n) smoothed covariances of the window."""
        return self._out(self._Ps.transpose(3, 0, 1, 2))

    @property
    def x_lag(self) -> Any:
        """(N, n): smoothed mean of step max(k − lag, 0)."""
        return self._out(self._xs[0].T)

    @property
    def P_lag(self) -> Any:
        """(N, n, n): its covariance."""
        return self._out(self._Ps[0].transpose(2, 0, 1))

    @property
    def smooth_repairs(self) -> Any:
        """(N,) covariances repaired by the backward passes."""
        return self._out(self._smooth_repairs)
