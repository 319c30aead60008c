"""The interacting multiple model (IMM) estimator, batched over N members, with r linear-Gaussian
modes (a Kalman filter per mode).

The cycle of Blom and Bar-Shalom (IEEE TAC 33(8), 1988, 780–783; also Bar-Shalom, Li and
Kirubarajan, *Estimation with Applications to Tracking and Navigation*, 2001, §11.6.6), with
M[i, j] = P{mode j at k | mode i at k−1} (rows sum to 1, FilterPy's convention):

1. **Mixing**: c̄_j = Σ_i M_ij μ_i, μ_i|j = M_ij μ_i / c̄_j, and every mode starts from the
   moments of its mixture: x̂0_j = Σ_i μ_i|j x̂_i, P0_j = Σ_i μ_i|j [P_i + (x̂_i − x̂0_j)(·)ᵀ].
2. **Mode-matched filtering**: each mode's KF predicts from (x̂0_j, P0_j) and updates with z,
   giving the likelihood Λ_j = N(y_j; 0, S_j).
3. **Mode probabilities**: μ_j = c̄_j Λ_j / c, c = Σ_j c̄_j Λ_j (c is the IMM's likelihood of z).
4. **Combination**: x̂ = Σ_j μ_j x̂_j, P = Σ_j μ_j [P_j + (x̂_j − x̂)(·)ᵀ].

Between a predict and the first update μ holds the predicted mode probabilities c̄ (and x̂, P
their combination), so a step may have any number of updates (one per sensor: independent
readings multiply their likelihoods, which is the joint update) or none. Step 3 works on
log-likelihoods shifted by their largest, so modes whose likelihoods underflow keep their
ratio. A mode that no mode can reach (c̄_j = 0) keeps its own estimate.

The step is compiled per member (:func:`imm_predict`, :func:`imm_update`: numba kernels on one
member's arrays that allocate nothing), over the loop's KF kernels (``linear_predict``,
``linear_update`` of :mod:`diffdrive.estimation.loop`), so the closed loop can call them as they
are. :class:`IMMEstimator` runs them on N members;
``diffdrive.filterpy.IMMEstimator`` (FilterPy's call style, any filters) calls the mixing,
mode-probability and combination kernels of this module on one member.
:func:`velocity_modes` builds the velocity KF's modes normal, slipping and stuck wheels.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from diffdrive._jit import F8, M2, M3, V1, entry, typed_kernel
from diffdrive.estimation._base import Batched
from diffdrive.estimation._tcore import CovarianceError
from diffdrive.estimation.loop import linear_predict, linear_update
from diffdrive.models.kernels import body_to_wheels, wheels_to_body

__all__ = [
    "IMMEstimator",
    "VelocityModes",
    "imm_predict",
    "imm_update",
    "imm_work",
    "mix",
    "mixing_probabilities",
    "mode_probabilities",
    "moments",
    "velocity_modes",
]

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

# the work array's layers (see imm_work): the KF kernels' scratch, then the mixed states,
# one layer of vectors, and the mixed covariances from layer _P0 on
_A, _B, _L, _T, _C, _K, _S, _SI, _X0, _VEC, _P0 = range(11)
_W_ROW, _Y_ROW, _BU_ROW = 0, 1, 2


# ----------------------------------------------------------------------------- kernels


@typed_kernel(f"void({V1}, {M2}, {V1}, {M2})")
def mixing_probabilities(mu: Array, M: Array, cbar: Array, omega: Array) -> None:
    """Step 1's weights: c̄_j = Σ_i M_ij μ_i and ω_ij = μ_i|j = M_ij μ_i / c̄_j (r,), (r, r).
    A mode with c̄_j = 0 gets ω_jj = 1 (it keeps its own estimate)."""
    r = mu.shape[0]
    for j in range(r):
        c = 0.0
        for i in range(r):
            c += M[i, j] * mu[i]
        cbar[j] = c
        for i in range(r):
            if c > 0.0:
                omega[i, j] = (M[i, j] * mu[i]) / c
            else:
                omega[i, j] = 1.0 if i == j else 0.0


@typed_kernel(f"void({M2}, {M3}, {V1}, {V1}, {M2})")
def moments(X: Array, Pm: Array, w: Array, x: Array, P: Array) -> None:
    """The mean and covariance of the Gaussian mixture Σ_j w_j N(X_j, Pm_j): x = Σ w_j X_j,
    P = Σ w_j [Pm_j + (X_j − x)(X_j − x)ᵀ] (steps 1 and 4). X (r, n), Pm (r, n, n), w (r,);
    x (≥ n,), P (≥ n, ≥ n) get the result."""
    r, n = X.shape
    for a in range(n):
        acc = 0.0
        for j in range(r):
            acc += X[j, a] * w[j]
        x[a] = acc
    for a in range(n):
        for b in range(a, n):
            acc = 0.0
            for j in range(r):
                acc += w[j] * ((X[j, a] - x[a]) * (X[j, b] - x[b]) + Pm[j, a, b])
            P[a, b] = acc
            P[b, a] = acc


@typed_kernel(f"void({M2}, {M3}, {M2}, {M3})")
def mix(X: Array, Pm: Array, omega: Array, work: Array) -> None:
    """Step 1 in place: every mode's (X_j, Pm_j) ← the moments of Σ_i ω_ij N(X_i, Pm_i)."""
    r, n = X.shape
    w = work[_VEC, _W_ROW]
    X0 = work[_X0]
    for j in range(r):
        for i in range(r):
            w[i] = omega[i, j]
        moments(X, Pm, w, X0[j], work[_P0 + j])
    for j in range(r):
        P0 = work[_P0 + j]
        for a in range(n):
            X[j, a] = X0[j, a]
            for b in range(n):
                Pm[j, a, b] = P0[a, b]


@typed_kernel(f"{F8}({V1}, {V1}, {V1})")
def mode_probabilities(w: Array, ll: Array, mu: Array) -> float:
    """Step 3: μ_j = w_j Λ_j / Σ w Λ with Λ_j = exp(ll_j), from the log-likelihoods shifted by
    their largest (no underflow). Returns log Σ_j w_j Λ_j (the log-likelihood of the reading
    when w = c̄). A NaN ll_j counts as Λ_j = 0; if no mode has w_j Λ_j > 0, μ = w/Σw and −inf
    is returned. ``mu`` may be ``w``."""
    r = w.shape[0]
    top = -math.inf
    for j in range(r):
        if w[j] > 0.0 and ll[j] > top:
            top = ll[j]
    s = 0.0
    if top > -math.inf and top < math.inf:
        for j in range(r):
            if w[j] > 0.0 and ll[j] > -math.inf:
                s += w[j] * math.exp(ll[j] - top)
    if not s > 0.0:
        tot = 0.0
        for j in range(r):
            tot += w[j]
        for j in range(r):
            mu[j] = w[j] / tot
        return -math.inf
    for j in range(r):
        mu[j] = w[j] * math.exp(ll[j] - top) / s if (w[j] > 0.0 and ll[j] > -math.inf) else 0.0
    return top + math.log(s)


@typed_kernel(f"int64({M2}, {M3}, {V1}, {M2}, {M3}, {M3}, {M3}, {V1}, {V1}, {M2}, {V1}, {M2}, "
              f"{M3})")
def imm_predict(X: Array, Pm: Array, mu: Array, M: Array, F: Array, B: Array, Q: Array,
                u: Array, cbar: Array, omega: Array, x: Array, P: Array, work: Array) -> int:
    """One member's IMM time update in place: mixing (step 1), each mode's KF predict
    x_j ← F_j x_j + B_j u, P_j ← F_j P_j F_jᵀ + Q_j, then μ ← c̄ and (x, P) their combination.

    X (r, n), Pm (r, n, n), mu (r,) the modes; M (r, r); F (r, n, n), B (r, n, k), Q (r, n, n)
    per mode; u (k,) (k = 0: no input); cbar (r,), omega (r, r), x (n,), P (n, n) outputs;
    work from :func:`imm_work`. Returns the worst repair code (−1: failed, the member's arrays
    then partly updated).
    """
    r, n = X.shape
    k = u.shape[0]
    mixing_probabilities(mu, M, cbar, omega)
    mix(X, Pm, omega, work)
    bu = work[_VEC, _BU_ROW]
    rc = 0
    for j in range(r):
        for a in range(n):
            acc = 0.0
            for c in range(k):
                acc += B[j, a, c] * u[c]
            bu[a] = acc
        rcj = linear_predict(X[j], Pm[j], n, F[j], bu, Q[j], work[_A], work[_B], work[_L])
        if rcj < 0:
            return -1
        rc = max(rc, rcj)
    for j in range(r):
        mu[j] = cbar[j]
    moments(X, Pm, mu, x, P)
    return rc


@typed_kernel(f"Tuple((int64, {F8}))({M2}, {M3}, {V1}, {M3}, {M3}, {V1}, {V1}, {V1}, {M2}, "
              f"{M3})")
def imm_update(X: Array, Pm: Array, mu: Array, H: Array, R: Array, z: Array, ll: Array,
               x: Array, P: Array, work: Array) -> tuple[int, float]:
    """One member's IMM measurement update in place: each mode's KF update with z
    (H (r, m, n), R (r, m, m) per mode), its log-likelihood into ll (r,), the mode
    probabilities (step 3, μ ← μ Λ / c) and the combination (step 4) into x, P.

    Returns (the worst repair code, −1 failed; log c, the log-likelihood of z).
    """
    r, n = X.shape
    m = z.shape[0]
    y = work[_VEC, _Y_ROW]
    rc = 0
    for j in range(r):
        for a in range(m):
            acc = 0.0
            for b in range(n):
                acc += H[j, a, b] * X[j, b]
            y[a] = z[a] - acc
        rcj, _, llj = linear_update(X[j], Pm[j], n, H[j], R[j], m, y, work[_S], work[_SI],
                                    work[_C], work[_K], work[_L], work[_T], work[_A],
                                    work[_B])
        if rcj < 0:
            return -1, math.nan
        ll[j] = llj
        rc = max(rc, rcj)
    lik = mode_probabilities(mu, ll, mu)
    moments(X, Pm, mu, x, P)
    return rc, lik


def imm_work(r: int, n: int, m: int) -> Array:
    """The scratch of :func:`imm_predict` and :func:`imm_update` for r modes, n states and
    measurements of up to m components: (11 + r − 1, d, d), d = max(2n + 1, 2m + 1, r, 3)."""
    d = max(2 * n + 1, 2 * m + 1, r, 3)
    return np.zeros((_P0 + r, d, d))


@entry
def _predict_all(X: Array, Pm: Array, mu: Array, M: Array, F: Array, B: Array, Q: Array,
                 U: Array, cbar: Array, omega: Array, x: Array, P: Array, work: Array,
                 rc: NDArray[np.int64]) -> None:
    for i in range(X.shape[0]):
        rc[i] = imm_predict(X[i], Pm[i], mu[i], M, F, B, Q, U[i], cbar[i], omega[i], x[i],
                            P[i], work)


@entry
def _update_all(X: Array, Pm: Array, mu: Array, H: Array, R: Array, Z: Array,
                mask: BoolArray, ll: Array, x: Array, P: Array, work: Array,
                rc: NDArray[np.int64], lik: Array) -> None:
    for i in range(X.shape[0]):
        if not mask[i]:
            rc[i] = 0
            lik[i] = 0.0
            for j in range(ll.shape[1]):
                ll[i, j] = 0.0
            continue
        rc[i], lik[i] = imm_update(X[i], Pm[i], mu[i], H, R, Z[i], ll[i], x[i], P[i], work)


@entry
def _combine_all(X: Array, Pm: Array, mu: Array, x: Array, P: Array) -> None:
    for i in range(X.shape[0]):
        moments(X[i], Pm[i], mu[i], x[i], P[i])


# ----------------------------------------------------------------------------- the class


def _f(a: ArrayLike) -> Array:
    """A writable C-contiguous float copy (a broadcast view would reach the kernels read-only)."""
    return np.array(a, dtype=np.float64, order="C")


def _per_mode(value: ArrayLike, r: int, shape: tuple[int, ...], name: str) -> Array:
    """A model matrix shared by the modes (shape) or per mode (r, *shape) → (r, *shape)."""
    a = np.asarray(value, dtype=np.float64)
    if a.ndim == 0 and len(shape) == 2 and shape[0] == shape[1]:
        a = a * np.eye(shape[0])
    if a.shape == shape:
        a = np.broadcast_to(a, (r, *shape))
    if a.shape != (r, *shape):
        raise ValueError(f"{name} must have shape {shape} or {(r, *shape)}, got {a.shape}")
    return _f(a)


class _PerMode(Batched):
    """A mode model's matrices (r, *shape), stored as a float copy; a shared (*shape) given is
    every mode's, a scalar s for a square matrix s·I (the naming of :class:`Batched`, the
    storage its own)."""

    def __get__(self, obj: Any, objtype: Any = None) -> Any:
        return self if obj is None else obj.__dict__[self.attr]

    def __set__(self, obj: Any, value: ArrayLike) -> None:
        obj.__dict__[self.attr] = _per_mode(value, obj.modes, self._shape(obj), self.name)


class IMMEstimator:
    """Batched IMM estimator of r linear-Gaussian modes (see the module's docstring).

    Parameters
    ----------
    dim_x, dim_z : int
        State and (default) measurement dimensions n, m.
    M : (r, r)
        Mode transition matrix, M[i, j] = P{mode j | mode i before}; rows sum to 1.
    mu : (r,) or (N, r), optional
        Initial mode probabilities (normalised); default uniform.
    dim_u : int
        Control dimension k (0: none).
    batch : int, optional
        Number N of members; ``None`` for one unbatched estimator (the leading N is dropped).

    Attributes
    ----------
    F (r, n, n) = I, B (r, n, k) = 0, Q (r, n, n) = I, H (r, m, n) = 0, R (r, m, m) = I: the
    modes' models (assign a shared (n, n) etc. or per mode (r, …)). x_modes (N, r, n),
    P_modes (N, r, n, n) the modes' estimates; mu (N, r) the mode probabilities (predicted,
    c̄, after a predict; posterior after an update); cbar (N, r), omega (N, r, r) of the last
    predict; x (N, n), P (N, n, n) the combination; x_prior, P_prior, x_post, P_post; ll
    (N, r) the modes' log-likelihoods of the last update (0 where not measured),
    log_likelihood (N,) the IMM's (log Σ c̄_j Λ_j, summed over a step's updates), likelihood
    (N, r) = exp(ll); repairs (N,), last_repaired (N,); step.
    """

    def __init__(self, dim_x: int, dim_z: int, M: ArrayLike, mu: ArrayLike | None = None,
                 dim_u: int = 0, batch: int | None = None) -> None:
        Ma = _f(M)
        if Ma.ndim != 2 or Ma.shape[0] != Ma.shape[1] or Ma.shape[0] < 2:
            raise ValueError(f"M must be a square (r, r) matrix with r >= 2, got {Ma.shape}")
        if dim_x < 1 or dim_z < 1 or dim_u < 0:
            raise ValueError("dim_x and dim_z must be >= 1, dim_u >= 0")
        if batch is not None and batch < 1:
            raise ValueError("batch must be None or >= 1")
        self.dim_x, self.dim_z, self.dim_u = int(dim_x), int(dim_z), int(dim_u)
        self.modes = r = Ma.shape[0]
        self._batched = batch is not None
        self.batch = N = 1 if batch is None else int(batch)
        n, m, k = self.dim_x, self.dim_z, self.dim_u
        self.M = Ma
        self.F = np.eye(n)
        self.B = np.zeros((n, k))
        self.Q = np.eye(n)
        self.H = np.zeros((m, n))
        self.R = np.eye(m)
        self._X = np.zeros((N, r, n))
        self._Pm = np.broadcast_to(np.eye(n), (N, r, n, n)).copy()
        self._mu = np.full((N, r), 1.0 / r)
        self._cbar = self._mu.copy()
        self._omega = np.broadcast_to(np.eye(r), (N, r, r)).copy()
        self._ll = np.zeros((N, r))
        self._lik = np.zeros(N)
        self._x = np.zeros((N, n))
        self._P = np.zeros((N, n, n))
        self._repairs = np.zeros(N, dtype=np.int64)
        self._last_repaired = np.zeros(N, dtype=bool)
        self.step = 0
        if mu is not None:
            self.mu = mu
        self._combine()
        self._x_prior, self._P_prior = self._x.copy(), self._P.copy()
        self._x_post, self._P_post = self._x.copy(), self._P.copy()

    # -- the modes' models ------------------------------------------------------------------
    @property
    def M(self) -> Array:
        """(r, r) mode transition matrix (rows: from, columns: to)."""
        return self._M

    @M.setter
    def M(self, value: ArrayLike) -> None:
        a = _f(value)
        r = a.shape[0]
        if a.shape != (r, r) or not np.all(np.isfinite(a)) or np.any(a < 0.0):
            raise ValueError(f"M must be a finite non-negative (r, r) matrix, got {a.shape}")
        if hasattr(self, "modes") and r != self.modes:
            raise ValueError(f"M must be ({self.modes}, {self.modes}), got {a.shape}")
        if not np.allclose(a.sum(axis=1), 1.0, rtol=0.0, atol=1e-9):
            raise ValueError(f"M's rows must sum to 1 (M[i, j] = P(j | i)), got {a.sum(axis=1)}")
        self._M = a

    F = _PerMode(lambda s: (s.dim_x, s.dim_x), "(r, n, n) state transitions")
    B = _PerMode(lambda s: (s.dim_x, s.dim_u), "(r, n, k) control matrices")
    Q = _PerMode(lambda s: (s.dim_x, s.dim_x), "(r, n, n) process noise covariances")
    H = _PerMode(lambda s: (s.dim_z, s.dim_x), "(r, m, n) measurement matrices")
    R = _PerMode(lambda s: (s.dim_z, s.dim_z), "(r, m, m) measurement noise covariances")

    # -- per-member state -------------------------------------------------------------------
    def _out(self, a: Any) -> Any:
        return a if self._batched else a[0]

    def _set_state(self, name: str, value: ArrayLike, shape: tuple[int, ...]) -> None:
        a = np.asarray(value, dtype=np.float64)
        if not self._batched and a.shape != shape and a.size == math.prod(shape):
            a = a.reshape(shape)
        try:
            b = np.broadcast_to(a, (self.batch, *shape))
        except ValueError as exc:
            raise ValueError(f"{name} must broadcast to {(self.batch, *shape)}, "
                             f"got {a.shape}") from exc
        self.__dict__["_" + name] = np.array(b, dtype=np.float64, order="C")
        self._combine()

    @property
    def x_modes(self) -> Any:
        """(N, r, n) the modes' states (writes recombine x, P)."""
        return self._out(self._X)

    @x_modes.setter
    def x_modes(self, value: ArrayLike) -> None:
        self._set_state("X", value, (self.modes, self.dim_x))

    @property
    def P_modes(self) -> Any:
        """(N, r, n, n) the modes' covariances (writes recombine x, P)."""
        return self._out(self._Pm)

    @P_modes.setter
    def P_modes(self, value: ArrayLike) -> None:
        self._set_state("Pm", value, (self.modes, self.dim_x, self.dim_x))

    @property
    def mu(self) -> Any:
        """(N, r) mode probabilities (assigned ones are normalised; writes recombine x, P)."""
        return self._out(self._mu)

    @mu.setter
    def mu(self, value: ArrayLike) -> None:
        a = np.asarray(value, dtype=np.float64)
        if np.any(~np.isfinite(a)) or np.any(a < 0.0) or np.any(a.sum(axis=-1) <= 0.0):
            raise ValueError("mu must be finite, non-negative and not all 0")
        self._set_state("mu", a / a.sum(axis=-1, keepdims=True), (self.modes,))

    cbar = property(lambda s: s._out(s._cbar), doc="(N, r) c̄ of the last predict")
    omega = property(lambda s: s._out(s._omega), doc="(N, r, r) mixing weights μ_i|j")
    x = property(lambda s: s._out(s._x), doc="(N, n) combined state")
    P = property(lambda s: s._out(s._P), doc="(N, n, n) combined covariance")
    x_prior = property(lambda s: s._out(s._x_prior), doc="(N, n) after the last predict")
    P_prior = property(lambda s: s._out(s._P_prior), doc="(N, n, n) after the last predict")
    x_post = property(lambda s: s._out(s._x_post), doc="(N, n) after the last update")
    P_post = property(lambda s: s._out(s._P_post), doc="(N, n, n) after the last update")
    ll = property(lambda s: s._out(s._ll), doc="(N, r) modes' log-likelihoods, last update")
    likelihood = property(lambda s: s._out(np.exp(s._ll)), doc="(N, r) exp(ll)")
    log_likelihood = property(lambda s: s._out(s._lik),
                              doc="(N,) the IMM's log-likelihood of the step's readings")
    repairs = property(lambda s: s._out(s._repairs), doc="(N,) calls that repaired a member")
    last_repaired = property(lambda s: s._out(s._last_repaired), doc="(N,) in the last call")

    def _combine(self) -> None:
        if "_P" in self.__dict__:
            _combine_all(self._X, self._Pm, self._mu, self._x, self._P)

    def _check(self, rc: NDArray[np.int64], step: int, what: str) -> None:
        bad = np.flatnonzero(rc < 0)
        if bad.size:
            raise CovarianceError(f"non-finite or irreparable {what}", step=step,
                                  member=int(bad[0]) if self._batched else None)
        self._last_repaired = rc > 0
        self._repairs += self._last_repaired

    # -- the step ---------------------------------------------------------------------------
    def predict(self, u: ArrayLike | None = None) -> None:
        """Mixing, the modes' predicts (x_j ← F_j x_j + B_j u) and μ ← c̄; ``step`` += 1.

        u : (k,) or (N, k), optional (None: no input). A failed member raises
        :class:`CovarianceError` and leaves the estimator as it was.
        """
        N, k = self.batch, self.dim_u
        if u is None or k == 0:
            U = np.zeros((N, 0))
            B = np.zeros((self.modes, self.dim_x, 0))
        else:
            ua = np.asarray(u, dtype=np.float64)
            if ua.shape != (N, k) and ua.size == k:
                ua = ua.reshape(k)  # a scalar for k = 1, or a FilterPy-style column
            U = _f(np.broadcast_to(ua, (N, k)))
            B = self.B
        X, Pm, mu = self._X.copy(), self._Pm.copy(), self._mu.copy()
        cbar, omega = np.empty_like(self._cbar), np.empty_like(self._omega)
        x, P = np.empty_like(self._x), np.empty_like(self._P)
        rc = np.zeros(N, dtype=np.int64)
        work = imm_work(self.modes, self.dim_x, self.dim_z)
        _predict_all(X, Pm, mu, self._M, self.F, _f(B), self.Q, U, cbar, omega, x, P, work, rc)
        self._check(rc, self.step + 1, "prediction")
        self.__dict__.update(_X=X, _Pm=Pm, _mu=mu, _cbar=cbar, _omega=omega, _x=x, _P=P)
        self._x_prior, self._P_prior = x.copy(), P.copy()
        self._lik = np.zeros(N)
        self.step += 1

    def update(self, z: ArrayLike | None, H: ArrayLike | None = None,
               R: ArrayLike | None = None, mask: ArrayLike | None = None) -> None:
        """The modes' KF updates with z, the mode probabilities and the combination.

        z : (m,) or (N, m), or None (no reading: nothing changes). H : (m, n) shared or
        (r, m, n) per mode, R : (m, m) or (r, m, m), defaults self.H, self.R; m may differ from
        dim_z when both are given (several sensors in one step: one update each).
        mask : (N,) bool, optional: members with a reading (rows of the others are not read).
        """
        if z is None:
            return
        N, r, n = self.batch, self.modes, self.dim_x
        Ha = self.H if H is None else np.asarray(H, dtype=np.float64)
        m = Ha.shape[-2]
        Hm = _per_mode(Ha, r, (m, n), "H")
        Rm = _per_mode(self.R if R is None else R, r, (m, m), "R")
        Rm = _f(0.5 * (Rm + Rm.transpose(0, 2, 1)))
        za = np.asarray(z, dtype=np.float64)
        if za.shape != (N, m) and za.size == m:
            za = za.reshape(m)
        Z = _f(np.broadcast_to(za, (N, m)))
        mk = np.ones(N, dtype=bool) if mask is None else np.broadcast_to(
            np.asarray(mask, dtype=bool), (N,)).copy()
        X, Pm, mu = self._X.copy(), self._Pm.copy(), self._mu.copy()
        x, P, ll = self._x.copy(), self._P.copy(), np.empty_like(self._ll)
        rc = np.zeros(N, dtype=np.int64)
        lik = np.zeros(N)
        work = imm_work(r, n, m)
        _update_all(X, Pm, mu, Hm, Rm, Z, mk, ll, x, P, work, rc, lik)
        self._check(rc, self.step, "update")
        self.__dict__.update(_X=X, _Pm=Pm, _mu=mu, _x=x, _P=P, _ll=ll)
        self._lik = self._lik + lik
        self._x_post, self._P_post = x.copy(), P.copy()


# ----------------------------------------------------------------------------- velocity modes


class VelocityModes(NamedTuple):
    """The velocity KF's modes on V = (v, ω) (see :func:`velocity_modes`)."""

    names: tuple[str, ...]  #: "normal", "slipping", then "stuck_left" / "stuck_right"
    F: Array  #: (r, 2, 2)
    B: Array  #: (r, 2, 2) on the torques (τ_R, τ_L)
    Q: Array  #: (r, 2, 2)
    gyro_var: Array  #: (r,) variance the gyro reading gains in each mode (slip: the ground's ω)

    def gyro_R(self, sigma: float) -> Array:
        """(r, 1, 1) the gyro's R per mode for its σ."""
        return (sigma * sigma + self.gyro_var)[:, None, None]


def velocity_modes(Bv: ArrayLike, Q_V: ArrayLike, l: float, r: float,
                   slip_omega_std: float = 0.05, stuck: tuple[str, ...] = ("left",),
                   floor: float = 1e-9) -> VelocityModes:
    """The modes of the velocity KF (docs/step.md, step 10: V̂ ← V̂ + dt M⁻¹B̄ τ, P_V ← P_V + Q_V):

    - **normal**: F = I, B = Bv (dt M⁻¹B̄), Q = Q_V;
    - **slipping**: the same motion, and the gyro, which sees the ground's ω where the wheels'
      rates give V, departs from ω by N(0, slip_omega_std²);
    - **stuck_left** / **stuck_right**: the wheel does not turn (the plant sets its rate of V'
      to 0): V' = Π (V + Bv τ) with Π the projection of V onto that wheel's rate 0, so
      F = Π, B = Π Bv, Q = Π Q_V Πᵀ + floor·I (floor keeps it positive definite).

    l, r: half the wheel separation and the wheel radius [m].
    """
    Bv, Q_V = _f(Bv), _f(Q_V)
    I2 = np.eye(2)
    F, B, Q, names = [I2, I2], [Bv, Bv], [Q_V, Q_V], ["normal", "slipping"]
    for wheel in stuck:
        if wheel not in ("left", "right"):
            raise ValueError(f"stuck wheels are 'left' or 'right', got {wheel!r}")
        Pi = np.empty((2, 2))
        for c in range(2):  # Π e_c: the wheel rates of e_c with the stuck one at 0, back to V
            left, right = body_to_wheels(I2[0, c], I2[1, c], l, r)
            Pi[:, c] = wheels_to_body(0.0 if wheel == "left" else left,
                                      0.0 if wheel == "right" else right, l, r)
        F.append(Pi)
        B.append(Pi @ Bv)
        Q.append(Pi @ Q_V @ Pi.T + floor * I2)
        names.append(f"stuck_{wheel}")
    gyro_var = np.zeros(len(names))
    gyro_var[1] = slip_omega_std**2
    return VelocityModes(tuple(names), _f(np.stack(F)), _f(np.stack(B)), _f(np.stack(Q)),
                         gyro_var)
