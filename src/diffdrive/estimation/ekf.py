"""Extended Kalman filter, batched over N members, with explicit model hooks.

Unlike FilterPy's ``ExtendedKalmanFilter`` (linear predict, Jacobians as positional
arguments), the models and their Jacobians are passed to each call; all of them receive the
batched state x: (N, n) (N = 1 for an unbatched filter) and the same keyword arguments::

    fx(x, **args) -> (N, n)          F_jacobian(x, **args) -> (N, n, n) or (n, n)
    hx(x, **args) -> (N, m)          H_jacobian(x, **args) -> (N, m, n) or (m, n)

A control ``u`` given to :meth:`ExtendedKalmanFilter.predict` is passed as the keyword ``u``
with shape (N, k). The Jacobians are evaluated at the current estimate (posterior for
predict, prior for update). The update is FilterPy's Joseph form with a residual hook, e.g.
:func:`~diffdrive.estimation.ukf.angle_residual` for a heading measurement. Process noise
entering through the inputs V is obtained as Q = G Q_V Gᵀ with G = ∂f/∂V from
:mod:`diffdrive.estimation.jacobians`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from diffdrive.estimation import _tcore as tc
from diffdrive.estimation._base import FilterBase, Owned, as_batch_z, as_cov, as_mask
from diffdrive.estimation._tcore import CovarianceError
from diffdrive.estimation.kf import (
    Correction,
    KFPrediction,
    KFUpdate,
    _state,
    _unbatch,
    correct_core,
)
from diffdrive.estimation.sigma_points import BinaryFn

__all__ = ["ExtendedKalmanFilter", "ekf_predict", "ekf_update"]

Array = NDArray[np.float64]
Model = Callable[..., Any]


def _jac_T(J: Any, rows: int, cols: int, N: int, name: str) -> Array:
    """A Jacobian (r, c) or (N, r, c) returned by a hook → shared or component-major."""
    a = np.asarray(J, dtype=np.float64)
    if a.shape == (rows, cols) or a.shape == (N, rows, cols):
        return tc.mat_T(a)
    raise ValueError(f"{name} must return ({rows}, {cols}) or ({N}, {rows}, {cols}); got {a.shape}")


def _model_T(f: Any, rows: int, N: int, name: str) -> Array:
    a = np.asarray(f, dtype=np.float64)
    if a.shape != (N, rows):
        raise ValueError(f"{name} must return ({N}, {rows}); got {a.shape}")
    return tc.vec_T(a)


def _predict_core(
    xT: Array,
    PT: Array,
    fx: Model,
    F_jacobian: Model,
    QT: Array | None,
    args: Mapping[str, Any],
    step: int | None,
) -> tuple[Array, Array, Array, NDArray[np.bool_]]:
    """→ (x⁻, P⁻, F, repaired), component-major; F evaluated at the posterior."""
    n, N = xT.shape
    x = xT.T
    F = _jac_T(F_jacobian(x, **args), n, n, N, "F_jacobian")
    xp = _model_T(fx(x, **args), n, N, "fx")
    tc.check_finite(xp, "predicted state", step)
    Pp = tc.mm_t(tc.mm(F, PT), F)
    if QT is not None:
        Pp = Pp + tc.bcast(QT)
    Pp, _, rep = tc.chol_repair(Pp, step)
    return xp, Pp, F, rep


def _update_core(
    xT: Array,
    PT: Array,
    zT: Array,
    hx: Model,
    H_jacobian: Model,
    RT: Array,
    residual_z: BinaryFn | None,
    mask: NDArray[np.bool_] | None,
    args: Mapping[str, Any],
    step: int | None,
) -> tuple[Correction, Array]:
    """Joseph-form update with y = residual_z(z, h(x)), H at the prior → (result, H)."""
    n, N = xT.shape
    m = zT.shape[0]
    x = xT.T
    H = _jac_T(H_jacobian(x, **args), m, n, N, "H_jacobian")
    zpT = _model_T(hx(x, **args), m, N, "hx")
    if mask is not None:
        zT = np.where(mask, zT, zpT)  # absent rows may be NaN: never read them
    yT = zT - zpT if residual_z is None else tc.vec_T(residual_z(zT.T, zpT.T))
    return correct_core(xT, PT, yT, H, RT, mask, step), H


def ekf_predict(
    x: ArrayLike,
    P: ArrayLike,
    fx: Model,
    F_jacobian: Model,
    Q: ArrayLike | None = None,
    fx_args: Mapping[str, Any] | None = None,
    step: int | None = None,
) -> KFPrediction:
    """EKF time update x ← f(x), P ← F P Fᵀ + Q with F = ∂f/∂x at the posterior.

    Parameters
    ----------
    x : (n,) or (N, n)
    P : (n, n) or (N, n, n)
    fx, F_jacobian : callable
        ``fx(x: (N, n), **fx_args) -> (N, n)``, ``F_jacobian(x, **fx_args) -> (N, n, n)``
        or (n, n) (x is passed batched even for unbatched input).
    Q : (n, n) or (N, n, n), optional
    fx_args : mapping, optional
        Keyword arguments of both (e.g. ``u``, ``dt``).
    step : int, optional
        Reported in errors.

    Returns
    -------
    KFPrediction
        ``x`` (N, n), ``P`` (N, n, n), ``repaired`` (N,); unbatched input drops N.
    """
    xT, PT, batched, N, n = _state(x, P)
    QT = None if Q is None else tc.mat_T(as_cov(Q, n, N, "Q"))
    xp, Pp, _, rep = _predict_core(xT, PT, fx, F_jacobian, QT, fx_args or {}, step)
    return _unbatch(KFPrediction(xp.T, tc.mat_N(Pp), rep), batched)  # type: ignore[no-any-return]


def ekf_update(
    x: ArrayLike,
    P: ArrayLike,
    z: ArrayLike,
    hx: Model,
    H_jacobian: Model,
    R: ArrayLike,
    residual_z: BinaryFn | None = None,
    mask: ArrayLike | None = None,
    hx_args: Mapping[str, Any] | None = None,
    step: int | None = None,
) -> KFUpdate:
    """EKF measurement update (Joseph form) with y = residual_z(z, h(x)).

    Parameters
    ----------
    x : (n,) or (N, n)
    P : (n, n) or (N, n, n)
    z : (m,) or (N, m)
        Rows with ``mask`` False are not read.
    hx, H_jacobian : callable
        ``hx(x: (N, n), **hx_args) -> (N, m)``, ``H_jacobian(x, **hx_args) -> (N, m, n)``
        or (m, n).
    R : (m, m) or (N, m, m)
    residual_z : callable, optional
        ``residual_z(a: (..., m), b: (..., m)) -> (..., m)``.
    mask : (N,) bool, optional
        Members with a measurement (others keep (x, P); y = 0, K = 0, nis = 0).
    hx_args : mapping, optional
        Keyword arguments of hx and H_jacobian.
    step : int, optional
        Reported in errors.

    Returns
    -------
    KFUpdate
        See :class:`~diffdrive.estimation.kf.KFUpdate`; unbatched input drops N.
    """
    xT, PT, batched, N, n = _state(x, P)
    Ra = np.asarray(R, dtype=np.float64)
    m = Ra.shape[-1] if Ra.ndim else 1
    zT = tc.vec_T(as_batch_z(z, m, N))
    r, _ = _update_core(
        xT, PT, zT, hx, H_jacobian, tc.mat_T(as_cov(Ra, m, N, "R")), residual_z,
        as_mask(mask, N), hx_args or {}, step,
    )
    return _unbatch(r.public(), batched)  # type: ignore[no-any-return]


class ExtendedKalmanFilter(FilterBase):
    """Batched EKF with explicit model and Jacobian hooks.

    Parameters
    ----------
    dim_x, dim_z : int
        State and measurement dimensions n, m.
    dim_u : int
        Control dimension k (informational; ``u`` is passed to the models as given, broadcast
        to (N, k)).
    batch : int, optional
        Number N of independent members; ``None`` for a single unbatched filter.

    Attributes
    ----------
    As :class:`~diffdrive.estimation.kf.KalmanFilter`; ``F`` and ``H`` hold the Jacobians
    used by the last predict / update; ``residual_z`` is the default residual hook (None:
    plain subtraction).
    """

    F = Owned(doc="Jacobian of the last predict (n, n) or (N, n, n)")
    H = Owned(doc="Jacobian of the last update (m, n) or (N, m, n)")

    def __init__(self, dim_x: int, dim_z: int, dim_u: int = 0, batch: int | None = None) -> None:
        super().__init__(dim_x, dim_z, batch)
        self.dim_u = int(dim_u)
        self.F = np.eye(dim_x)
        self.H = np.zeros((dim_z, dim_x))
        self.residual_z: BinaryFn | None = None

    def predict(
        self,
        fx: Model,
        F_jacobian: Model,
        u: ArrayLike | None = None,
        Q: ArrayLike | None = None,
        **args: Any,
    ) -> None:
        """x ← f(x, u), P ← F P Fᵀ + Q with F = F_jacobian at the posterior; ``step`` += 1.

        Parameters
        ----------
        fx : callable
            ``fx(x: (N, n), [u=(N, k)], **args) -> (N, n)``.
        F_jacobian : callable
            ``F_jacobian(x: (N, n), [u=(N, k)], **args) -> (N, n, n)`` or (n, n).
        u : (k,) or (N, k), optional
            Passed as keyword ``u``, broadcast to (N, k).
        Q : (n, n) or (N, n, n), optional
            Overrides ``self.Q`` for this call.
        **args :
            Passed to both.
        """
        step = self.step + 1
        QT = self._cov_T(self.Q if Q is None else Q, self.dim_x, "Q")
        kw = dict(args)
        if u is not None:
            kw["u"] = self._u_T(u)
        try:
            xp, Pp, F, rep = _predict_core(
                self.__dict__["_x"], self.__dict__["_P"], fx, F_jacobian, QT, kw, step
            )
        except CovarianceError as exc:
            raise self._wrap_error(exc, step) from None
        self.F = self._out(tc.mat_N(F)) if F.ndim == 3 else F
        self._commit_prior(xp, Pp)
        self._record(rep)
        self.step = step

    def update(
        self,
        z: ArrayLike | None,
        hx: Model,
        H_jacobian: Model,
        R: ArrayLike | None = None,
        residual_z: BinaryFn | None = None,
        mask: ArrayLike | None = None,
        **args: Any,
    ) -> None:
        """Joseph-form update with y = residual_z(z, hx(x)) and H = H_jacobian(x).

        Parameters
        ----------
        z : (m,) or (N, m), or None
            ``None``: no measurement — the prior becomes the posterior, y, K, nis zeroed.
        hx : callable
            ``hx(x: (N, n), **args) -> (N, m)``.
        H_jacobian : callable
            ``H_jacobian(x: (N, n), **args) -> (N, m, n)`` or (m, n).
        R : (m, m) or (N, m, m), optional
            Overrides ``self.R``.
        residual_z : callable, optional
            Overrides ``self.residual_z`` (e.g. ``angle_residual([1])``).
        mask : (N,) bool, optional
            Members with a measurement (others keep the prior; y = 0, K = 0, nis = 0).
        **args :
            Passed to hx and H_jacobian.
        """
        if z is None:
            self._no_measurement()
            return
        N, m = self.batch, self.dim_z
        RT = self._cov_T(self.R if R is None else R, m, "R")
        zb = as_batch_z(z, m, N)
        res = self.residual_z if residual_z is None else residual_z
        try:
            r, H = _update_core(
                self.__dict__["_x"], self.__dict__["_P"], tc.vec_T(zb), hx, H_jacobian, RT,
                res, as_mask(mask, N), args, self.step,
            )
        except CovarianceError as exc:
            raise self._wrap_error(exc, self.step) from None
        self.H = self._out(tc.mat_N(H)) if H.ndim == 3 else H
        self._store_innovation(zb, r.y, r.S, r.SI, r.K, r.nis, r.measured)
        self._commit_post(r.x, r.P)
        self._record(r.repaired)
