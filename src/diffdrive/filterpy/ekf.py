"""FilterPy's ``ExtendedKalmanFilter`` on the batched KF's cores.

FilterPy's EKF predicts linearly with ``self.F`` (or a user's ``predict_x`` override) and
updates with the Jacobian and the measurement function passed to ``update``. The covariance
predict is :func:`diffdrive.estimation.kf.predict_core`, the update
:func:`diffdrive.estimation.kf.correct_core` (Joseph form), called on one member.
"""

from __future__ import annotations

from copy import deepcopy
from typing import Any

import numpy as np
from numpy.typing import NDArray

from diffdrive.estimation.kf import Correction, correct_core, predict_core
from diffdrive.filterpy._common import (
    Likelihood,
    Owns,
    added_cov,
    arg_cov,
    as_tuple,
    flat,
    matrix,
    none_z,
    sym_T,
)
from diffdrive.filterpy.kalman_filter import _bu, _shape_like

__all__ = ["ExtendedKalmanFilter"]

Array = NDArray[np.float64]


class ExtendedKalmanFilter(Owns, Likelihood):
    """FilterPy's ``ExtendedKalmanFilter`` (same constructor, attributes and methods).

    ``predict(u)`` calls ``predict_x(u)`` (x ← F x + B u; override it for a nonlinear
    model, as FilterPy's users do) and P ← F P Fᵀ + Q with ``self.F``, which the caller sets
    to the Jacobian. ``update(z, HJacobian, Hx, R=None, args=(), hx_args=(),
    residual=np.subtract)`` evaluates ``HJacobian(x, *args)`` and ``Hx(x, *hx_args)`` on
    FilterPy's shapes (x as stored, usually (dim_x, 1)). ``repairs`` / ``last_repaired``
    count covariance repairs as in :class:`~diffdrive.filterpy.KalmanFilter`.
    """

    _owned = frozenset({"x", "P", "Q", "R", "F", "B"})

    def __init__(self, dim_x: int, dim_z: int, dim_u: int = 0) -> None:
        self.dim_x, self.dim_z, self.dim_u = dim_x, dim_z, dim_u
        self.x = np.zeros((dim_x, 1))
        self.P = np.eye(dim_x)
        self.B: Any = 0
        self.F = np.eye(dim_x)
        self.R = np.eye(dim_z)
        self.Q = np.eye(dim_x)
        self.y = np.zeros((dim_z, 1))
        self.z: Any = none_z(dim_z)
        self.K = np.zeros(self.x.shape)
        self.S = np.zeros((dim_z, dim_z))
        self.SI = np.zeros((dim_z, dim_z))
        self._I = np.eye(dim_x)
        self.x_prior = self.x.copy()
        self.P_prior = self.P.copy()
        self.x_post = self.x.copy()
        self.P_post = self.P.copy()
        self._updated = False
        self.repairs = 0
        self.last_repaired = False
        self._step = 0

    def _count(self, repaired: bool) -> None:
        self.last_repaired = repaired
        self.repairs += int(repaired)

    def _P_mat(self) -> Array:
        return matrix(self.P, self.dim_x, self.dim_x, "P")

    def _predict_P(self) -> tuple[Array, bool]:
        n = self.dim_x
        x = flat(self.x, n, "x")
        _, Pp, rep = predict_core(
            x[:, None], self._P_mat()[:, :, None], matrix(self.F, n, n, "F"),
            sym_T(added_cov(self.Q, n, "Q")), None, self._step + 1,
        )
        return Pp[:, :, 0], bool(rep[0])

    def _correct(
        self, z: Any, HJacobian: Any, Hx: Any, R: Any, args: Any, hx_args: Any, residual: Any
    ) -> tuple[Correction, Any, Any]:
        n, m = self.dim_x, self.dim_z
        if np.isscalar(z) and m == 1:
            z = np.asarray([z], float)
        H = matrix(HJacobian(self.x, *as_tuple(args)), m, n, "HJacobian(x)")
        y = np.asarray(residual(z, Hx(self.x, *as_tuple(hx_args))), dtype=np.float64)
        Rm = arg_cov(self.R if R is None else R, m, "R")
        r = correct_core(
            flat(self.x, n, "x")[:, None], self._P_mat()[:, :, None],
            flat(y, m, "residual")[:, None], H, sym_T(Rm), None, self._step,
        )
        return r, y, z

    def _commit(self, r: Correction, y: Any, z: Any) -> None:
        self.S = r.S[:, :, 0].copy()
        self.SI = r.SI[:, :, 0].copy()
        self.K = r.K[:, :, 0].copy()
        self.y = y
        self.x = _shape_like(r.x[:, 0], self.x)
        self.P = r.P[:, :, 0]
        self.z = deepcopy(z)
        self.x_post = self.x.copy()
        self.P_post = self.P.copy()
        self._updated = True

    def predict_x(self, u: Any = 0) -> None:
        """x ← F x + B u (override for a nonlinear f(x, u))."""
        n = self.dim_x
        x = matrix(self.F, n, n, "F") @ flat(self.x, n, "x")
        bu = _bu(self.B, u, n)
        if bu is not None:
            x = x + bu[:, 0]
        self.x = _shape_like(x, self.x)

    def predict(self, u: Any = 0) -> None:
        """``predict_x(u)``, then P ← F P Fᵀ + Q with ``self.F`` (the Jacobian), in FilterPy's
        order (a ``predict_x`` override may set ``self.F``)."""
        x_before = np.copy(self.x)
        self.predict_x(u)
        try:
            P, rep = self._predict_P()
        except Exception:
            self.x = x_before  # a failed predict leaves the filter as it was
            raise
        self._step += 1
        self.P = P
        self.x_prior = np.copy(self.x)
        self.P_prior = np.copy(self.P)
        self._count(rep)

    def update(
        self,
        z: Any,
        HJacobian: Any,
        Hx: Any,
        R: Any = None,
        args: Any = (),
        hx_args: Any = (),
        residual: Any = np.subtract,
    ) -> None:
        """Joseph-form update with H = HJacobian(x, *args), y = residual(z, Hx(x, *hx_args))."""
        if z is None:
            self.z = none_z(self.dim_z)
            self.x_post = self.x.copy()
            self.P_post = self.P.copy()
            return
        r, y, z = self._correct(z, HJacobian, Hx, R, args, hx_args, residual)
        self._commit(r, _shape_like(r.y[:, 0], y), z)
        self._count(bool(r.repaired[0]))

    def predict_update(
        self, z: Any, HJacobian: Any, Hx: Any, args: Any = (), hx_args: Any = (), u: Any = 0
    ) -> None:
        """``predict(u)`` then ``update(z, HJacobian, Hx, args=args, hx_args=hx_args)``.

        H is evaluated at the prior, as in separate calls (FilterPy 2.0.0 evaluated it at the
        previous posterior and stored that posterior as ``x_prior``; later releases agree
        with separate calls). ``z=None``: the predict only; the hooks are not called.
        """
        self.predict(u)
        self.update(z, HJacobian, Hx, args=args, hx_args=hx_args)

    def __repr__(self) -> str:
        keys = ("x", "P", "x_prior", "P_prior", "F", "Q", "R", "K", "y", "S", "z", "repairs")
        return "ExtendedKalmanFilter object\n" + "\n".join(
            f"{k} = {getattr(self, k)!r}" for k in keys
        )
