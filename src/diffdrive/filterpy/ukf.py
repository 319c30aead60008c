"""FilterPy's ``UnscentedKalmanFilter``, sigma points and unscented transform, on the batched
UKF's cores.

The predict is :func:`diffdrive.estimation.ukf.ukf_predict`'s core, the update
:func:`diffdrive.estimation.ukf.ukf_update`'s, the smoother
:func:`diffdrive.estimation.smoothers.urts_smoother`, each on one member with per-point
models (``vectorized=False``). FilterPy-style hooks, written for single vectors (residuals,
``state_add``, the points' ``subtract``) or for one (S, n) set of points (means), are adapted
by :mod:`diffdrive.filterpy._common` and called exactly where FilterPy calls them.
"""

from __future__ import annotations

from copy import deepcopy
from typing import Any

import numpy as np
from numpy.typing import NDArray

from diffdrive.estimation import _tcore as tc
from diffdrive.estimation import sigma_points as sp
from diffdrive.estimation.smoothers import urts_smoother
from diffdrive.estimation.ukf import _eval, _resid_T, _sigmas_T, _update_core, _ut_T, predict_core
from diffdrive.filterpy._common import (
    Hook,
    Likelihood,
    Owns,
    added_cov,
    arg_cov,
    flat,
    is_scalar,
    none_z,
    per_member_mean,
    per_member_sqrt,
    pointwise,
    seq,
    sym_T,
)

__all__ = [
    "JulierSigmaPoints",
    "MerweScaledSigmaPoints",
    "SimplexSigmaPoints",
    "UnscentedKalmanFilter",
    "unscented_transform",
]

Array = NDArray[np.float64]


# ----------------------------------------------------------------------------- sigma points


class _FilterPyPoints(sp.SigmaPoints):
    """FilterPy's ``sigma_points(x, P)``: x a scalar, list, (n,) or (n, 1); P a scalar (P·I)."""

    def sigma_points(self, x: Any, P: Any) -> Array:
        """(num_sigmas, n) sigma points of N(x, P)."""
        n = self.n
        if np.size(x) != n:
            raise ValueError(f"expected size(x) {n}, but size is {np.size(x)}")
        xa = np.asarray(x, dtype=np.float64).reshape(1, n)
        Pa = np.eye(n) * float(P) if is_scalar(P) else np.atleast_2d(np.asarray(P, float))
        return self.generate(xa, Pa)[0][0]


class MerweScaledSigmaPoints(_FilterPyPoints, sp.MerweScaledSigmaPoints):
    """FilterPy's ``MerweScaledSigmaPoints(n, alpha, beta, kappa, sqrt_method, subtract)``.

    ``sqrt_method(P: (n, n)) -> U`` (rows are the offsets, scipy's upper Cholesky by
    default) and ``subtract(x, y)`` on single vectors, as in FilterPy.
    """

    def __init__(
        self,
        n: int,
        alpha: float,
        beta: float,
        kappa: float = 0.0,
        sqrt_method: Hook | None = None,
        subtract: Hook | None = None,
    ) -> None:
        sp.MerweScaledSigmaPoints.__init__(
            self, n, alpha, beta, kappa, per_member_sqrt(sqrt_method),
            pointwise(subtract, np.subtract),
        )


class JulierSigmaPoints(_FilterPyPoints, sp.JulierSigmaPoints):
    """FilterPy's ``JulierSigmaPoints(n, kappa=0., sqrt_method=None, subtract=None)``."""

    def __init__(
        self,
        n: int,
        kappa: float = 0.0,
        sqrt_method: Hook | None = None,
        subtract: Hook | None = None,
    ) -> None:
        sp.JulierSigmaPoints.__init__(
            self, n, kappa, per_member_sqrt(sqrt_method), pointwise(subtract, np.subtract)
        )


class SimplexSigmaPoints(_FilterPyPoints, sp.SimplexSigmaPoints):
    """FilterPy's ``SimplexSigmaPoints(n, alpha=1, sqrt_method=None, subtract=None)``."""

    def __init__(
        self,
        n: int,
        alpha: float = 1.0,
        sqrt_method: Hook | None = None,
        subtract: Hook | None = None,
    ) -> None:
        sp.SimplexSigmaPoints.__init__(
            self, n, alpha, per_member_sqrt(sqrt_method), pointwise(subtract, np.subtract)
        )


def unscented_transform(
    sigmas: Any,
    Wm: Any,
    Wc: Any,
    noise_cov: Any = None,
    mean_fn: Hook | None = None,
    residual_fn: Hook | None = None,
) -> tuple[Array, Array]:
    """FilterPy's unscented transform of (S, n) points → (mean (n,), covariance (n, n)).

    ``mean_fn(sigmas: (S, n), Wm)``, ``residual_fn(a: (n,), b: (n,))`` as in FilterPy; a
    scalar ``noise_cov`` is added to every entry.
    """
    s = np.atleast_2d(np.asarray(sigmas, dtype=np.float64))
    n = s.shape[1]
    noise = None if noise_cov is None else added_cov(noise_cov, n, "noise_cov")
    mT, cov, _ = _ut_T(
        tc.pts_T(s[None]), np.asarray(Wm, dtype=np.float64), np.asarray(Wc, dtype=np.float64),
        noise, per_member_mean(mean_fn), pointwise(residual_fn, np.subtract),
    )
    return mT[:, 0].copy(), cov[:, :, 0].copy()


def _no_ut(UT: Any) -> None:
    if UT is not None and UT is not unscented_transform:
        raise NotImplementedError(
            "a custom UT is not supported: the transform is the batched filter's; use "
            "x_mean_fn / z_mean_fn / residual_x / residual_z to change it (docs/api.md)"
        )


# ----------------------------------------------------------------------------- filter


class UnscentedKalmanFilter(Owns, Likelihood):
    """FilterPy's ``UnscentedKalmanFilter`` (same constructor, attributes and methods).

    Models are called per sigma point, FilterPy-style: ``fx(x: (n,), dt, **fx_args)``,
    ``hx(x: (n,), **hx_args)``. Hooks have FilterPy's signatures. As FilterPy (2.0), the
    update uses ``sigmas_f``, the points redrawn from the prior at the end of ``predict``.
    ``repairs`` / ``last_repaired`` count covariance repairs.
    """

    _owned = frozenset({"x", "P", "Q", "R"})

    def __init__(
        self,
        dim_x: int,
        dim_z: int,
        dt: Any,
        hx: Hook,
        fx: Hook,
        points: sp.SigmaPoints,
        sqrt_fn: Hook | None = None,
        x_mean_fn: Hook | None = None,
        z_mean_fn: Hook | None = None,
        residual_x: Hook | None = None,
        residual_z: Hook | None = None,
        state_add: Hook | None = None,
    ) -> None:
        if not isinstance(points, sp.SigmaPoints):
            raise TypeError(
                "points must be diffdrive.filterpy's MerweScaledSigmaPoints, JulierSigmaPoints "
                f"or SimplexSigmaPoints, got {type(points).__name__}"
            )
        if points.n != dim_x:
            raise ValueError(f"points have dimension {points.n}, dim_x is {dim_x}")
        self.x = np.zeros(dim_x)
        self.P = np.eye(dim_x)
        self.x_prior = np.copy(self.x)
        self.P_prior = np.copy(self.P)
        self.Q = np.eye(dim_x)
        self.R = np.eye(dim_z)
        self._dim_x, self._dim_z = dim_x, dim_z
        self.points_fn = points
        self._dt = dt
        self._num_sigmas = points.num_sigmas()
        self.hx, self.fx = hx, fx
        self.x_mean, self.z_mean = x_mean_fn, z_mean_fn
        self.msqrt = sqrt_fn  # as in FilterPy 2.0, the points' sqrt_method draws the points
        self.Wm, self.Wc = points.Wm, points.Wc
        self.residual_x = np.subtract if residual_x is None else residual_x
        self.residual_z = np.subtract if residual_z is None else residual_z
        self.state_add = np.add if state_add is None else state_add
        self.sigmas_f = np.zeros((self._num_sigmas, dim_x))
        self.sigmas_h = np.zeros((self._num_sigmas, dim_z))
        self.K = np.zeros((dim_x, dim_z))
        self.y = np.zeros(dim_z)
        self.z: Any = none_z(dim_z)
        self.S = np.zeros((dim_z, dim_z))
        self.SI = np.zeros((dim_z, dim_z))
        self.inv = np.linalg.inv  # kept for FilterPy code that sets it; see docs/api.md
        self.x_post = self.x.copy()
        self.P_post = self.P.copy()
        self._updated = False
        self.repairs = 0
        self.last_repaired = False
        self._step = 0

    # -- internals --------------------------------------------------------------------------
    def _state_T(self) -> tuple[Array, Array]:
        n = self._dim_x
        P = np.eye(n) * float(self.P) if is_scalar(self.P) else np.asarray(self.P, float)
        return flat(self.x, n, "x")[:, None], np.ascontiguousarray(P.reshape(n, n)[:, :, None])

    def _rx(self) -> Hook | None:
        return pointwise(self.residual_x, np.subtract)

    def _count(self, repaired: bool) -> None:
        self.last_repaired = repaired
        self.repairs += int(repaired)

    # -- FilterPy's API ---------------------------------------------------------------------
    def predict(
        self, dt: Any = None, UT: Any = None, fx: Hook | None = None, **fx_args: Any
    ) -> None:
        """Unscented time update with additive ``Q``; ``sigmas_f`` ← points of the prior."""
        _no_ut(UT)
        n = self._dim_x
        xT, PT = self._state_T()
        step = self._step + 1
        mT, Pp, Lp, _, _, rep = predict_core(
            xT, PT, sym_T(added_cov(self.Q, n, "Q")), self.fx if fx is None else fx,
            self.points_fn, self._dt if dt is None else dt, fx_args,
            per_member_mean(self.x_mean), self._rx(), None, False, False, step,
        )
        sT, _, _ = _sigmas_T(mT, Pp, self.points_fn, None, step, None, Lp)  # FilterPy 2.0
        self._step = step
        self.x = mT[:, 0]
        self.P = Pp[:, :, 0]
        self.sigmas_f = tc.pts_N(sT)[0].copy()
        self.x_prior = np.copy(self.x)
        self.P_prior = np.copy(self.P)
        self._count(bool(rep[0]))

    def update(
        self, z: Any, R: Any = None, UT: Any = None, hx: Hook | None = None, **hx_args: Any
    ) -> None:
        """Unscented measurement update with the points ``sigmas_f``; ``z=None``: none."""
        if z is None:
            self.z = none_z(self._dim_z)
            self.x_post = self.x.copy()
            self.P_post = self.P.copy()
            return
        _no_ut(UT)
        m = self._dim_z
        Rm = added_cov(self.R, m, "R") if R is None else arg_cov(R, m, "R")
        xT, PT = self._state_T()
        r = _update_core(
            xT, PT, flat(z, m, "z")[:, None], sym_T(Rm), self.hx if hx is None else hx,
            self.points_fn, hx_args, per_member_mean(self.z_mean), self._rx(),
            pointwise(self.residual_z, np.subtract), pointwise(self.state_add, np.add), None,
            tc.pts_T(np.asarray(self.sigmas_f, dtype=np.float64)[None]), None, False, False,
            self._step,
        )
        self.sigmas_h = tc.pts_N(r.sigmas_h)[0].copy()
        self.S = r.S[:, :, 0].copy()
        self.SI = r.SI[:, :, 0].copy()
        self.K = r.K[:, :, 0].copy()
        self.y = r.y[:, 0].copy()
        self.x = r.x[:, 0]
        self.P = r.P[:, :, 0]
        self.z = deepcopy(z)
        self.x_post = self.x.copy()
        self.P_post = self.P.copy()
        self._updated = True
        self._count(bool(r.repaired[0]))

    def cross_variance(self, x: Any, z: Any, sigmas_f: Any, sigmas_h: Any) -> Array:
        """Σ Wcᵢ residual_x(σfᵢ, x) residual_z(σhᵢ, z)ᵀ → (n, m)."""
        fT = tc.pts_T(np.asarray(sigmas_f, dtype=np.float64)[None])
        hT = tc.pts_T(np.asarray(sigmas_h, dtype=np.float64)[None])
        dx = _resid_T(fT, np.asarray(x, dtype=np.float64).reshape(-1, 1), self._rx())
        dz = _resid_T(hT, np.asarray(z, dtype=np.float64).reshape(-1, 1),
                      pointwise(self.residual_z, np.subtract))
        return np.asarray(tc.wouter(dx, np.asarray(self.Wc), dz)[:, :, 0])

    def compute_process_sigmas(self, dt: Any, fx: Hook | None = None, **fx_args: Any) -> None:
        """``sigmas_f`` ← fx of the sigma points of (x, P) (for several updates per predict)."""
        xT, PT = self._state_T()
        sT, _, _ = _sigmas_T(xT, PT, self.points_fn, None, self._step, None, None)
        fT = _eval(self.fx if fx is None else fx, [(sT, True), (dt, False)], fx_args, False,
                   False, self._dim_x, "fx")
        self.sigmas_f = tc.pts_N(fT)[0].copy()

    def batch_filter(
        self, zs: Any, Rs: Any = None, dts: Any = None, UT: Any = None, saver: Any = None
    ) -> tuple[Array, Array]:
        """Predict and update over a sequence (``None``: no measurement) → (means, covs)."""
        try:
            z0 = next((z for z in zs if z is not None), None)  # the first measurement
        except TypeError:
            raise TypeError("zs must be list-like") from None
        if z0 is None:
            pass
        elif self._dim_z == 1:
            if not (is_scalar(z0) or (np.ndim(z0) == 1 and len(z0) == 1)):
                raise TypeError("zs must be a list of scalars or 1D, 1 element arrays")
        elif len(z0) != self._dim_z:
            raise TypeError(f"each element in zs must be a 1D array of length {self._dim_z}")
        T = len(zs)
        Rs = [self.R] * T if Rs is None else seq(Rs, T)
        dts = [self._dt] * T if dts is None else seq(dts, T)
        shape = (T, self._dim_x) if np.ndim(self.x) == 1 else (T, self._dim_x, 1)
        means = np.zeros(shape)
        covs = np.zeros((T, self._dim_x, self._dim_x))
        for i, (z, r, dt) in enumerate(zip(zs, Rs, dts, strict=True)):
            self.predict(dt=dt, UT=UT)
            self.update(z, r, UT=UT)
            means[i], covs[i] = np.reshape(self.x, shape[1:]), self.P
            if saver is not None:
                saver.save()
        return means, covs

    def rts_smoother(
        self, Xs: Any, Ps: Any, Qs: Any = None, dts: Any = None, UT: Any = None
    ) -> tuple[Array, Array, Array]:
        """Unscented RTS smoother (Särkkä 2008) of ``batch_filter``'s output → (xs, Ps, Ks).

        ``dts[k]`` is the step from k to k+1, as in FilterPy. ``Qs`` (per step, or None for
        ``self.Q``) is used; FilterPy ignores it and always uses ``self.Q``.
        """
        _no_ut(UT)
        Xa = np.asarray(Xs, dtype=np.float64)
        if len(Xa) != len(Ps):
            raise ValueError("Xs and Ps must have the same length")
        T, n = Xa.shape[0], self._dim_x
        dt_list = [self._dt] * T if dts is None else ([dts] * T if is_scalar(dts) else seq(dts, T))
        # the batched smoother's entry k is the step from k−1 to k: shift by one
        dt_b = np.array([dt_list[0], *dt_list[:-1]], dtype=np.float64)
        if Qs is None:
            Q_b = added_cov(self.Q, n, "Q")
        else:
            Qk = np.stack([added_cov(q, n, "Q") for q in seq(Qs, T)])
            Q_b = np.concatenate([Qk[:1], Qk[:-1]])
        r = urts_smoother(
            Xa.reshape(T, n), Ps, self.fx, self.points_fn, dt_b, Q_b,
            x_mean_fn=per_member_mean(self.x_mean), residual_x=self._rx(), vectorized=False,
        )
        return r.x.reshape(Xa.shape), r.P, r.K

    def __repr__(self) -> str:
        keys = ("x", "P", "x_prior", "P_prior", "Q", "R", "S", "K", "y", "log_likelihood",
                "sigmas_f", "sigmas_h", "Wm", "Wc", "repairs")
        return "UnscentedKalmanFilter object\n" + "\n".join(
            f"{k} = {getattr(self, k)!r}" for k in keys
        )
