"""Shared plumbing of the batched filters: batch handling, attributes, repair bookkeeping."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from diffdrive.estimation import _tcore as tc
from diffdrive.estimation._tcore import CovarianceError

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

_LOG_2PI = math.log(2.0 * math.pi)


def as_batch_vec(v: ArrayLike, dim: int, name: str) -> tuple[Array, bool]:
    """``v: (dim,) or (N, dim)`` → ``((N, dim) float array, was_batched)``."""
    a = np.asarray(v, dtype=np.float64)
    if a.ndim == 0 and dim == 1:
        a = a.reshape(1)
    if a.ndim == 1 and a.shape[0] == dim:
        return a[None], False
    if a.ndim == 2 and a.shape[1] == dim:
        return a, True
    raise ValueError(f"{name} must have shape ({dim},) or (N, {dim}), got {a.shape}")


def as_cov(C: ArrayLike, dim: int, N: int, name: str) -> Array:
    """A covariance given as a scalar (→ C·I), (dim, dim) shared, or (N, dim, dim)."""
    a = np.asarray(C, dtype=np.float64)
    if a.ndim == 0:
        return np.eye(dim) * a
    if a.shape == (dim, dim):
        return a
    if a.shape == (N, dim, dim):
        return a
    raise ValueError(
        f"{name} must be a scalar, ({dim}, {dim}) or ({N}, {dim}, {dim}); got {a.shape}"
    )


def as_mat(M: ArrayLike, rows: int, cols: int, N: int, name: str) -> Array:
    """A matrix given as (rows, cols) shared or (N, rows, cols) per member."""
    a = np.asarray(M, dtype=np.float64)
    if a.shape == (rows, cols) or a.shape == (N, rows, cols):
        return a
    raise ValueError(f"{name} must be ({rows}, {cols}) or ({N}, {rows}, {cols}); got {a.shape}")


def as_mask(mask: ArrayLike | None, N: int) -> BoolArray | None:
    """Measurement mask: None (all members), a bool or (N,) bool."""
    if mask is None:
        return None
    m = np.asarray(mask, dtype=bool)
    if m.ndim == 0:
        m = np.full(N, bool(m))
    if m.shape != (N,):
        raise ValueError(f"mask must have shape ({N},), got {m.shape}")
    return None if m.all() else m


def as_batch_z(z: ArrayLike, dim_z: int, N: int) -> Array:
    """Measurement ``z: (m,) or (N, m)`` → (N, m)."""
    a = np.asarray(z, dtype=np.float64)
    if a.shape != (N, dim_z) and a.size == dim_z:
        a = a.reshape(dim_z)  # scalar for m = 1, or a FilterPy-style column (m, 1)
    if a.shape == (dim_z,):
        return np.broadcast_to(a, (N, dim_z))
    if a.shape == (N, dim_z):
        return a
    raise ValueError(f"z must have shape ({dim_z},) or ({N}, {dim_z}); got {a.shape}")


def split_kwargs(kwargs: Mapping[str, Any], i: int, N: int) -> dict[str, Any]:
    """Member ``i``'s keyword arguments: arrays whose leading axis has length N are indexed."""
    out: dict[str, Any] = {}
    for k, v in kwargs.items():
        if isinstance(v, np.ndarray) and v.ndim >= 1 and v.shape[0] == N:
            out[k] = v[i]
        else:
            out[k] = v
    return out


def loglik(ST: Array, nis: Array, measured: BoolArray) -> Array:
    """Gaussian log-likelihood of the innovations, per member; 0 where not measured.

    ST: (m, m, N) component-major innovation covariance, nis: (N,).
    """
    m = ST.shape[0]
    with np.errstate(invalid="ignore", divide="ignore"):
        ll = -0.5 * (m * _LOG_2PI + np.log(tc.det(ST)) + nis)
    return np.where(measured, ll, 0.0)


class Batched:
    """Descriptor for a per-member array attribute of public shape (N, *shape).

    Stored component-major as ``_name: (*shape, N)`` (see ``_tcore``). Reading returns the
    (N, *shape) view (batched filter) or member 0 (unbatched filter, shape ``shape``), both
    writable views, so in-place edits (``f.P *= 2``, ``f.x[0] = 1``) reach the filter.
    Writing broadcasts the value to (N, *shape) and always copies, so the filter owns its
    arrays: editing the assigned array afterwards does not change the filter. A scalar
    assigned to a square matrix attribute means scalar·I (the rule of Q and R).
    """

    def __init__(self, shape: Callable[[Any], tuple[int, ...]], doc: str = "") -> None:
        self._shape = shape
        self.__doc__ = doc

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name
        self.attr = "_" + name

    def __get__(self, obj: Any, objtype: Any = None) -> Any:
        if obj is None:
            return self
        a = obj.__dict__[self.attr]
        return np.moveaxis(a, -1, 0) if obj._batched else a[..., 0]

    def __set__(self, obj: Any, value: ArrayLike) -> None:
        shape = self._shape(obj)
        a = np.asarray(value, dtype=np.float64)
        if a.ndim == 0 and len(shape) == 2 and shape[0] == shape[1]:
            a = a * np.eye(shape[0])
        if not obj._batched and a.shape != shape and a.size == math.prod(shape):
            a = a.reshape(shape)  # e.g. a FilterPy-style column vector (n, 1)
        try:
            b = np.broadcast_to(a, (obj.batch, *shape))
        except ValueError as exc:
            raise ValueError(
                f"{self.name} must broadcast to {(obj.batch, *shape)}, got {a.shape}"
            ) from exc
        # np.array copies: a contiguous broadcast view (N = 1) would otherwise be stored as
        # is, read-only and aliasing the caller's array.
        obj.__dict__[self.attr] = np.array(np.moveaxis(b, 0, -1), dtype=np.float64, order="C")
        obj._on_set(self.name)


class Owned:
    """Descriptor for a model matrix (F, H, B): stored as a float copy, so the filter owns it.

    Reading returns the stored array itself (writable: in-place edits reach the filter);
    writing copies (editing the assigned array afterwards does not). ``None`` is allowed
    when ``optional``.
    """

    def __init__(self, optional: bool = False, doc: str = "") -> None:
        self.optional = optional
        self.__doc__ = doc

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name
        self.attr = "_" + name

    def __get__(self, obj: Any, objtype: Any = None) -> Any:
        if obj is None:
            return self
        return obj.__dict__[self.attr]

    def __set__(self, obj: Any, value: ArrayLike | None) -> None:
        if value is None:
            if not self.optional:
                raise ValueError(f"{self.name} must not be None")
            obj.__dict__[self.attr] = None
            return
        obj.__dict__[self.attr] = np.array(value, dtype=np.float64)


class FilterBase:
    """State, covariance, innovation bookkeeping and repair counters shared by the filters.

    Attributes (shapes for a batched filter with N members; drop the leading N when
    ``batch=None``). Array attributes are views onto component-major storage: read, modify
    in place or assign them freely; use ``np.ascontiguousarray`` if C order matters.

    x : (N, n)            state estimate (posterior after update, prior after predict)
    P : (N, n, n)         its covariance
    x_prior, P_prior      after the last predict
    x_post, P_post        after the last update
    y : (N, m)            innovation (0 for members without a measurement)
    S, SI : (N, m, m)     innovation covariance and its inverse
    K : (N, n, m)         gain (0 for members without a measurement)
    nis : (N,)            normalised innovation squared yᵀ S⁻¹ y (0 where not measured)
    measured : (N,) bool  which members used a measurement in the last update
    repairs : (N,) int    how many predict/update calls had to repair a member's covariance
    last_repaired : (N,) bool  members repaired in the last call
    step : int            number of completed predict calls
    """

    x = Batched(lambda s: (s.dim_x,), "state (N, n)")
    P = Batched(lambda s: (s.dim_x, s.dim_x), "covariance (N, n, n)")
    x_prior = Batched(lambda s: (s.dim_x,), "prior state (N, n)")
    P_prior = Batched(lambda s: (s.dim_x, s.dim_x), "prior covariance (N, n, n)")
    x_post = Batched(lambda s: (s.dim_x,), "posterior state (N, n)")
    P_post = Batched(lambda s: (s.dim_x, s.dim_x), "posterior covariance (N, n, n)")
    y = Batched(lambda s: (s.dim_z,), "innovation (N, m)")
    S = Batched(lambda s: (s.dim_z, s.dim_z), "innovation covariance (N, m, m)")
    SI = Batched(lambda s: (s.dim_z, s.dim_z), "inverse innovation covariance (N, m, m)")
    K = Batched(lambda s: (s.dim_x, s.dim_z), "gain (N, n, m)")
    nis = Batched(lambda s: (), "normalised innovation squared (N,)")

    def __init__(self, dim_x: int, dim_z: int, batch: int | None) -> None:
        if dim_x < 1 or dim_z < 1:
            raise ValueError("dim_x and dim_z must be >= 1")
        if batch is not None and batch < 1:
            raise ValueError("batch must be None or >= 1")
        self.dim_x = int(dim_x)
        self.dim_z = int(dim_z)
        self._batched = batch is not None
        self.batch = 1 if batch is None else int(batch)
        N, n, m = self.batch, self.dim_x, self.dim_z
        self._factor_cache: tuple[Array, Array, Array] | None = None
        eye = np.eye(n)
        self.x = np.zeros(n)
        self.P = eye
        self.x_prior = np.zeros(n)
        self.P_prior = eye
        self.x_post = np.zeros(n)
        self.P_post = eye
        self.y = np.zeros(m)
        self.S = np.zeros((m, m))
        self.SI = np.zeros((m, m))
        self.K = np.zeros((n, m))
        self.nis = 0.0
        self._measured = np.zeros(N, dtype=bool)
        self._repairs = np.zeros(N, dtype=np.int64)
        self._last_repaired = np.zeros(N, dtype=bool)
        self._Q = np.eye(n)
        self._R = np.eye(m)
        self.z: Array | None = None
        self.step = 0

    # -- hooks / helpers ------------------------------------------------------------------
    def _on_set(self, name: str) -> None:
        """Called after a batched attribute is assigned (subclasses may invalidate caches)."""

    def _wrap_error(self, exc: CovarianceError, step: int) -> CovarianceError:
        """Re-raise helper: an unbatched filter has no members to name."""
        return exc if self._batched else CovarianceError(exc.reason, step=step)

    def _out(self, a: NDArray[Any]) -> Any:
        return a if self._batched else a[0]

    def _record(self, repaired: BoolArray) -> None:
        self._last_repaired = np.asarray(repaired, dtype=bool).copy()
        self._repairs += self._last_repaired

    def _set_factor(self, L: Array) -> None:
        """Remember the Cholesky factor of the current P (component-major)."""
        P = self.__dict__["_P"]
        self._factor_cache = (P, P.copy(), L)

    def _cached_factor(self) -> Array | None:
        """The cached factor if P is unchanged since it was computed (even in place)."""
        c = self._factor_cache
        P = self.__dict__["_P"]
        if c is not None and c[0] is P and np.array_equal(c[1], P):
            return c[2]
        return None

    def _commit_prior(self, xT: Array, PT: Array, L: Array | None = None) -> None:
        d = self.__dict__
        d["_x"], d["_P"] = xT, PT
        d["_x_prior"], d["_P_prior"] = xT.copy(), PT.copy()
        self._on_set("P")
        if L is not None:
            self._set_factor(L)

    def _commit_post(self, xT: Array, PT: Array, L: Array | None = None) -> None:
        d = self.__dict__
        d["_x"], d["_P"] = xT, PT
        d["_x_post"], d["_P_post"] = xT.copy(), PT.copy()
        self._on_set("P")
        if L is not None:
            self._set_factor(L)

    def _no_measurement(self) -> None:
        """``update(None)``: the prior becomes the posterior; innovation quantities zeroed."""
        N, n, m = self.batch, self.dim_x, self.dim_z
        d = self.__dict__
        self.z = None
        d["_x_post"] = d["_x"].copy()
        d["_P_post"] = d["_P"].copy()
        d["_y"] = np.zeros((m, N))
        d["_K"] = np.zeros((n, m, N))
        d["_nis"] = np.zeros(N)
        self._measured = np.zeros(N, dtype=bool)
        self._last_repaired = np.zeros(N, dtype=bool)

    def _store_innovation(
        self, z: Array, yT: Array, ST: Array, SIT: Array, KT: Array, nis: Array,
        measured: BoolArray,
    ) -> None:
        self.z = self._out(np.asarray(z))
        d = self.__dict__
        d["_y"], d["_S"], d["_SI"], d["_K"], d["_nis"] = yT, ST, SIT, KT, nis
        self._measured = measured

    # -- inputs -----------------------------------------------------------------------------
    def _cov_T(self, value: ArrayLike, dim: int, name: str) -> Array:
        """A covariance for this call, symmetrised, as shared (d, d) or (d, d, N)."""
        return tc.sym(tc.mat_T(self._check_cov(value, dim, name)))

    def _mat_T(self, M: ArrayLike, rows: int, cols: int, name: str) -> Array:
        """A matrix for this call, as shared (r, c) or component-major (r, c, N)."""
        a = np.asarray(M, dtype=np.float64)
        if not self._batched and a.ndim == 3 and a.shape[0] == 1:
            a = a[0]
        return tc.mat_T(as_mat(a, rows, cols, self.batch, name))

    def _u_T(self, u: ArrayLike) -> Array:
        """Control input (k,) or (N, k) → (N, k)."""
        ua = np.asarray(u, dtype=np.float64)
        if ua.ndim == 0:
            ua = ua.reshape(1)
        if not self._batched and ua.ndim == 2 and ua.shape[0] == 1:
            ua = ua[0]
        return np.broadcast_to(ua, (self.batch, ua.shape[-1]))

    # -- noise covariances ----------------------------------------------------------------
    @property
    def Q(self) -> Array:
        """Process noise covariance: (n, n) shared or (N, n, n) per member."""
        return self._Q

    @Q.setter
    def Q(self, value: ArrayLike) -> None:
        self._Q = self._check_cov(value, self._dim_q(), "Q")

    @property
    def R(self) -> Array:
        """Measurement noise covariance: (m, m) shared or (N, m, m) per member."""
        return self._R

    @R.setter
    def R(self, value: ArrayLike) -> None:
        self._R = self._check_cov(value, self._dim_r(), "R")

    def _dim_q(self) -> int:
        return self.dim_x

    def _dim_r(self) -> int:
        return self.dim_z

    def _check_cov(self, value: ArrayLike, dim: int, name: str) -> Array:
        a = np.asarray(value, dtype=np.float64)
        if not self._batched and a.ndim == 3 and a.shape[0] == 1:
            a = a[0]
        return np.array(as_cov(a, dim, self.batch, name))

    # -- read-only views --------------------------------------------------------------------
    @property
    def measured(self) -> Any:
        """(N,) bool: members whose last update used a measurement."""
        return self._out(self._measured)

    @property
    def repairs(self) -> Any:
        """(N,) int: number of predict/update calls in which the member needed a repair."""
        return self._out(self._repairs)

    @property
    def last_repaired(self) -> Any:
        """(N,) bool: members repaired during the last predict/update call."""
        return self._out(self._last_repaired)

    @property
    def log_likelihood(self) -> Any:
        """(N,): log N(y; 0, S) of the last update (0 where not measured)."""
        return self._out(loglik(self.__dict__["_S"], self.__dict__["_nis"], self._measured))

    @property
    def likelihood(self) -> Any:
        """(N,): exp(log_likelihood) (1 where not measured)."""
        return np.exp(self.log_likelihood)

    @property
    def mahalanobis(self) -> Any:
        """(N,): √nis."""
        return self._out(np.sqrt(self.__dict__["_nis"]))
