"""FilterPy's ``KalmanFilter`` and its procedural functions, on the batched KF's cores.

Every predict is :func:`diffdrive.estimation.kf.predict_core` and every update
:func:`diffdrive.estimation.kf.correct_core` (Joseph form, as FilterPy), called on one member;
the smoother is :func:`diffdrive.estimation.smoothers.rts_smoother`. What this module adds is
FilterPy's calling conventions: column states, scalars, default arguments, attribute names.
"""

from __future__ import annotations

from copy import deepcopy
from typing import Any

import numpy as np
from numpy.typing import NDArray

from diffdrive.estimation import _tcore as tc
from diffdrive.estimation._base import loglik
from diffdrive.estimation.kf import Correction, correct_core, predict_core
from diffdrive.estimation.smoothers import rts_smoother as _rts
from diffdrive.filterpy._common import (
    LOG_MIN,
    Likelihood,
    Owns,
    added_cov,
    arg_cov,
    flat,
    is_scalar,
    matrix,
    none_z,
    reshape_z,
    seq,
    sym_T,
)

__all__ = [
    "KalmanFilter",
    "batch_filter",
    "predict",
    "predict_steadystate",
    "rts_smoother",
    "update",
    "update_steadystate",
]

Array = NDArray[np.float64]


def _bu(B: Any, u: Any, n: int) -> Array | None:
    """FilterPy's ``dot(B, u)`` as an (n, 1) column (a scalar product is broadcast)."""
    if B is None or u is None:
        return None
    bu = np.asarray(np.dot(B, u), dtype=np.float64)
    if bu.size == 1:
        return np.full((n, 1), float(bu.reshape(())))
    return flat(bu, n, "B u").reshape(n, 1)


def _shape_like(v: Array, like: Any) -> Any:
    """v (n,) in the shape of ``like`` ((n,), (n, 1), or a scalar)."""
    shape = np.shape(like)
    return v.reshape(shape) if shape else float(v[0])


class KalmanFilter(Owns, Likelihood):
    """FilterPy's ``KalmanFilter`` (same constructor, attributes, methods and defaults).

    Parameters
    ----------
    dim_x, dim_z : int
        State and measurement dimensions.
    dim_u : int
        Control dimension (informational, as in FilterPy).

    Attributes
    ----------
    As FilterPy: x (dim_x, 1), P, Q, F (dim_x, dim_x), H (dim_z, dim_x), R (dim_z, dim_z),
    B (None), M (dim_x, dim_z), K, y, S, SI, z, x_prior, P_prior, x_post, P_post, alpha,
    log_likelihood, likelihood, mahalanobis. Assigned arrays are copied (the filter owns
    them). In addition: ``repairs`` (int), the number of calls that had to repair a covariance
    that lost positive definiteness, and ``last_repaired`` (bool).
    """

    _owned = frozenset({"x", "P", "Q", "R", "F", "H", "B", "M"})

    def __init__(self, dim_x: int, dim_z: int, dim_u: int = 0) -> None:
        if dim_x < 1:
            raise ValueError("dim_x must be 1 or greater")
        if dim_z < 1:
            raise ValueError("dim_z must be 1 or greater")
        if dim_u < 0:
            raise ValueError("dim_u must be 0 or greater")
        self.dim_x, self.dim_z, self.dim_u = dim_x, dim_z, dim_u
        self.x = np.zeros((dim_x, 1))
        self.P = np.eye(dim_x)
        self.Q = np.eye(dim_x)
        self.B: Any = None
        self.F = np.eye(dim_x)
        self.H = np.zeros((dim_z, dim_x))
        self.R = np.eye(dim_z)
        self._alpha_sq = 1.0
        self.M = np.zeros((dim_x, dim_z))
        self.z: Any = none_z(dim_z)
        self.K = np.zeros((dim_x, dim_z))
        self.y = np.zeros((dim_z, 1))
        self.S = np.zeros((dim_z, dim_z))
        self.SI = np.zeros((dim_z, dim_z))
        self._I = np.eye(dim_x)
        self.x_prior = self.x.copy()
        self.P_prior = self.P.copy()
        self.x_post = self.x.copy()
        self.P_post = self.P.copy()
        self.inv = np.linalg.inv  # kept for FilterPy code that sets it; see docs/api.md
        self._updated = False
        self.repairs = 0
        self.last_repaired = False
        self._step = 0

    # -- internals --------------------------------------------------------------------------
    def _P_mat(self) -> Array:
        return matrix(self.P, self.dim_x, self.dim_x, "P")  # scalar P: P·I (numpy's dot)

    def _R_mat(self, R: Any) -> Array:
        # self.R as a scalar: R·I (FilterPy adds it to every entry of S but uses R·I in the
        # Joseph term; only the first is not a covariance for dim_z > 1, see docs/api.md)
        return arg_cov(self.R if R is None else R, self.dim_z, "R")

    def _prior(self, u: Any, B: Any, F: Any, Q: Any) -> tuple[Array, Array, bool]:
        n = self.dim_x
        B = self.B if B is None else B
        Fm = matrix(self.F if F is None else F, n, n, "F")
        Qm = added_cov(self.Q, n, "Q") if Q is None else arg_cov(Q, n, "Q")
        x = flat(self.x, n, "x")
        P = self._alpha_sq * self._P_mat()  # fading memory: α² F P Fᵀ = F (α² P) Fᵀ
        xp, Pp, rep = predict_core(
            x[:, None], P[:, :, None], Fm, sym_T(Qm), _bu(B, u, n), self._step + 1
        )
        return xp[:, 0], Pp[:, :, 0], bool(rep[0])

    def _posterior(self, z: Any, R: Any, H: Any, M: Any = None) -> tuple[Correction, Any]:
        n, m = self.dim_x, self.dim_z
        Hm = matrix(self.H if H is None else H, m, n, "H")
        zr = reshape_z(z, m, np.ndim(self.x))
        x = flat(self.x, n, "x")
        y = flat(zr, m, "z") - Hm @ x
        MT = None if M is None else matrix(M, n, m, "M")[:, :, None]
        r = correct_core(
            x[:, None], self._P_mat()[:, :, None], y[:, None], Hm, sym_T(self._R_mat(R)), None,
            self._step, MT,
        )
        return r, zr

    def _commit_update(self, r: Correction, zr: Any) -> None:
        self.y = _shape_like(r.y[:, 0], zr)
        self.S = r.S[:, :, 0].copy()
        self.SI = r.SI[:, :, 0].copy()
        self.K = r.K[:, :, 0].copy()
        self.x = _shape_like(r.x[:, 0], self.x)
        self.P = r.P[:, :, 0]
        self.z = deepcopy(zr)
        self.x_post = np.copy(self.x)
        self.P_post = self.P.copy()
        self._count(bool(r.repaired[0]))

    def _count(self, repaired: bool) -> None:
        self.last_repaired = repaired
        self.repairs += int(repaired)

    def _no_update(self) -> None:
        self._updated = True
        self.z = none_z(self.dim_z)
        self.x_post = np.copy(self.x)
        self.P_post = np.copy(self.P)
        self.y = np.zeros((self.dim_z, 1))

    # -- FilterPy's API ---------------------------------------------------------------------
    def predict(self, u: Any = None, B: Any = None, F: Any = None, Q: Any = None) -> None:
        """x ← F x + B u, P ← α² F P Fᵀ + Q (FilterPy's defaults: self.B, self.F, self.Q).

        A scalar ``Q`` argument means Q·I; a scalar ``self.Q`` is added to every entry of P,
        as in FilterPy.
        """
        x, P, rep = self._prior(u, B, F, Q)
        self._step += 1
        self.x = _shape_like(x, self.x)
        self.P = P
        self.x_prior = np.copy(self.x)
        self.P_prior = self.P.copy()
        self._count(rep)

    def update(self, z: Any, R: Any = None, H: Any = None) -> None:
        """Joseph-form update with z (scalar, list, (dim_z,) or (dim_z, 1)); None: no update."""
        if z is None:
            self._no_update()
            return
        r, zr = self._posterior(z, R, H)
        self._updated = True
        self._commit_update(r, zr)

    def update_correlated(self, z: Any, R: Any = None, H: Any = None) -> None:
        """Update with the process-measurement cross covariance ``self.M`` (FilterPy's)."""
        if z is None:
            self._no_update()
            return
        r, zr = self._posterior(z, R, H, self.M)
        self._updated = True
        self._commit_update(r, zr)

    def update_sequential(self, start: int, z_i: Any, R_i: Any = None, H_i: Any = None) -> None:
        """Update with measurement components ``start … start + len(z_i) − 1`` only.

        ``R_i``, ``H_i`` default to the matching block of ``self.R`` and rows of ``self.H``;
        ``y``, ``K`` and ``z`` are filled in for those components.
        """
        length = 1 if is_scalar(z_i) else len(z_i)
        stop = start + length
        n = self.dim_x
        zi = flat(z_i, length, "z_i")
        if R_i is None:
            Ri = self._R_mat(None)[start:stop, start:stop]
        else:
            Ri = arg_cov(R_i, length, "R_i")
        Hi = matrix(self.H[start:stop] if H_i is None else H_i, length, n, "H_i")
        x = flat(self.x, n, "x")
        r = correct_core(
            x[:, None], self._P_mat()[:, :, None], (zi - Hi @ x)[:, None], Hi, sym_T(Ri), None,
            self._step,
        )
        y = np.array(self.y, dtype=np.float64)
        y[start:stop] = r.y[:, 0].reshape(y[start:stop].shape)
        self.y = y
        K = np.array(self.K, dtype=np.float64)
        K[:, start:stop] = r.K[:, :, 0]
        self.K = K
        self.z = np.array(self.z, dtype=object)
        self.z[start:stop] = zi.reshape(self.z[start:stop].shape)
        self.x = _shape_like(r.x[:, 0], self.x)
        self.P = r.P[:, :, 0]
        self.x_post = np.copy(self.x)
        self.P_post = self.P.copy()
        self._count(bool(r.repaired[0]))

    def predict_steadystate(self, u: Any = 0, B: Any = None) -> None:
        """x ← F x + B u with P held (a steady-state filter)."""
        n = self.dim_x
        B = self.B if B is None else B
        x = matrix(self.F, n, n, "F") @ flat(self.x, n, "x")
        bu = _bu(B, u, n)
        if bu is not None:
            x = x + bu[:, 0]
        self.x = _shape_like(x, self.x)
        self.x_prior = np.copy(self.x)
        self.P_prior = np.copy(self.P)

    def update_steadystate(self, z: Any) -> None:
        """x ← x + K (z − H x) with the fixed gain ``self.K``; P held."""
        if z is None:
            self._no_update()
            return
        n, m = self.dim_x, self.dim_z
        zr = reshape_z(z, m, np.ndim(self.x))
        x = flat(self.x, n, "x")
        y = flat(zr, m, "z") - matrix(self.H, m, n, "H") @ x
        self.y = _shape_like(y, zr)
        self.x = _shape_like(x + matrix(self.K, n, m, "K") @ y, self.x)
        self.z = deepcopy(zr)
        self.x_post = np.copy(self.x)
        self.P_post = np.copy(self.P)
        self._updated = True

    def batch_filter(
        self,
        zs: Any,
        Fs: Any = None,
        Qs: Any = None,
        Hs: Any = None,
        Rs: Any = None,
        Bs: Any = None,
        us: Any = None,
        update_first: bool = False,
        saver: Any = None,
    ) -> tuple[Array, Array, Array, Array]:
        """Filter a sequence (``None`` entries of zs: no measurement) → (means, covs,
        means_pred, covs_pred), means (T, dim_x) or (T, dim_x, 1) like ``x``."""
        T = len(zs)
        Fs = [self.F] * T if Fs is None else seq(Fs, T)
        Qs = [self.Q] * T if Qs is None else seq(Qs, T)
        Hs = [self.H] * T if Hs is None else seq(Hs, T)
        Rs = [self.R] * T if Rs is None else seq(Rs, T)
        Bs = [self.B] * T if Bs is None else seq(Bs, T)
        us = [0] * T if us is None else seq(us, T)
        shape = (T, self.dim_x) if np.ndim(self.x) == 1 else (T, self.dim_x, 1)
        means, means_p = np.zeros(shape), np.zeros(shape)
        covs = np.zeros((T, self.dim_x, self.dim_x))
        covs_p = np.zeros_like(covs)
        for i, (z, F, Q, H, R, B, u) in enumerate(zip(zs, Fs, Qs, Hs, Rs, Bs, us, strict=True)):
            if update_first:
                self.update(z, R=R, H=H)
                means[i], covs[i] = np.reshape(self.x, shape[1:]), self.P
                self.predict(u=u, B=B, F=F, Q=Q)
                means_p[i], covs_p[i] = np.reshape(self.x, shape[1:]), self.P
            else:
                self.predict(u=u, B=B, F=F, Q=Q)
                means_p[i], covs_p[i] = np.reshape(self.x, shape[1:]), self.P
                self.update(z, R=R, H=H)
                means[i], covs[i] = np.reshape(self.x, shape[1:]), self.P
            if saver is not None:
                saver.save()
        return means, covs, means_p, covs_p

    def rts_smoother(
        self, Xs: Any, Ps: Any, Fs: Any = None, Qs: Any = None, inv: Any = np.linalg.inv
    ) -> tuple[Array, Array, Array, Array]:
        """RTS smoother of ``batch_filter``'s output → (x, P, K, Pp), as FilterPy.

        ``Fs[k]``, ``Qs[k]`` map step k−1 to k (defaults self.F, self.Q). ``inv`` is not
        used: the gain takes the inverse of the (repaired) predicted covariance.
        """
        Xa = np.asarray(Xs, dtype=np.float64)
        if len(Xa) != len(Ps):
            raise ValueError("length of Xs and Ps must be the same")
        T, n = Xa.shape[0], Xa.shape[1]
        Fs = [self.F] * T if Fs is None else seq(Fs, T)
        Qs = [self.Q] * T if Qs is None else seq(Qs, T)
        r = _rts(
            Xa.reshape(T, n), Ps, np.stack([matrix(F, n, n, "F") for F in Fs]),
            np.stack([added_cov(Q, n, "Q") for Q in Qs]),
        )
        return r.x.reshape(Xa.shape), r.P, r.K, r.P_pred

    def get_prediction(
        self, u: Any = None, B: Any = None, F: Any = None, Q: Any = None
    ) -> tuple[Any, Array]:
        """(x, P) of a predict, without changing the filter."""
        x, P, _ = self._prior(u, B, F, Q)
        return _shape_like(x, self.x), P

    def get_update(self, z: Any = None) -> tuple[Any, Any]:
        """(x, P) of an update with z, without changing the filter (None: the current ones)."""
        if z is None:
            return self.x, self.P
        r, _ = self._posterior(z, None, None)
        return _shape_like(r.x[:, 0], self.x), r.P[:, :, 0]

    def residual_of(self, z: Any) -> Any:
        """z − H x_prior, as FilterPy."""
        n, m = self.dim_x, self.dim_z
        zr = reshape_z(z, m, np.ndim(self.x_prior))
        y = flat(zr, m, "z") - matrix(self.H, m, n, "H") @ flat(self.x_prior, n, "x_prior")
        return _shape_like(y, zr)

    def measurement_of_state(self, x: Any) -> Any:
        """H x."""
        return np.dot(self.H, x)

    def log_likelihood_of(self, z: Any) -> float:
        """log N(z; H x, S) with the current S."""
        if z is None:
            return LOG_MIN
        n, m = self.dim_x, self.dim_z
        y = flat(z, m, "z") - matrix(self.H, m, n, "H") @ flat(self.x, n, "x")
        S = np.asarray(self.S, dtype=np.float64).reshape(m, m, 1)
        SI = tc.inv(S)[0]
        return float(loglik(S, tc.quad(y[:, None], SI), np.ones(1, dtype=bool))[0])

    @property
    def alpha(self) -> float:
        """Fading-memory factor α >= 1 (P ← α² F P Fᵀ + Q)."""
        return float(self._alpha_sq**0.5)

    @alpha.setter
    def alpha(self, value: float) -> None:
        if not is_scalar(value) or float(value) < 1.0:
            raise ValueError("alpha must be a float greater than 1")
        self._alpha_sq = float(value) ** 2

    def test_matrix_dimensions(
        self, z: Any = None, H: Any = None, R: Any = None, F: Any = None, Q: Any = None
    ) -> None:
        """Raise AssertionError if x, P, F, Q, H, R (or the given ones) do not fit together."""
        n, m = self.dim_x, self.dim_z
        H = self.H if H is None else H
        R = self.R if R is None else R
        F = self.F if F is None else F
        Q = self.Q if Q is None else Q
        x, P = self.x, self.P
        assert np.shape(x) in ((n,), (n, 1)) or (n == 1 and is_scalar(x)), (
            f"Shape of x must be ({n}, 1) or ({n},), but is {np.shape(x)}"
        )
        for name, M, shape in (("P", P, (n, n)), ("F", F, (n, n)), ("Q", Q, (n, n)),
                               ("R", R, (m, m)), ("H", H, (m, n))):
            assert is_scalar(M) or np.shape(M) == shape or (
                np.size(M) == 1 and shape[0] * shape[1] == 1
            ), f"Shape of {name} must be {shape}, but is {np.shape(M)}"
        if z is not None:
            assert np.size(z) == m, f"z must have {m} elements, has shape {np.shape(z)}"

    def __repr__(self) -> str:
        keys = ("dim_x", "dim_z", "dim_u", "x", "P", "x_prior", "P_prior", "x_post", "P_post",
                "F", "Q", "R", "H", "K", "y", "S", "SI", "M", "B", "z", "alpha", "repairs")
        return "KalmanFilter object\n" + "\n".join(f"{k} = {getattr(self, k)!r}" for k in keys)


# ----------------------------------------------------------------------------- procedural


def _xp_shapes(x: Any, P: Any) -> tuple[Array, Array, int]:
    xa = np.asarray(x, dtype=np.float64)
    n = max(xa.size, 1)
    return xa.reshape(n), matrix(P, n, n, "P"), n


def _P_out(P: Array, like: Any) -> Any:
    return float(P[0, 0]) if is_scalar(like) and P.shape == (1, 1) else P


def predict(
    x: Any, P: Any, F: Any = 1, Q: Any = 0, u: Any = 0, B: Any = 1, alpha: float = 1.0
) -> tuple[Any, Any]:
    """FilterPy's procedural predict: x ← F x + B u, P ← α² F P Fᵀ + Q → (x, P).

    Scalars as in FilterPy: F = 1 (identity), Q added to every entry of P, scalar x and P for
    a 1-D state.
    """
    xf, Pm, n = _xp_shapes(x, P)
    xp, Pp, _ = predict_core(
        xf[:, None], (alpha * alpha * Pm)[:, :, None], matrix(F, n, n, "F"),
        sym_T(added_cov(Q, n, "Q")), _bu(B, u, n), None,
    )
    return _shape_like(xp[:, 0], x), _P_out(Pp[:, :, 0], P)


def predict_steadystate(x: Any, F: Any = 1, u: Any = 0, B: Any = 1) -> Any:
    """x ← F x + B u."""
    xa = np.asarray(x, dtype=np.float64)
    n = max(xa.size, 1)
    xf = matrix(F, n, n, "F") @ xa.reshape(n)
    bu = _bu(B, u, n)
    if bu is not None:
        xf = xf + bu[:, 0]
    return _shape_like(xf, x)


def _h_matrix(H: Any, n: int) -> Array:
    Ha = np.atleast_1d(np.asarray(1.0 if H is None else H, dtype=np.float64))
    return Ha.reshape(1, -1) if Ha.ndim == 1 else Ha  # a 1-D H is one row (FilterPy's dot)


def update(
    x: Any, P: Any, z: Any, R: Any, H: Any = None, return_all: bool = False
) -> tuple[Any, ...]:
    """FilterPy's procedural Joseph-form update → (x, P), or with ``return_all``
    (x, P, y, K, S, log_likelihood), where the log-likelihood is FilterPy's
    log N(z; H x_posterior, S).
    """
    if z is None:
        return (x, P, None, None, None, None) if return_all else (x, P)
    xf, Pm, n = _xp_shapes(x, P)
    Hm = _h_matrix(H, n)
    m = Hm.shape[0]
    zr = reshape_z(z, m, np.ndim(x))
    y = flat(zr, m, "z") - Hm @ xf
    r = correct_core(
        xf[:, None], Pm[:, :, None], y[:, None], Hm, sym_T(arg_cov(R, m, "R")), None, None
    )
    x_new, P_new = _shape_like(r.x[:, 0], x), _P_out(r.P[:, :, 0], P)
    if not return_all:
        return x_new, P_new
    yz = flat(zr, m, "z") - Hm @ r.x[:, 0]
    ll = float(loglik(r.S, tc.quad(yz[:, None], r.SI), np.ones(1, dtype=bool))[0])
    S = r.S[:, :, 0]
    return x_new, P_new, _shape_like(r.y[:, 0], zr), r.K[:, :, 0], S, ll


def update_steadystate(x: Any, z: Any, K: Any, H: Any = None) -> Any:
    """x ← x + K (z − H x)."""
    if z is None:
        return x
    xa = np.asarray(x, dtype=np.float64)
    n = max(xa.size, 1)
    Hm = _h_matrix(H, n)
    m = Hm.shape[0]
    y = flat(reshape_z(z, m, np.ndim(x)), m, "z") - Hm @ xa.reshape(n)
    return _shape_like(xa.reshape(n) + matrix(K, n, m, "K") @ y, x)


def batch_filter(
    x: Any,
    P: Any,
    zs: Any,
    Fs: Any,
    Qs: Any,
    Hs: Any,
    Rs: Any,
    Bs: Any = None,
    us: Any = None,
    update_first: bool = False,
    saver: Any = None,
) -> tuple[Array, Array, Array, Array]:
    """FilterPy's procedural batch filter → (means, covariances, means_pred, covs_pred)."""
    T = len(zs)
    xa = np.asarray(x, dtype=np.float64)
    n = xa.shape[0]
    shape = (T, n) if xa.ndim == 1 else (T, n, 1)
    means, means_p = np.zeros(shape), np.zeros(shape)
    covs = np.zeros((T, n, n))
    covs_p = np.zeros_like(covs)
    if us is None:
        us, Bs = [0.0] * T, [0.0] * T
    for i, (z, F, Q, H, R, B, u) in enumerate(zip(zs, Fs, Qs, Hs, Rs, Bs, us, strict=False)):
        if update_first:
            x, P = update(x, P, z, R=R, H=H)
            means[i], covs[i] = np.reshape(x, shape[1:]), P
            x, P = predict(x, P, u=u, B=B, F=F, Q=Q)
            means_p[i], covs_p[i] = np.reshape(x, shape[1:]), P
        else:
            x, P = predict(x, P, u=u, B=B, F=F, Q=Q)
            means_p[i], covs_p[i] = np.reshape(x, shape[1:]), P
            x, P = update(x, P, z, R=R, H=H)
            means[i], covs[i] = np.reshape(x, shape[1:]), P
        if saver is not None:
            saver.save()
    return means, covs, means_p, covs_p


def rts_smoother(Xs: Any, Ps: Any, Fs: Any, Qs: Any) -> tuple[Array, Array, Array, Array]:
    """Procedural RTS smoother → (x, P, K, Pp), the same as ``KalmanFilter.rts_smoother``.

    ``Fs[k]``, ``Qs[k]`` map step k−1 to k, as ``batch_filter`` uses them. (FilterPy 2.0.0's
    procedural form read ``Fs[k]`` as the map from k to k+1; its later releases agree with the
    method, and so does this one.)
    """
    Xa = np.asarray(Xs, dtype=np.float64)
    if len(Xa) != len(Ps):
        raise ValueError("length of Xs and Ps must be the same")
    T, n = Xa.shape[0], Xa.shape[1]
    r = _rts(
        Xa.reshape(T, n), Ps, np.stack([matrix(F, n, n, "F") for F in seq(Fs, T)]),
        np.stack([added_cov(Q, n, "Q") for Q in seq(Qs, T)]),
    )
    return r.x.reshape(Xa.shape), r.P, r.K, r.P_pred
