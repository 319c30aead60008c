"""Sigma points for the unscented transform, batched.

Same weights and point ordering as FilterPy's ``MerweScaledSigmaPoints``,
``JulierSigmaPoints`` and ``SimplexSigmaPoints``. For the first two, point 0 is the mean,
points 1..n are x + (row k of U), points n+1..2n are x − (row k of U), where U is the *upper*
Cholesky factor of c·P (UᵀU = c·P), i.e. row k of U is column k of the lower factor. Here the
lower factor comes from :func:`diffdrive.estimation.linalg.cholesky` (closed form for n <= 3,
repaired if P is not positive definite). Simplex points (n + 1 of them, none at the mean) are
x + L cⱼ with the columns cⱼ of a fixed simplex matrix (Julier 2003).

References: S. J. Julier and J. K. Uhlmann, "A New Extension of the Kalman Filter to
Nonlinear Systems", Proc. SPIE 3068 (1997); E. A. Wan and R. van der Merwe, "The Unscented
Kalman Filter for Nonlinear Estimation", IEEE AS-SPCC (2000); R. van der Merwe, PhD thesis
(2004); S. J. Julier, "The spherical simplex unscented transformation", Proc. American
Control Conference (2003).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from diffdrive.estimation import _tcore as tc

__all__ = ["JulierSigmaPoints", "MerweScaledSigmaPoints", "SigmaPoints", "SimplexSigmaPoints"]

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
#: ``sqrt(C: (N, n, n)) -> (N, n, n)`` whose *rows* are the sigma offsets (FilterPy convention).
SqrtFn = Callable[[Array], Array]
#: ``f(a: (..., n), b: (..., n)) -> (..., n)``, broadcasting over leading axes.
BinaryFn = Callable[[Array, Array], Array]


class SigmaPoints:
    """Base class: weights ``Wm``, ``Wc`` (2n+1,) and a spread factor ``scale`` (= n + λ).

    Parameters
    ----------
    n : int
        State dimension.
    sqrt_method : callable, optional
        Batched matrix square root ``sqrt(C: (N, n, n)) -> (N, n, n)`` whose **rows** are the
        offsets (FilterPy convention: an upper factor U with UᵀU = C), e.g.
        ``lambda C: np.swapaxes(np.linalg.cholesky(C), -1, -2)``. Default: the repaired
        closed-form Cholesky of :mod:`diffdrive.estimation.linalg`.
    subtract : callable, optional
        ``subtract(a: (..., n), b: (..., n)) -> (..., n)``; as in FilterPy the points are
        formed as ``subtract(x, -offset)`` and ``subtract(x, offset)``. Default: plain
        arithmetic. (The UKF's ``state_add`` hook, when given, is used instead.)
    """

    Wm: Array
    Wc: Array
    #: Points are x, x ± oₖ with equal weights beyond the centre (Merwe, Julier): the UKF's
    #: cross covariance may then use the offsets directly. False for other point sets.
    symmetric: bool = True

    def __init__(
        self,
        n: int,
        sqrt_method: SqrtFn | None = None,
        subtract: BinaryFn | None = None,
    ) -> None:
        if n < 1:
            raise ValueError("n must be >= 1")
        self.n = int(n)
        self.sqrt = sqrt_method
        self.subtract = subtract

    @property
    def scale(self) -> float:
        """Spread factor c of the points: the offsets are the rows of √(c·P)."""
        raise NotImplementedError

    def num_sigmas(self) -> int:
        """Number of sigma points, 2n + 1."""
        return 2 * self.n + 1

    def assemble_T(self, xT: Array, OT: Array, add: BinaryFn | None) -> Array:
        """Points (k, num_sigmas, N) from means xT: (k, N) and square-root columns OT: (k, k, N)."""
        return assemble_T(xT, OT, add)

    def offsets_T(
        self, PT: Array, step: int | None = None, sqrt: SqrtFn | None = None
    ) -> tuple[Array, BoolArray]:
        """Offsets of the points, component-major: OT[i, k] = component i of offset k.

        Parameters
        ----------
        PT : (n, n, N)
            Covariances, component-major.
        step : int, optional
            Reported in errors.
        sqrt : callable, optional
            Overrides ``sqrt_method``.

        Returns
        -------
        OT : (n, n, N)
            Rows of √(scale·P) (FilterPy's upper factor), i.e. columns of the lower factor.
        repaired : (N,) bool
            Members whose covariance had to be repaired (always False with a user sqrt).
        """
        sq = sqrt if sqrt is not None else self.sqrt
        cP = self.scale * PT
        if sq is None:
            return tc.factor(cP, step)
        U = np.asarray(sq(np.ascontiguousarray(cP.transpose(2, 0, 1))), dtype=np.float64)
        return U.transpose(2, 1, 0), np.zeros(PT.shape[-1], dtype=bool)

    @property
    def _add_hook(self) -> BinaryFn | None:
        """``subtract`` turned into an ``add`` hook: x ⊞ d = subtract(x, −d) (FilterPy)."""
        sub = self.subtract
        if sub is None:
            return None

        def add(x: Array, d: Array) -> Array:
            return sub(x, -d)

        return add

    def generate(
        self,
        x: ArrayLike,
        P: ArrayLike,
        add: BinaryFn | None = None,
        step: int | None = None,
        sqrt: SqrtFn | None = None,
    ) -> tuple[Array, BoolArray]:
        """Sigma points of a stack of Gaussians, with the repair mask of the square root.

        Parameters
        ----------
        x : (N, n)
            Means.
        P : (N, n, n) or (n, n)
            Covariances (a single (n, n) is shared by all members).
        add : callable, optional
            ``add(x: (N, 1, n), d: (N, 2n, n)) -> (N, 2n, n)`` forming x ⊞ d; overrides
            ``subtract``.
        step : int, optional
            Reported in a :class:`~diffdrive.estimation.linalg.CovarianceError`.
        sqrt : callable, optional
            Overrides ``sqrt_method`` for this call.

        Returns
        -------
        sigmas : (N, 2n+1, n)
        repaired : (N,) bool
            Members whose covariance had to be repaired before the square root (always False
            with a user-supplied square root).
        """
        xb = np.asarray(x, dtype=np.float64)
        if xb.ndim != 2 or xb.shape[1] != self.n:
            raise ValueError(f"x must have shape (N, {self.n}), got {xb.shape}")
        N = xb.shape[0]
        Pb = np.asarray(P, dtype=np.float64)
        if Pb.shape[-2:] != (self.n, self.n):
            raise ValueError(f"P must end in ({self.n}, {self.n}), got {Pb.shape}")
        PT = tc.mat_T(np.broadcast_to(Pb, (N, self.n, self.n)))
        OT, repaired = self.offsets_T(PT, step, sqrt)
        T = self.assemble_T(tc.vec_T(xb), OT, add if add is not None else self._add_hook)
        return np.ascontiguousarray(tc.pts_N(T)), repaired

    def sigma_points(self, x: ArrayLike, P: ArrayLike) -> Array:
        """Sigma points, FilterPy-compatible.

        Parameters
        ----------
        x : (n,) or (N, n)
            Mean(s); a scalar is allowed for n = 1.
        P : (n, n) or (N, n, n)
            Covariance(s); a scalar means P·I.

        Returns
        -------
        sigmas : (2n+1, n) for a single mean, (N, 2n+1, n) for a stack.
        """
        xa = np.asarray(x, dtype=np.float64)
        batched = xa.ndim == 2
        if not batched:
            xa = xa.reshape(1, self.n)
        Pa = np.asarray(P, dtype=np.float64)
        if Pa.ndim == 0:
            Pa = np.eye(self.n) * Pa
        sigmas, _ = self.generate(xa, Pa)
        return sigmas if batched else sigmas[0]


def assemble_T(xT: Array, OT: Array, add: BinaryFn | None) -> Array:
    """Sigma points [x, x ⊞ o₁..o_K, x ⊞ −o₁..−o_K], component-major.

    Parameters
    ----------
    xT : (n, N)
        Means, component-major.
    OT : (n, K, N)
        Offsets, OT[i, k] = component i of offset k.
    add : callable, optional
        ``add(x: (N, 1, n), d: (N, 2K, n)) -> (N, 2K, n)``; default plain addition.

    Returns
    -------
    T : (n, 2K+1, N)
    """
    n, K, N = OT.shape
    T = np.empty((n, 2 * K + 1, N))
    T[:, 0, :] = xT
    if add is None:
        np.add(xT[:, None, :], OT, out=T[:, 1 : K + 1, :])
        np.subtract(xT[:, None, :], OT, out=T[:, K + 1 :, :])
    else:
        DT = np.concatenate([OT, -OT], axis=1)
        rest = np.asarray(add(xT.T[:, None, :], tc.pts_N(DT)), dtype=np.float64)
        T[:, 1:, :] = rest.transpose(2, 1, 0)
    return T


class MerweScaledSigmaPoints(SigmaPoints):
    """Van der Merwe's scaled sigma points (Wan & van der Merwe 2000).

    λ = α²(n + κ) − n; Wm₀ = λ/(n + λ), Wc₀ = Wm₀ + 1 − α² + β, Wᵢ = 1/(2(n + λ)) for
    i = 1..2n; offsets are the rows of √((n + λ)P).

    Parameters
    ----------
    n : int
        State dimension.
    alpha, beta, kappa : float
        Spread, prior-knowledge (2 for Gaussians) and secondary scaling parameters.
    sqrt_method, subtract :
        See :class:`SigmaPoints`.

    Attributes
    ----------
    Wm, Wc : (2n+1,)
        Mean and covariance weights.
    """

    def __init__(
        self,
        n: int,
        alpha: float,
        beta: float,
        kappa: float = 0.0,
        sqrt_method: SqrtFn | None = None,
        subtract: BinaryFn | None = None,
    ) -> None:
        super().__init__(n, sqrt_method, subtract)
        self.alpha = float(alpha)
        self.beta = float(beta)
        self.kappa = float(kappa)
        self.lambda_ = self.alpha**2 * (self.n + self.kappa) - self.n
        c = 0.5 / (self.n + self.lambda_)
        self.Wm = np.full(2 * self.n + 1, c)
        self.Wc = np.full(2 * self.n + 1, c)
        self.Wm[0] = self.lambda_ / (self.n + self.lambda_)
        self.Wc[0] = self.Wm[0] + (1.0 - self.alpha**2 + self.beta)

    @property
    def scale(self) -> float:
        return self.n + self.lambda_

    def __repr__(self) -> str:
        return (
            f"MerweScaledSigmaPoints(n={self.n}, alpha={self.alpha}, beta={self.beta}, "
            f"kappa={self.kappa})"
        )


class JulierSigmaPoints(SigmaPoints):
    """Julier & Uhlmann's sigma points (1997).

    Wm = Wc, W₀ = κ/(n + κ), Wᵢ = 1/(2(n + κ)); offsets are the rows of √((n + κ)P).

    Parameters
    ----------
    n : int
        State dimension.
    kappa : float
        Scaling; κ = 3 − n minimises fourth-order errors for Gaussians.
    sqrt_method, subtract :
        See :class:`SigmaPoints`.
    """

    def __init__(
        self,
        n: int,
        kappa: float = 0.0,
        sqrt_method: SqrtFn | None = None,
        subtract: BinaryFn | None = None,
    ) -> None:
        super().__init__(n, sqrt_method, subtract)
        self.kappa = float(kappa)
        self.Wm = np.full(2 * self.n + 1, 0.5 / (self.n + self.kappa))
        self.Wm[0] = self.kappa / (self.n + self.kappa)
        self.Wc = self.Wm

    @property
    def scale(self) -> float:
        return self.n + self.kappa

    def __repr__(self) -> str:
        return f"JulierSigmaPoints(n={self.n}, kappa={self.kappa})"


def simplex_matrix(n: int) -> Array:
    """The (n, n+1) matrix whose columns are the unit offsets of the simplex points.

    Julier (2003), the spherical simplex set built up dimension by dimension, scaled so that
    its columns have sample covariance I under the weights 1/(n+1): for the columns cⱼ,
    Σⱼ cⱼ = 0 and Σⱼ cⱼcⱼᵀ / (n+1) = I.
    """
    lam = n / (n + 1.0)
    C = np.array([[-1.0, 1.0]]) / np.sqrt(2.0 * lam)
    for d in range(2, n + 1):
        r = 1.0 / np.sqrt(lam * d * (d + 1))
        row = np.full((1, d + 1), r)
        row[0, -1] = -d * r
        C = np.vstack([np.hstack([C, np.zeros((d - 1, 1))]), row])
    return np.asarray(np.sqrt(n) * C, dtype=np.float64)


class SimplexSigmaPoints(SigmaPoints):
    """Spherical simplex sigma points (Julier 2003): n + 1 points, weights 1/(n + 1).

    Points are x + L cⱼ, j = 0..n, for the lower Cholesky factor L of P and the columns cⱼ
    of :func:`simplex_matrix`; none sits at the mean. Same points and order as FilterPy's
    ``SimplexSigmaPoints`` (whose ``alpha`` is stored but, as there, unused).

    Parameters
    ----------
    n : int
        State dimension.
    alpha : float
        Kept for FilterPy compatibility; does not change the points.
    sqrt_method, subtract :
        See :class:`SigmaPoints`; ``subtract(x, -d)`` forms the points.
    """

    symmetric = False

    def __init__(
        self,
        n: int,
        alpha: float = 1.0,
        sqrt_method: SqrtFn | None = None,
        subtract: BinaryFn | None = None,
    ) -> None:
        super().__init__(n, sqrt_method, subtract)
        self.alpha = float(alpha)
        self.Wm = np.full(self.n + 1, 1.0 / (self.n + 1))
        self.Wc = self.Wm
        self._C = simplex_matrix(self.n)

    @property
    def scale(self) -> float:
        return 1.0

    def num_sigmas(self) -> int:
        """Number of sigma points, n + 1."""
        return self.n + 1

    def assemble_T(self, xT: Array, OT: Array, add: BinaryFn | None) -> Array:
        k = xT.shape[0]
        # offsets d_j = L c_j; for an augmented state the simplex has the full dimension
        C = self._C if k == self.n else simplex_matrix(k)
        DT = np.einsum("ikn,kj->ijn", OT, C)  # (k, k+1, N)
        if add is None:
            return np.ascontiguousarray(xT[:, None, :] + DT)
        rest = np.asarray(add(xT.T[:, None, :], DT.transpose(2, 1, 0)), dtype=np.float64)
        return np.ascontiguousarray(rest.transpose(2, 1, 0))

    def __repr__(self) -> str:
        return f"SimplexSigmaPoints(n={self.n}, alpha={self.alpha})"
